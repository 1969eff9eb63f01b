"""The campaign file (``designs/*campaign*.toml``, ``designs/demo.toml``).

``load_campaign(path) -> CampaignConfig`` reads and validates it; every error is a
``BadInput`` naming the file and the field. Paths inside are relative to the campaign file.
Units: angles deg, qbar Pa, time s (rig clock), bridge outputs mV/V.

Sections
--------

``[campaign]``
    ``name``; ``rig`` (path of the rig file); ``[campaign.rig_overrides]`` (keys passed to
    ``open_rig(rig, **overrides)``, e.g. ``speed = 40`` for the simulator, ``port``).

``[design]``
    One of: ``matrix = "m.csv"`` (a test matrix: factor columns, optional run_order, block,
    replicate, point, check_standard), ``spec = "d.toml"`` (a design spec file), or the
    design spec inline: the ``[design]`` keys of CONVENTIONS ("Design spec": kind, model,
    runs, replicates, seed, ...) with the factors as ``[design.factors.<name>]`` tables.

``[conditions]``
    Setpoints held for every wind-on point that the design does not set, e.g. ``qbar = 1500``
    and ``beta = 0``.

``[acquisition]``
    ``samples`` per point and ``rate`` (Hz): the acquisition lasts samples / rate s.
    Settling is the rig's rule (``tunnelsid.rig.base.SettleRule``); these keys change its
    parts for this campaign, each defaulting to the rig file's: ``hold`` (s the readbacks
    must stay within ``tolerance``, a table per channel in its units; the rig's: its axis
    tolerances, qbar its relative flow tolerance, at least 5 Pa), ``balance_stability``
    (mV/V: then no bridge may drift by more than this over a hold window, least-squares
    slope x window length; 0 switches the check off), ``settle_timeout`` (s, rig clock:
    longer is a rig fault, a stuck actuator). Limits (refused when the file is read):
    samples <= 10^6, rate <= 10^5 Hz, hold <= 600 s, settle_timeout <= 1 day.

``[zeros]``
    Wind-off zeros at the start, after every ``every`` data points (0: start and end only) and
    at the end, at ``attitude`` (default alpha 0, beta 0); ``samples`` (default acquisition's).

``[tares]``
    ``mode``: ``fit`` (W and CG from the wind-off tare polar), ``polar`` (interpolate the
    polar in alpha) or ``off``; ``alpha``: the tare-polar angles; ``every``: repeat the polar
    after this many data points (0: at the start only).

``[reduction]``
    ``calibration``: ``"rig"`` (the rig file's ``[balance]``) or a table C1, C2, capacity;
    ``S``, ``c``, ``b``, ``mrc`` (default: the rig file's ``[model]``); ``moment_transfer``;
    ``blockage``, ``eps_solid``, ``wake_blockage``, ``lift_interference``, ``delta``,
    ``tunnel_area`` (the wall corrections, off by default); ``q_min`` (Pa).

``[live]``
    ``every`` (refit after this many data points, 0 = off), ``responses`` (coefficients),
    ``method``: ``terms`` (least squares on ``model``: ``"design"`` for the design's model
    terms, a named model or a term list) or ``mof`` (MOF term selection up to ``max_order``
    from sufficient statistics accumulated point by point); ``splines`` (table factor ->
    order 1..3: the local smooth basis the sequential strategy's models search, e.g.
    ``{alpha = 3}``).

``[confirmation]``
    Confirmation points held out of every fit: ``points`` (a count) or ``fraction`` (of the
    design's runs, rounded, at least 1), ``seed`` (default 1). They are the first points of
    a scrambled Sobol sequence inside the design's region (its constraints honoured; the
    box of the matrix for a CSV matrix), randomised into the run order, journalled with
    origin ``confirmation`` and marked 1 in the dataset's ``confirmation`` column.

``[stop]``
    ``pse_target`` (table response -> PSE: stop when every listed response meets it),
    ``min_points`` (never stop before), ``augment`` (points to add per round when the design
    is exhausted and a target is not met, 0 = never), ``augment_rounds``, ``criterion``
    (``d`` | ``i`` | ``live``), ``max_points`` (data points, hard cap: the point budget).
    ``criterion = "live"`` is the sequential database strategy
    (:mod:`tunnelsid.campaign.sequential`): after the planned points, each round fits the
    competing models, stops when every target of ``confirmation_rms`` (table response ->
    rms error on the confirmation points) and ``interval_target`` (table response -> largest
    95 % prediction half width over the region) is met, else adds ``augment`` points where
    the prediction variance and the models' disagreement are highest, ordered for travel,
    until ``augment_rounds`` or ``max_points`` is spent.
"""

from __future__ import annotations

import hashlib
import os
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from ..errors import BadInput
from ..validate import integer as _int
from ..validate import number as _num
from ..validate import read_toml

_SECTIONS = {
    "campaign",
    "design",
    "conditions",
    "acquisition",
    "zeros",
    "tares",
    "reduction",
    "live",
    "stop",
    "confirmation",
}


@dataclass(frozen=True)
class Acquisition:
    """``[acquisition]``; the settle keys (None / empty: the rig's) change the rig's
    settle rule (``tunnelsid.rig.base.SettleRule.changed``)."""

    samples: int = 100
    rate: float = 500.0
    hold: float | None = None
    tolerance: dict[str, float] = field(default_factory=dict)
    balance_stability: float | None = None
    settle_timeout: float | None = None

    @property
    def duration(self) -> float:
        return self.samples / self.rate

    def settle_changes(self) -> dict[str, Any]:
        """The keyword arguments of ``SettleRule.changed`` this campaign gives."""
        given = {
            "tolerance": self.tolerance or None,
            "hold": self.hold,
            "timeout": self.settle_timeout,
            "balance_stability": self.balance_stability,
        }
        return {k: v for k, v in given.items() if v is not None}


@dataclass(frozen=True)
class ZeroPlan:
    every: int = 0
    attitude: dict[str, float] = field(default_factory=lambda: {"alpha": 0.0, "beta": 0.0})
    samples: int | None = None


@dataclass(frozen=True)
class TarePlan:
    mode: str = "fit"
    alpha: tuple[float, ...] = (-4.0, 0.0, 4.0, 8.0, 12.0, 16.0, 20.0)
    every: int = 0


@dataclass(frozen=True)
class LiveSettings:
    every: int = 0
    responses: tuple[str, ...] = ("CL", "CD", "Cm")
    model: Any = "design"
    method: str = "terms"
    max_order: int = 3
    splines: dict[str, int] = field(default_factory=dict)


@dataclass(frozen=True)
class StopRules:
    pse_target: dict[str, float] = field(default_factory=dict)
    min_points: int = 0
    augment: int = 0
    augment_rounds: int = 1
    criterion: str = "i"
    max_points: int | None = None
    confirmation_rms: dict[str, float] = field(default_factory=dict)
    interval_target: dict[str, float] = field(default_factory=dict)


@dataclass(frozen=True)
class ConfirmationPlan:
    """``[confirmation]``: how many points to hold out (``points``, or ``fraction`` of the
    design's runs) and the seed of their Sobol sequence."""

    points: int = 0
    fraction: float = 0.0
    seed: int = 1

    def count(self, n_design: int) -> int:
        """Confirmation points for a design of ``n_design`` runs (0: none)."""
        if self.points:
            return self.points
        if self.fraction:
            return max(1, int(round(self.fraction * n_design)))
        return 0


@dataclass(frozen=True)
class CampaignConfig:
    """A validated campaign file. ``text`` is the file as read (copied into the folder)."""

    source: Path
    text: str
    name: str
    rig: Path
    rig_overrides: dict[str, Any]
    design: dict[str, Any]
    conditions: dict[str, float]
    acquisition: Acquisition
    zeros: ZeroPlan
    tares: TarePlan
    reduction: dict[str, Any]
    live: LiveSettings
    stop: StopRules
    confirmation: ConfirmationPlan = field(default_factory=ConfirmationPlan)

    @property
    def sha256(self) -> str:
        return hashlib.sha256(self.text.encode("utf-8")).hexdigest()


#: Limits of ``[acquisition]`` and ``[zeros]``, checked when the file is read (before the
#: tunnel moves): samples per acquisition, sample rate (Hz), hold and settle time (s).
MAX_SAMPLES = 1_000_000
MAX_RATE = 100_000.0
MAX_HOLD = 600.0
MAX_SECONDS = 86_400.0


def load_campaign(path: str | os.PathLike) -> CampaignConfig:
    """Read and validate a campaign file; paths inside resolve against its folder."""
    p = Path(path)
    raw, text = read_toml(p, "campaign file")
    return campaign_from_dict(raw, p, text)


def campaign_from_dict(raw: Mapping[str, Any], source: Path, text: str = "") -> CampaignConfig:
    """Validate a parsed campaign mapping (``source`` names it and anchors relative paths)."""
    where = str(source)
    base = source.parent
    _known(raw, _SECTIONS, where, prefix="")

    camp = _table(raw, "campaign", where)
    _known(camp, {"name", "rig", "rig_overrides"}, where, "campaign")
    if "rig" not in camp:
        raise BadInput(f"{where}: campaign.rig: missing (the rig file path)")
    rig = _path(camp["rig"], base, f"{where}: campaign.rig")
    overrides = camp.get("rig_overrides", {})
    if not isinstance(overrides, Mapping):
        raise BadInput(f"{where}: campaign.rig_overrides: expected a table")

    design = _design(_table(raw, "design", where), base, where)

    conditions = {
        str(k): _num(v, f"{where}: conditions.{k}")
        for k, v in _table(raw, "conditions", where).items()
    }

    a = _table(raw, "acquisition", where)
    w = f"{where}: acquisition"
    _known(
        a,
        {"samples", "rate", "hold", "tolerance", "balance_stability", "settle_timeout"},
        where,
        "acquisition",
    )
    tol = a.get("tolerance", {})
    if not isinstance(tol, Mapping):
        raise BadInput(f"{w}.tolerance: expected a table channel -> tolerance")
    acquisition = Acquisition(
        samples=_int(a.get("samples", 100), f"{w}.samples", minimum=2, maximum=MAX_SAMPLES),
        rate=_num(a.get("rate", 500.0), f"{w}.rate", positive=True, maximum=MAX_RATE),
        hold=(_num(a["hold"], f"{w}.hold", nonneg=True, maximum=MAX_HOLD) if "hold" in a else None),
        tolerance={str(k): _num(v, f"{w}.tolerance.{k}", positive=True) for k, v in tol.items()},
        balance_stability=(
            _num(a["balance_stability"], f"{w}.balance_stability", nonneg=True)
            if "balance_stability" in a
            else None
        ),
        settle_timeout=(
            _num(a["settle_timeout"], f"{w}.settle_timeout", positive=True, maximum=MAX_SECONDS)
            if "settle_timeout" in a
            else None
        ),
    )

    z = _table(raw, "zeros", where)
    w = f"{where}: zeros"
    _known(z, {"every", "attitude", "samples"}, where, "zeros")
    att = z.get("attitude", {"alpha": 0.0, "beta": 0.0})
    if not isinstance(att, Mapping):
        raise BadInput(f"{w}.attitude: expected a table, e.g. {{alpha = 0, beta = 0}}")
    zeros = ZeroPlan(
        every=_int(z.get("every", 0), f"{w}.every", minimum=0),
        attitude={str(k): _num(v, f"{w}.attitude.{k}") for k, v in att.items()},
        samples=None
        if "samples" not in z
        else _int(z["samples"], f"{w}.samples", minimum=2, maximum=MAX_SAMPLES),
    )

    t = _table(raw, "tares", where)
    w = f"{where}: tares"
    _known(t, {"mode", "alpha", "every"}, where, "tares")
    mode = t.get("mode", "fit")
    if mode not in ("fit", "polar", "off"):
        raise BadInput(f"{w}.mode: {mode!r}: expected fit, polar or off")
    alphas = t.get("alpha", list(TarePlan.alpha))
    if not isinstance(alphas, list) or not alphas:
        raise BadInput(f"{w}.alpha: expected a list of angles (deg)")
    alphas_t = tuple(_num(x, f"{w}.alpha[{i}]") for i, x in enumerate(alphas))
    if mode != "off" and len(set(alphas_t)) < 2:
        raise BadInput(f"{w}.alpha: the tare polar needs at least two distinct angles")
    tares = TarePlan(
        mode=mode, alpha=alphas_t, every=_int(t.get("every", 0), f"{w}.every", minimum=0)
    )

    r = _table(raw, "reduction", where)
    _known(
        r,
        {
            "calibration",
            "S",
            "c",
            "b",
            "mrc",
            "moment_transfer",
            "blockage",
            "eps_solid",
            "wake_blockage",
            "lift_interference",
            "delta",
            "tunnel_area",
            "q_min",
        },
        where,
        "reduction",
    )
    reduction = dict(r)
    cal = reduction.get("calibration", "rig")
    if not (cal == "rig" or isinstance(cal, Mapping)):
        raise BadInput(
            f'{where}: reduction.calibration: expected "rig" or a table C1, C2, capacity'
        )
    for key in ("S", "c", "b", "eps_solid", "delta", "tunnel_area", "q_min"):
        if key in reduction:
            _num(reduction[key], f"{where}: reduction.{key}")
    for key in ("moment_transfer", "blockage", "wake_blockage", "lift_interference"):
        if key in reduction and not isinstance(reduction[key], bool):
            raise BadInput(f"{where}: reduction.{key}: expected true or false")

    lv = _table(raw, "live", where)
    w = f"{where}: live"
    _known(lv, {"every", "responses", "model", "method", "max_order", "splines"}, where, "live")
    responses = lv.get("responses", list(LiveSettings.responses))
    if not isinstance(responses, list) or not all(isinstance(x, str) for x in responses):
        raise BadInput(f"{w}.responses: expected a list of coefficient names")
    from ..data import variable_role

    for i, name in enumerate(responses):
        if variable_role(None, name) != "response":
            raise BadInput(
                f"{w}.responses[{i}]: {name!r} is not a response the reduction gives"
                " (CL, CD, CY, CX, CZ, Cl, Cm, Cn, their variants such as Cl_s, or loads)"
            )
    model = lv.get("model", "design")
    if not isinstance(model, (str, list)):
        raise BadInput(f'{w}.model: expected "design", a model name or a list of terms')
    if isinstance(model, (list,)) or model not in (
        "design",
        "linear",
        "interaction",
        "quadratic",
        "cubic",
    ):
        from ..terms import parse_terms

        try:
            parse_terms(model)
        except BadInput as exc:
            raise BadInput(f"{w}.model: {exc}") from None
    method = lv.get("method", "terms")
    if method not in ("terms", "mof"):
        raise BadInput(f"{w}.method: {method!r}: expected terms or mof")
    live = LiveSettings(
        every=_int(lv.get("every", 0), f"{w}.every", minimum=0),
        responses=tuple(responses),
        model=model,
        method=method,
        max_order=_int(lv.get("max_order", 3), f"{w}.max_order", minimum=1),
        splines=_splines(lv.get("splines", {}), f"{w}.splines"),
    )

    s = _table(raw, "stop", where)
    w = f"{where}: stop"
    _known(
        s,
        {
            "pse_target",
            "min_points",
            "augment",
            "augment_rounds",
            "criterion",
            "max_points",
            "confirmation_rms",
            "interval_target",
        },
        where,
        "stop",
    )
    pse = s.get("pse_target", {})
    if not isinstance(pse, Mapping):
        raise BadInput(f"{w}.pse_target: expected a table response -> PSE")
    crit = s.get("criterion", "i")
    if crit not in ("d", "i", "live"):
        raise BadInput(f"{w}.criterion: {crit!r}: expected d, i or live")
    targets = {}
    for key in ("confirmation_rms", "interval_target"):
        t = s.get(key, {})
        if not isinstance(t, Mapping):
            raise BadInput(f"{w}.{key}: expected a table response -> target")
        targets[key] = {str(k): _num(v, f"{w}.{key}.{k}", positive=True) for k, v in t.items()}
        if targets[key] and crit != "live":
            raise BadInput(f'{w}.{key}: a target of the sequential strategy (criterion = "live")')
    stop = StopRules(
        pse_target={str(k): _num(v, f"{w}.pse_target.{k}", positive=True) for k, v in pse.items()},
        min_points=_int(s.get("min_points", 0), f"{w}.min_points", minimum=0),
        augment=_int(s.get("augment", 0), f"{w}.augment", minimum=0),
        augment_rounds=_int(s.get("augment_rounds", 1), f"{w}.augment_rounds", minimum=0),
        criterion=crit,
        max_points=None
        if "max_points" not in s
        else _int(s["max_points"], f"{w}.max_points", minimum=1),
        **targets,
    )
    if stop.criterion == "live" and not (
        stop.confirmation_rms or stop.interval_target or stop.max_points
    ):
        raise BadInput(
            f'{w}: criterion = "live" needs a target (confirmation_rms, interval_target) or a'
            " budget (max_points)"
        )
    for name in stop.pse_target:
        if name not in live.responses:
            raise BadInput(
                f"{w}.pse_target.{name}: not one of live.responses {list(live.responses)}"
                " (its target could never be met)"
            )
    if (stop.pse_target or stop.augment) and live.every == 0:
        raise BadInput(
            f"{where}: stop: pse_target and augment need the live model (live.every > 0)"
        )
    if stop.augment and "spec" not in design:
        raise BadInput(
            f"{where}: stop.augment: augmentation needs the design spec (factor ranges), "
            "not a bare matrix"
        )
    c = _table(raw, "confirmation", where)
    w = f"{where}: confirmation"
    _known(c, {"points", "fraction", "seed"}, where, "confirmation")
    if "points" in c and "fraction" in c:
        raise BadInput(f"{w}: give points or fraction, not both")
    fraction = 0.0
    if "fraction" in c:
        fraction = _num(c["fraction"], f"{w}.fraction", positive=True)
        if fraction >= 1.0:
            raise BadInput(f"{w}.fraction: {fraction!r}: expected a fraction below 1")
    confirmation = ConfirmationPlan(
        points=_int(c.get("points", 0), f"{w}.points", minimum=0),
        fraction=fraction,
        seed=_int(c.get("seed", 1), f"{w}.seed", minimum=0),
    )
    return CampaignConfig(
        source=source,
        text=text,
        name=str(camp.get("name", source.stem)),
        rig=rig,
        rig_overrides=dict(overrides),
        design=design,
        conditions=conditions,
        acquisition=acquisition,
        zeros=zeros,
        tares=tares,
        reduction=reduction,
        live=live,
        stop=stop,
        confirmation=confirmation,
    )


def _splines(v: Any, where: str) -> dict[str, int]:
    if not isinstance(v, Mapping):
        raise BadInput(f"{where}: expected a table factor -> spline order, e.g. {{alpha = 3}}")
    out = {}
    for k, order in v.items():
        out[str(k)] = _int(order, f"{where}.{k}", minimum=1)
        if out[str(k)] > 3:
            raise BadInput(f"{where}.{k}: {order!r}: the spline order must be 1, 2 or 3")
    return out


def _design(d: dict[str, Any], base: Path, where: str) -> dict[str, Any]:
    """``{"matrix": Path}`` or ``{"spec": dict, "spec_source": str}``."""
    if not d:
        raise BadInput(f"{where}: design: missing (matrix, spec or an inline spec)")
    given = [k for k in ("matrix", "spec") if k in d]
    inline = "factors" in d
    if len(given) + int(inline) != 1:
        raise BadInput(
            f'{where}: design: give exactly one of matrix = "...csv", spec = "...toml" '
            "or inline [design.factors.*]"
        )
    if "matrix" in d:
        if len(d) > 1:
            extra = sorted(set(d) - {"matrix"})[0]
            raise BadInput(f"{where}: design.{extra}: not allowed beside design.matrix")
        return {"matrix": _path(d["matrix"], base, f"{where}: design.matrix")}
    if "spec" in d:
        path = _path(d["spec"], base, f"{where}: design.spec")
        spec, _ = read_toml(path, "design spec")
        return {"spec": spec, "spec_source": str(path)}
    factors = d["factors"]
    if not isinstance(factors, Mapping) or not factors:
        raise BadInput(f"{where}: design.factors: expected one table per factor")
    spec = {"factors": dict(factors), "design": {k: v for k, v in d.items() if k != "factors"}}
    return {"spec": spec, "spec_source": f"{where} [design]"}


def _path(v: Any, base: Path, where: str) -> Path:
    if not isinstance(v, str) or not v:
        raise BadInput(f"{where}: expected a file path")
    p = Path(v)
    p = p if p.is_absolute() else base / p
    if not p.is_file():
        raise BadInput(f"{where}: {v!r} not found (resolved to {p})")
    return p.resolve()


def _table(raw: Mapping[str, Any], key: str, where: str) -> dict[str, Any]:
    v = raw.get(key, {})
    if not isinstance(v, Mapping):
        raise BadInput(f"{where}: {key}: expected a table [{key}]")
    return dict(v)


def _known(section: Mapping[str, Any], allowed: set[str], where: str, prefix: str) -> None:
    for k in section:
        if k not in allowed:
            name = f"{prefix}.{k}" if prefix else k
            raise BadInput(f"{where}: {name}: unknown field (expected one of {sorted(allowed)})")
