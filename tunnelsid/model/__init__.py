"""Models: least squares on terms, multivariate orthogonal function (MOF) selection, statistics.

``fit(data, response=..., factors=[...], max_order=...)`` selects terms by MOF with PSE;
``fit(data, response=..., terms=[...])`` fits the given terms by least squares.

Public API:

- :class:`Model` (``linear``): coefficients, covariance, statistics, ``predict``,
  ``interval(data, level, kind, coloured=False)``, ``diagnostics(data)``, JSON round trip.
- :func:`fit_terms` (``linear``): the one least-squares fit; every fitter ends in it.
- :func:`fit_mof` (``mof``): MOF with PSE stopping; options in its docstring.
- :class:`SufficientStatistics` (``sufficient``): the Gram matrix / R of [X z] accumulated
  chunk by chunk (``update(chunk)``, ``merge(other)``) or point by point, and
  ``select()`` / ``fit()`` from it alone: data larger than memory, the campaign's live model;
  its candidates are :class:`CandidateBasis` (``candidates``), the selection engine
  (noise bound, PSE path, pruning, local search: :class:`Selection`) is ``selection``.
- :func:`tunnelsid.model.streaming.fit_streamed` (``streaming``): fits of chunked data.
- :func:`fit_stepwise` (``stepwise``): F-to-enter / F-to-remove.
- :func:`spline_terms`, :func:`spline_candidates` (``splines``): hinge terms at knots.
- :func:`fit_mixed` (``mixed``): mixed estimation with prior information (Eq. 28).
- :class:`PartitionedModel`, :func:`fit_partitioned` (``partitioned``): models over boxes of
  the factor space with a continuity check at the shared faces.
- ``stats``: coloured-residual covariance, collinearity, influence, PRESS.
"""

from __future__ import annotations

import inspect
from collections.abc import Sequence
from typing import Any

import numpy as np

from ..errors import BadInput
from ..terms import Term
from .candidates import CandidateBasis
from .linear import Model, _table, fit_terms
from .mixed import fit_mixed
from .mof import fit_mof
from .partitioned import PartitionedModel, fit_partitioned
from .selection import Selection
from .splines import spline_candidates, spline_terms
from .stepwise import fit_stepwise
from .sufficient import SufficientStatistics

__all__ = [
    "CandidateBasis",
    "Model",
    "PartitionedModel",
    "Selection",
    "SufficientStatistics",
    "fit",
    "fit_mixed",
    "fit_mof",
    "fit_partitioned",
    "fit_stepwise",
    "fit_terms",
    "spline_candidates",
    "spline_terms",
]


def fit(
    data: Any,
    response: str,
    factors: Sequence[str] | None = None,
    max_order: int | None = None,
    terms: Sequence[str | Term] | str | None = None,
    *,
    confirm: Any = None,
    exclude_outliers: bool = False,
    stream: bool | None = None,
    scheduler: Any = None,
    **options: Any,
) -> Model:
    """Fit a model of ``response``: MOF selection over ``factors`` or least squares on ``terms``.

    Confirmation points of ``data`` (its ``confirmation`` column) and every row of
    ``confirm`` (a user's own confirmation table: DataFrame, Dataset or path) are held out
    of the fit; ``model.confirmation`` states how the model predicts them
    (:mod:`tunnelsid.model.confirmation`). ``options`` are the keyword options of
    :func:`fit_mof` (with factors) or :func:`fit_terms` (with terms); any other raises
    BadInput naming it.

    ``exclude_outliers``: when the fit flags bad points (``model.info['outliers']``,
    :func:`tunnelsid.model.stats.outlier_test`), fit again in the same way without them;
    the result's history holds the fit on all points and ``info['excluded_outliers']`` the
    points set aside (``row`` of ``data``, ``point`` label, ``residual``, ``studentised``,
    ``p_value``).

    Chunked data is streamed (:func:`tunnelsid.model.streaming.fit_streamed`, never more
    than a chunk in memory): a dask-backed Dataset, a zarr store, a folder of campaign
    folders or a list of sources; ``stream=True`` streams any source (a large netCDF file),
    ``stream=False`` loads it. ``scheduler``: a ``distributed.Client`` or a scheduler
    address; the chunks' partial statistics are then computed on the cluster's workers.
    """
    if stream is None:
        from ..chunked import is_chunked

        stream = scheduler is not None or is_chunked(data)
    if stream:
        if confirm is not None or exclude_outliers:
            raise BadInput(
                "fit: confirm= and exclude_outliers need the data in memory (not streamed)"
            )
        if terms is not None and factors is not None:
            raise BadInput("fit: give either factors (MOF selection) or terms, not both")
        if terms is None and not factors:
            raise BadInput("fit: give the factors to select terms from, or explicit terms")
        if isinstance(factors, str):
            factors = [f.strip() for f in factors.split(",") if f.strip()]
        return _fit_streamed(data, response, factors, max_order, terms, scheduler, options)
    data = _table(data)  # a path is read once, for the fit and for the outliers' labels
    model = _fit_once(data, response, factors, max_order, terms, confirm, None, **options)
    if not exclude_outliers or not _flagged(model):
        return model
    from .. import data as tsdata
    from .history import version_entry

    frame = tsdata.to_frame(data)
    original = np.arange(len(frame))  # data rows of the rows kept so far
    excluded: list[dict[str, Any]] = []
    history = [*model.history]
    n_frozen = 0
    for round_ in range(1, MAX_EXCLUSION_ROUNDS + 1):
        history.append(version_entry(model, "all points" if round_ == 1 else model.info["label"]))
        rows = [int(r) for r in model.info["outlier_rows"]]  # rows of the data as given
        excluded += [
            {**o, "point": lab}
            for o, lab in zip(model.info["outliers"], tsdata.point_labels(data, rows), strict=False)
        ]
        stuck = [st for st in model.info.get("stuck_readings") or [] if st["row"] not in rows]
        frozen = [int(st["row"]) for st in stuck]
        excluded += [  # repeats of a frozen channel (tunnelsid.model.stats.stuck_readings)
            {**st, "kind": "stuck reading", "point": lab}
            for st, lab in zip(stuck, tsdata.point_labels(data, frozen), strict=True)
        ]
        n_frozen += len(frozen)
        drop = np.isin(original, rows + frozen)
        frame = frame.loc[~drop].reset_index(drop=True)
        original = original[~drop]
        model = _fit_once(frame, response, factors, max_order, terms, confirm, original, **options)
        shown = ", ".join(
            f"point {e['point']}" if e["point"] is not None else f"row {e['row']}" for e in excluded
        )
        model.info["label"] = f"excluding {len(excluded)} outliers ({shown})" + (
            f", {n_frozen} of them stuck readings" if n_frozen else ""
        )
        if not _flagged(model):
            break
    model.history = history
    model.info["excluded_outliers"] = excluded
    return model


#: exclude_outliers fits again without the flagged points until none is flagged, at most
#: this many times (a gross bad point can hide smaller ones behind the noise it adds).
MAX_EXCLUSION_ROUNDS = 4


def _flagged(model: Model) -> bool:
    return bool(model.info.get("n_outliers") or model.info.get("stuck_readings"))


def _fit_once(data, response, factors, max_order, terms, confirm, data_rows, /, **options) -> Model:
    # data_rows (the data's own rows of a table with rows set aside) is fit's, no option
    hidden = {"data_rows"}
    rows = {} if data_rows is None else {"data_rows": data_rows}
    if terms is not None:
        if factors is not None:
            raise BadInput("fit: give either factors (MOF selection) or terms, not both")
        _check_options(fit_terms, options, "least squares on terms", hidden=hidden)
        model = fit_terms(data, response, terms, **options, **rows)
    else:
        if not factors:
            raise BadInput("fit: give the factors to select terms from, or explicit terms")
        if isinstance(factors, str):
            factors = [f.strip() for f in factors.split(",") if f.strip()]
        _check_options(fit_mof, options, "MOF selection", hidden=hidden)
        model = fit_mof(data, response, list(factors), max_order=max_order or 3, **options, **rows)
    if confirm is not None:
        from .. import data as tsdata
        from .confirmation import attach_confirmation

        _, held_out = tsdata.split_confirmation(data, confirm)
        source = "table" if model.confirmation is None else "campaign+table"
        attach_confirmation(model, held_out, source=source)
    return model


#: Parameters of the fitters that ``fit`` passes itself (not options).
_FIT_ARGUMENTS = {"data", "response", "factors", "max_order", "terms"}


def _check_options(
    fitter: Any,
    options: dict[str, Any],
    how: str,
    more: Sequence[str] = (),
    hidden: set[str] = frozenset(),
) -> None:
    """BadInput naming the first option that ``fitter`` (or the ``more`` names) does not take
    (``hidden``: parameters ``fit`` passes itself)."""
    params = inspect.signature(fitter).parameters.values()
    kinds = (inspect.Parameter.POSITIONAL_OR_KEYWORD, inspect.Parameter.KEYWORD_ONLY)
    names = {p.name for p in params if p.kind in kinds} | set(more)
    allowed = sorted(names - _FIT_ARGUMENTS - set(hidden))
    unknown = [k for k in options if k not in allowed]
    if unknown:
        listed = ", ".join(sorted([*allowed, "confirm", "exclude_outliers"]))
        raise BadInput(f"fit: unknown option {unknown[0]!r} for {how} (options: {listed})")


def _fit_streamed(data, response, factors, max_order, terms, scheduler, options) -> Model:
    from ..chunked import READ_ROWS, open_chunked
    from .streaming import fit_streamed

    read_rows = options.pop("read_rows", READ_ROWS)
    if options.pop("splines", None):
        raise BadInput("fit: splines (a local basis from the levels) needs the data in memory")
    options.pop("n_knots", None)
    from .mof import OPTION_NAMES

    weights = options.pop("weights", None)
    if weights is not None and not (isinstance(weights, str) and weights == "auto"):
        raise BadInput(
            "fit: weights need the data in memory (a streamed fit weights every point equally)"
        )
    mof_names = [k for k in OPTION_NAMES if k != "factors"] if factors is not None else []
    _check_options(fit_streamed, options, "a streamed fit", mof_names, hidden={"table", "client"})
    table = open_chunked(data, rows=read_rows)
    if factors is not None:
        options["max_order"] = max_order or 3
    client, own = _client(scheduler)
    try:
        return fit_streamed(
            table,
            response,
            factors=None if factors is None else list(factors),
            terms=terms,
            client=client,
            **options,
        )
    finally:
        if own:
            client.close()


def _client(scheduler: Any) -> tuple[Any, bool]:
    """(client, whether we opened it) for a Client, an address or None."""
    if scheduler is None:
        return None, False
    try:
        from distributed import Client
    except ImportError:
        raise BadInput(
            "fit: scheduler= needs dask.distributed (pip install tunnelsid[scale])"
        ) from None
    if isinstance(scheduler, Client):
        return scheduler, False
    if not isinstance(scheduler, str) or not scheduler.strip():
        raise BadInput(f"fit: scheduler {scheduler!r}: expected an address such as tcp://host:8786")
    try:
        return Client(scheduler.strip(), timeout="10s"), True
    except (OSError, TimeoutError) as exc:
        raise BadInput(f"fit: cannot reach the dask scheduler {scheduler!r} ({exc})") from None
