"""The data's support in a database: the grid's cells kept separable by block, the boxes of
the models' fitted ranges and the convex hull of the tunnel points, and the test of which
cells lie outside them (``extrapolated``).

The hull test is blocked over (cell or grid line, facet) pairs (``HULL_BLOCK`` at once), so
its memory is bounded whatever the grid size.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from .. import data as tsdata
from ..errors import BadInput
from ..terms import CompiledTerms, Term, term_variables
from .grid import Grid

#: Above this many model inputs the support is the data's box, not its convex hull.
MAX_HULL_INPUTS = 7
#: (cell or grid line, hull facet) pairs tested at once by the convex-hull support test:
#: 2^21 pairs, 16 MiB per temporary, whatever the grid size and the number of facets.
HULL_BLOCK = 1 << 21


def model_variables(model: Any) -> list[str]:
    """The inputs a model reads: ``.variables`` if it has them, else its terms' variables."""
    if hasattr(model, "variables"):
        return list(model.variables)
    if hasattr(model, "terms"):
        return term_variables(model.terms)
    return list(getattr(model, "ranges", {}) or {})


class BlockCells(Mapping):
    """The inputs of one grid block, kept separable.

    ``column(name)`` is a breakpoint's 1-D values shaped to broadcast along its own axis
    (``(1, n, 1)``) or a fixed input's scalar; ``cells[name]`` is the full flattened array
    (C order), built on first use. Term values on a grid are outer products of per-axis
    factors, so the design matrix needs one pass over the block per term.
    """

    def __init__(self, grid: Grid, block: tuple[slice, ...]):
        self.shape = tuple(s.stop - s.start for s in block)
        self.n = int(math.prod(self.shape))
        k = len(self.shape)
        self._cols: dict[str, np.ndarray] = {}
        for i, (d, sl) in enumerate(zip(grid.dims, block, strict=True)):
            shape = [1] * k
            shape[i] = self.shape[i]
            self._cols[d.name] = np.asarray(d.values[sl], dtype=float).reshape(shape)
        for name, v in grid.fixed.items():
            self._cols[name] = np.asarray(float(v))
        self._full: dict[str, np.ndarray] = {}

    def column(self, name: str) -> np.ndarray:
        try:
            return self._cols[name]
        except KeyError:
            raise BadInput(f"grid has no input {name!r} (a model term needs it)") from None

    def __getitem__(self, name: str) -> np.ndarray:
        if name not in self._full:
            self._full[name] = np.broadcast_to(self.column(name), self.shape).reshape(-1)
        return self._full[name]

    def __iter__(self):
        return iter(self._cols)

    def __len__(self) -> int:
        return len(self._cols)

    def design(self, terms: Sequence[Term]) -> np.ndarray:
        """X[i, j] = term_j at cell i (Fortran order: each column one contiguous pass).

        A term is the product of its variables' parts; each part is a table on that
        variable's own axis (:meth:`tunnelsid.terms.CompiledTerms.univariate`), so a term
        costs one multiplication over the block."""
        X = np.empty((self.n, len(terms)), order="F")
        compiled = CompiledTerms(terms)
        tables = {}
        for v in compiled.variables:
            col = self.column(v)
            tables[v] = compiled.univariate(v, col).reshape(np.shape(col) + (len(terms),))
        for j, term in enumerate(terms):
            out = X[:, j].reshape(self.shape)
            if not term.factors:
                out[...] = 1.0
                continue
            parts = sorted((tables[v][..., j] for v in term.variables), key=np.size)
            acc = parts[0]
            for v in parts[1:-1]:
                acc = acc * v
            if len(parts) == 1:
                out[...] = acc
            else:
                np.multiply(acc, parts[-1], out=out)
        return X


@dataclass
class Support:
    """The data's support: boxes of the models' ranges and, optionally, a convex hull.

    ``boxes`` holds one group per model; a partitioned model's group is the union of its
    regions' boxes. A cell is extrapolated when it is outside any group (outside every box
    of that group) or outside the hull.
    """

    boxes: list[list[dict[str, tuple[float, float]]]]
    hull: _Hull | None
    description: str

    def extrapolated(self, cells: Mapping[str, np.ndarray], n: int) -> np.ndarray:
        out = np.zeros(n, dtype=bool)
        for group in self.boxes:
            outside_all = np.ones(n, dtype=bool)
            for box in group:
                outside = np.zeros(n, dtype=bool)
                for v, (lo, hi) in box.items():
                    if v in cells:
                        x = cells.column(v) if isinstance(cells, BlockCells) else cells[v]
                        tol = 1e-9 * max(1.0, abs(lo), abs(hi))
                        bad = (x < lo - tol) | (x > hi + tol)
                        outside |= np.broadcast_to(bad, getattr(cells, "shape", (n,))).reshape(-1)
                outside_all &= outside
            out |= outside_all
        if self.hull is not None:
            out |= ~self.hull.contains(cells, n)
        return out


class _Hull:
    """Convex hull of the tunnel points in the model inputs, in range-scaled coordinates.

    Inputs constant over the data must match that value; rank-deficient data (e.g. points on
    a line) are projected on their affine span first. Inside means every facet inequality
    ``a.x + b <= tol`` holds (Qhull's ``equations``), tol = 1e-9 of the scaled range.
    """

    def __init__(self, points: np.ndarray, names: Sequence[str]):
        from scipy.spatial import ConvexHull

        self.names = list(names)
        self.lo = points.min(axis=0)
        span = points.max(axis=0) - self.lo
        self.scale = np.where(span > 0, span, 1.0)
        q = (points - self.lo) / self.scale
        self.center = q.mean(axis=0)
        u, s, vt = np.linalg.svd(q - self.center, full_matrices=False)
        rank = int(np.sum(s > 1e-9 * max(float(s.max(initial=0.0)), 1e-300)))
        self.basis = vt[:rank].T  # (d, rank)
        z = (q - self.center) @ self.basis
        self.interval = None
        self.equations = None
        if rank == 1:
            self.interval = (float(z.min()), float(z.max()))
        elif rank >= 2:
            self.equations = ConvexHull(z).equations

    def contains(self, cells: Mapping[str, np.ndarray], n: int) -> np.ndarray:
        full_rank = self.equations is not None and self.basis.shape[1] == len(self.names)
        if full_rank and isinstance(cells, BlockCells):
            sizes = [cells.column(v).size for v in self.names]
            if max(sizes) > 1:
                return self._contains_lines(cells, int(np.argmax(sizes)))
        return self._contains_points(cells)

    def _facet_batches(self, rows: int) -> list[slice]:
        """Facet slices such that rows x facets stays within :data:`HULL_BLOCK` numbers."""
        f = self.equations.shape[0] if self.equations is not None else 0
        step = max(1, HULL_BLOCK // max(rows, 1))
        return [slice(a, min(a + step, f)) for a in range(0, f, step)]

    def _contains_lines(self, cells: BlockCells, line: int) -> np.ndarray:
        """The hull test along grid lines: on a line where only input ``line`` varies, each
        facet g.q + h <= tol bounds q_line on one side, so the hull cuts the line to one
        interval [lo, hi]; cost (cells / line length) x facets instead of cells x facets.
        Lines and facets are taken in batches of at most :data:`HULL_BLOCK` (line, facet)
        pairs, so the memory is bounded whatever the grid and the number of facets; min,
        max and all over the batches give exactly the one-shot answer."""
        tol = 1e-9
        A, b = self.equations[:, :-1], self.equations[:, -1]
        g = self.basis @ A.T  # (inputs, facets): facet value = sum_v g[v] q_v + h
        h = b - self.center @ g
        cols = [
            np.asarray((cells.column(v) - lo) / s, dtype=float)
            for v, lo, s in zip(self.names, self.lo, self.scale, strict=True)
        ]
        others = [k for k in range(len(cols)) if k != line]
        shape = np.broadcast_shapes(*(cols[k].shape for k in others)) if others else ()
        # one row per line: the coordinates of the other inputs (n_lines, inputs - 1)
        Q = np.stack([np.broadcast_to(cols[k], shape).reshape(-1) for k in others], axis=1)
        n_lines = Q.shape[0]
        go, slope = g[others], g[line]
        hi = np.full(n_lines, np.inf)
        lo = np.full(n_lines, -np.inf)
        ok = np.ones(n_lines, dtype=bool)
        batch = max(1, min(n_lines, HULL_BLOCK))
        for r in range(0, n_lines, batch):
            rows = slice(r, min(r + batch, n_lines))
            for f in self._facet_batches(rows.stop - rows.start):
                P = Q[rows] @ go[:, f] + h[f]  # (lines, facets) facet values less the line term
                s_f = slope[f]
                up, down = s_f > 1e-12, s_f < -1e-12
                flat = ~(up | down)
                if flat.any():
                    ok[rows] &= np.all(P[:, flat] <= tol, axis=1)
                if up.any():
                    hi[rows] = np.minimum(hi[rows], np.min((tol - P[:, up]) / s_f[up], axis=1))
                if down.any():
                    lo[rows] = np.maximum(lo[rows], np.max((tol - P[:, down]) / s_f[down], axis=1))
        q = cols[line]
        hi, lo, ok = hi.reshape(shape), lo.reshape(shape), ok.reshape(shape)
        inside = ok & (q >= lo) & (q <= hi)
        return np.broadcast_to(inside, cells.shape).reshape(-1)

    def _contains_points(self, cells: Mapping[str, np.ndarray]) -> np.ndarray:
        tol = 1e-9
        q = np.column_stack(
            [(cells[v] - lo) / s for v, lo, s in zip(self.names, self.lo, self.scale, strict=True)]
        )
        d = q - self.center
        z = d @ self.basis
        off = d - z @ self.basis.T
        inside = np.einsum("ij,ij->i", off, off) <= tol**2 * max(1, len(self.names))
        if self.interval is not None:
            inside &= (z[:, 0] >= self.interval[0] - tol) & (z[:, 0] <= self.interval[1] + tol)
        elif self.equations is not None:
            A, b = self.equations[:, :-1], self.equations[:, -1]
            batch = max(1, min(len(z), HULL_BLOCK))
            for r in range(0, len(z), batch):
                rows = slice(r, min(r + batch, len(z)))
                for f in self._facet_batches(rows.stop - rows.start):
                    inside[rows] &= np.all(z[rows] @ A[f].T + b[f] <= tol, axis=1)
        return inside


def _box(model: Any, inputs: set[str]) -> dict[str, tuple[float, float]]:
    ranges = getattr(model, "ranges", None) or {}
    return {v: (float(lo), float(hi)) for v, (lo, hi) in ranges.items() if v in inputs}


def _region_boxes(model: Any) -> list[dict[str, tuple[float, float]]]:
    """A partitioned model's support: each region's data box, reaching out to the region
    bounds it shares with a neighbouring region (the joined model covers the seam)."""
    regions = list(model.regions)
    out = []
    for k, r in enumerate(regions):
        box = _box(r.model, set(model_variables(r.model)) | set(r.bounds))
        for v, (lo, hi) in r.bounds.items():
            if v not in box:
                continue
            a, b = box[v]
            others = [s.bounds[v] for j, s in enumerate(regions) if j != k and v in s.bounds]
            if any(np.isclose(o[1], lo) for o in others):
                a = min(a, float(lo))
            if any(np.isclose(o[0], hi) for o in others):
                b = max(b, float(hi))
            box[v] = (a, b)
        out.append(box)
    return out


def make_support(models, inputs: set[str], support: Any) -> Support:
    boxes = []
    for m in models:
        group = _region_boxes(m) if hasattr(m, "regions") else [_box(m, inputs)]
        group = [b for b in group if b]
        if group:
            boxes.append(group)
    if support is None:
        return Support(boxes, None, "outside the box of the models' fitted ranges")
    frame = tsdata.to_frame(support)
    names = [v for v in dict.fromkeys(n for m in models for n in model_variables(m))]
    names = [v for v in names if v in inputs and v in frame.columns]
    if not names:
        raise BadInput("database: the support data has none of the models' input columns")
    pts = frame[names].to_numpy(dtype=float)
    pts = pts[np.all(np.isfinite(pts), axis=1)]
    if len(pts) == 0:
        raise BadInput("database: the support data has no finite rows")
    if len(names) > MAX_HULL_INPUTS:
        # facet counts grow like N^(d/2): past a handful of inputs the hull is not worth it
        lo, hi = pts.min(axis=0), pts.max(axis=0)
        data_box = {v: (float(a), float(b)) for v, a, b in zip(names, lo, hi, strict=True)}
        return Support(
            boxes + [[data_box]],
            None,
            f"outside the box of the {len(pts)} tunnel points in ({', '.join(names)}; more"
            f" than {MAX_HULL_INPUTS} inputs, so no convex hull) or of the models' ranges",
        )
    hull = _Hull(np.unique(pts, axis=0), names)
    return Support(
        boxes,
        hull,
        f"outside the convex hull of the {len(pts)} tunnel points in ({', '.join(names)})"
        " or outside the box of the models' fitted ranges",
    )
