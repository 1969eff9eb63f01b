"""Run order: replicates, blocks, split plots, check standards, randomisation, travel.

The three defences against drift that a one-factor-at-a-time polar cannot mount: randomise,
block, replicate (DeLoach). Blocks run one after the other; inside a block the runs (or, for
hard-to-change factors, the whole plots and then the runs inside each whole plot) are in
seeded random order, or in a travel-minimising order whose cost in randomisation is stated
as the largest rank correlation of run order with a factor.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
from scipy import stats

from ..errors import BadInput
from .coded import CodedModel
from .space import FactorSpace


@dataclass
class Ordered:
    """Coded runs in run order with their labels (all arrays of length N)."""

    U: np.ndarray
    block: np.ndarray  # 1..B
    whole_plot: np.ndarray | None  # 1..W (split-plot designs only)
    check_standard: np.ndarray  # 0/1
    info: dict[str, Any]


def travel_time(U: np.ndarray, cost: np.ndarray) -> np.ndarray:
    """Time to move between consecutive runs: max_j cost_j |du_j| (axes move together)."""
    if len(U) < 2:
        return np.zeros(0)
    return np.max(np.abs(np.diff(U, axis=0)) * cost, axis=1)


def _path_length(U: np.ndarray, cost: np.ndarray) -> float:
    return float(travel_time(U, cost).sum())


def travel_order(U: np.ndarray, cost: np.ndarray, start: np.ndarray | None) -> np.ndarray:
    """An open path through the runs of short travel: nearest neighbour, then 2-opt.

    ``start``: the point the rig is at before the first run (a check standard), or None.
    Returns the permutation of rows.
    """
    n = len(U)
    if n < 3:
        return np.arange(n)
    D = np.max(np.abs(U[:, None, :] - U[None, :, :]) * cost, axis=2)
    if start is not None:
        first = int(np.argmin(np.max(np.abs(U - start) * cost, axis=1)))
    else:
        first = int(np.argmin(np.sum(U * cost, axis=1)))  # the "lowest" corner
    order = [first]
    left = set(range(n)) - {first}
    while left:
        last = order[-1]
        nxt = min(left, key=lambda j: (D[last, j], j))
        order.append(nxt)
        left.remove(nxt)
    path = np.array(order)
    improved = True
    while improved:
        improved = False
        for i in range(1, n - 1):
            for j in range(i + 1, n):
                a, b = path[i - 1], path[i]
                c = path[j]
                d = path[j + 1] if j + 1 < n else None
                old = D[a, b] + (D[c, d] if d is not None else 0.0)
                new = D[a, c] + (D[b, d] if d is not None else 0.0)
                if new < old - 1e-12:
                    path[i : j + 1] = path[i : j + 1][::-1]
                    improved = True
    return path


def assign_blocks(
    F: np.ndarray,
    n_blocks: int,
    rng: np.random.Generator,
    has_constant: bool,
    max_swaps_n: int = 300,
    passes: int = 6,
) -> np.ndarray:
    """Block labels 1..B of near-equal size chosen so block effects disturb the model least.

    Maximises det S, S = D'(I - H)D (D the block indicators, one dropped when the model has
    a constant; H the hat matrix of the model), i.e. det [X D]'[X D] for fixed X, by pairwise
    swaps of runs between blocks from a random balanced start. A swap of runs a and b changes
    D by (e_a - e_b) delta' (delta = d_b - d_a), so with v = Q(e_a - e_b), g = D'v and
    c = v_a - v_b: S' = S + g delta' + delta g' + c delta delta' (no refactorisation).
    Designs over ``max_swaps_n`` runs keep the random balanced start.
    """
    n = len(F)
    labels = rng.permutation(np.arange(n) % n_blocks)
    if n_blocks == 1 or n > max_swaps_n:
        return labels + 1
    Q = np.eye(n) - F @ np.linalg.pinv(F.T @ F) @ F.T
    cols = list(range(1, n_blocks)) if has_constant else list(range(n_blocks))

    def indicators(lab: np.ndarray) -> np.ndarray:
        return np.column_stack([(lab == b).astype(float) for b in cols])

    D = indicators(labels)
    QD = Q @ D
    S = D.T @ QD

    def logdet(M: np.ndarray) -> float:
        sign, ld = np.linalg.slogdet(M)
        return ld if sign > 0 else -np.inf

    best = logdet(S)
    for _ in range(passes):
        changed = False
        for a in range(n):
            for b in range(a + 1, n):
                if labels[a] == labels[b]:
                    continue
                delta = D[b] - D[a]
                g = QD[a] - QD[b]
                c = Q[a, a] - 2 * Q[a, b] + Q[b, b]
                S_new = S + np.outer(g, delta) + np.outer(delta, g) + c * np.outer(delta, delta)
                val = logdet(S_new)
                if val > best + 1e-10:
                    v = Q[:, a] - Q[:, b]
                    QD += np.outer(v, delta)
                    D[a], D[b] = D[b].copy(), D[a].copy()
                    labels[[a, b]] = labels[[b, a]]
                    S, best, changed = S_new, val, True
        if not changed:
            break
    return labels + 1


def rank_correlations(order: np.ndarray, U: np.ndarray, names: list[str]) -> dict[str, float]:
    """Spearman rank correlation of run order with each factor (0 where a factor is constant)."""
    out = {}
    for j, name in enumerate(names):
        x = U[:, j]
        if np.ptp(x) == 0 or len(x) < 3:
            out[name] = 0.0
            continue
        out[name] = float(stats.spearmanr(order, x).statistic)
    return out


def arrange(
    base: np.ndarray,
    space: FactorSpace,
    model: CodedModel,
    rng: np.random.Generator,
    *,
    replicates: int = 0,
    blocks: int = 1,
    randomize: bool = True,
    travel: bool = False,
    check_standard: np.ndarray | None = None,
    whole_plot: np.ndarray | None = None,
) -> Ordered:
    """Replicate the base runs, block them, order them and add check standards.

    ``whole_plot``: labels per base run when hard-to-change factors make a split plot
    (derived from the hard-to-change settings when None). Each replicate copy of a whole
    plot is a whole plot of its own (the configuration is set up again).
    """
    if replicates < 0:
        raise BadInput(f"design.replicates = {replicates}: must be >= 0")
    copies = replicates + 1
    U = np.vstack([base] * copies)
    copy = np.repeat(np.arange(copies), len(base))
    htc = [j for j, f in enumerate(space.factors) if f.hard_to_change]
    wp = None
    if htc:
        if whole_plot is None:
            _, whole_plot = np.unique(np.round(base[:, htc], 9), axis=0, return_inverse=True)
            whole_plot = whole_plot.ravel()
        n_wp = int(np.max(whole_plot)) + 1
        wp = np.tile(np.asarray(whole_plot), copies) + n_wp * copy
    n = len(U)
    if blocks < 1:
        raise BadInput(f"design.blocks = {blocks}: must be >= 1")
    if blocks > n:
        raise BadInput(f"design.blocks = {blocks}: more blocks than the {n} runs")
    if blocks == 1:
        block = np.ones(n, dtype=int)
        how = "one block"
    elif blocks == copies:
        block = copy + 1
        how = "one block per replicate"
    elif wp is not None:
        plots = rng.permutation(np.unique(wp))
        if len(plots) < blocks:
            raise BadInput(
                f"design.blocks = {blocks}: more blocks than the {len(plots)} whole plots"
            )
        plot_block = {int(p): i % blocks + 1 for i, p in enumerate(plots)}
        block = np.array([plot_block[int(p)] for p in wp])
        how = "whole plots shared out between blocks"
    else:
        block = assign_blocks(model(U), blocks, rng, model.has_constant)
        how = "runs exchanged between blocks to keep block effects orthogonal to the model"
    cost = np.array([f.travel_cost for f in space.factors])
    rows: list[int] = []
    for b in range(1, blocks + 1):
        idx = np.flatnonzero(block == b)
        if wp is not None:
            plots = np.unique(wp[idx])
            plots = rng.permutation(plots) if randomize else plots
            for p in plots:
                inner = idx[wp[idx] == p]
                rows += list(_order_group(U, inner, rng, randomize, travel, cost, check_standard))
        else:
            rows += list(_order_group(U, idx, rng, randomize, travel, cost, check_standard))
    rows_a = np.array(rows, dtype=int)
    U, block = U[rows_a], block[rows_a]
    wp_o = None if wp is None else wp[rows_a]
    check = np.zeros(len(U), dtype=int)
    if check_standard is not None:
        U, block, wp_o, check = _add_check_standards(U, block, wp_o, check_standard, htc)
    if wp_o is not None:  # renumber whole plots 1..W in run order
        _, first = np.unique(wp_o, return_index=True)
        mapping = {int(wp_o[i]): r + 1 for r, i in enumerate(np.sort(first))}
        wp_o = np.array([mapping[int(v)] for v in wp_o])
    method = "travel" if travel else ("random" if randomize else "standard")
    design_rows = check == 0
    info: dict[str, Any] = {"method": method, "blocking": how}
    run = np.arange(1, len(U) + 1)
    rc = rank_correlations(run[design_rows], U[design_rows], space.names)
    worst = max(rc, key=lambda k: abs(rc[k])) if rc else None
    info["rank_correlation"] = rc
    if worst is not None:
        info["max_rank_correlation"] = {"factor": worst, "rho": rc[worst]}
    length = _path_length(U, cost)
    rand = [_path_length(U[rng.permutation(len(U))], cost) for _ in range(50)]
    info["travel"] = length
    info["travel_random_mean"] = float(np.mean(rand))
    info["travel_ratio"] = float(length / np.mean(rand)) if np.mean(rand) > 0 else 1.0
    if wp_o is not None:
        info["whole_plots"] = int(wp_o.max())
    return Ordered(U, block, wp_o, check, info)


def _order_group(U, idx, rng, randomize, travel, cost, start):
    if travel:
        idx = rng.permutation(idx)
        return idx[travel_order(U[idx], cost, start)]
    return rng.permutation(idx) if randomize else idx


def _add_check_standards(U, block, wp, point, htc):
    """A check-standard run at the start and at the end of every block.

    In a split plot it takes the hard-to-change settings of the whole plot beside it, so the
    configuration is not changed just for the check.
    """
    Us, bs, ws, cs = [], [], [], []
    for b in np.unique(block):
        idx = np.flatnonzero(block == b)
        for pos, neighbour in (("start", idx[0]), ("end", idx[-1])):
            c = point.copy()
            if htc:
                c[htc] = U[neighbour, htc]
            row = (c, b, None if wp is None else wp[neighbour], 1)
            if pos == "start":
                Us.append(row[0]), bs.append(b), ws.append(row[2]), cs.append(1)
                Us.extend(U[idx]), bs.extend(block[idx]), cs.extend([0] * len(idx))
                ws.extend([None] * len(idx) if wp is None else wp[idx])
            else:
                Us.append(row[0]), bs.append(b), ws.append(row[2]), cs.append(1)
    W = None if wp is None else np.array(ws, dtype=int)
    return np.array(Us), np.array(bs, dtype=int), W, np.array(cs, dtype=int)
