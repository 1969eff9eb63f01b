"""Physical names for the effects the missing-effect search can find.

Each name is what a tunnel engineer would call the effect, with one sentence of why it
happens. Names depend only on the variables involved and the kind of candidate family.
"""

from __future__ import annotations

import re
from collections.abc import Sequence

from ..data import units_of
from ..terms import format_number

#: Plain words for conventional variables.
WORDS: dict[str, str] = {
    "alpha": "angle of attack",
    "beta": "sideslip",
    "de": "elevator",
    "da": "aileron",
    "dr": "rudder",
    "mach": "Mach number",
    "qbar": "dynamic pressure",
    "V": "airspeed",
    "p_hat": "roll rate",
    "q_hat": "pitch rate",
    "r_hat": "yaw rate",
    "p": "roll rate",
    "q": "pitch rate",
    "r": "yaw rate",
    "alpha_dot": "rate of alpha",
    "time": "time",
    "run_order": "run order",
}

_PAIRS: dict[frozenset[str], tuple[str, str]] = {
    frozenset({"alpha", "beta"}): (
        "sideslip/alpha coupling",
        "the dihedral (sideslip) effect changes with alpha",
    ),
    frozenset({"alpha", "de"}): (
        "elevator/alpha coupling",
        "elevator effectiveness changes with alpha (tail flow and downwash change)",
    ),
    frozenset({"alpha", "da"}): (
        "aileron/alpha coupling",
        "aileron effectiveness changes with alpha (flow separation over the wing)",
    ),
    frozenset({"alpha", "dr"}): (
        "rudder/alpha coupling",
        "rudder effectiveness changes with alpha (the fin is shielded at high alpha)",
    ),
    frozenset({"beta", "dr"}): (
        "rudder/sideslip coupling",
        "rudder effectiveness changes with sideslip",
    ),
    frozenset({"beta", "da"}): (
        "aileron/sideslip coupling",
        "aileron effectiveness changes with sideslip",
    ),
    frozenset({"alpha", "mach"}): (
        "Mach/alpha coupling",
        "compressibility changes the lift-curve slope and the break",
    ),
    frozenset({"de", "mach"}): (
        "elevator/Mach coupling",
        "control effectiveness changes with compressibility",
    ),
}

_COVARIATES: dict[str, tuple[str, str]] = {
    "qbar": (
        "dynamic-pressure dependence",
        "Reynolds number or aeroelastic deformation changes the response with qbar",
    ),
    "V": (
        "airspeed dependence",
        "Reynolds number or aeroelastic deformation changes the response with airspeed",
    ),
    "mach": ("Mach dependence", "compressibility changes the response with Mach number"),
    "time": (
        "drift with time",
        "balance thermal drift or a slowly changing flow condition over the campaign",
    ),
    "run_order": (
        "drift with run order",
        "balance thermal drift or a slowly changing flow condition over the campaign",
    ),
    "alpha_dot": (
        "unsteady lag: alpha_dot history",
        "the flow lags the motion, so the response depends on the rate of alpha",
    ),
    "q": ("pitch-rate damping", "the response depends on the body pitch rate"),
    "q_hat": ("pitch-rate damping", "the response depends on the non-dimensional pitch rate"),
    "p": ("roll-rate damping", "the response depends on the body roll rate"),
    "p_hat": ("roll-rate damping", "the response depends on the non-dimensional roll rate"),
    "r": ("yaw-rate damping", "the response depends on the body yaw rate"),
    "r_hat": ("yaw-rate damping", "the response depends on the non-dimensional yaw rate"),
    "beta": ("sideslip effect", "beta varies in the data and the response follows it"),
    "de": ("elevator effect", "de varies in the data and the response follows it"),
    "da": ("aileron effect", "da varies in the data and the response follows it"),
    "dr": ("rudder effect", "dr varies in the data and the response follows it"),
}

_CATEGORIES: dict[str, tuple[str, str]] = {
    "block": ("block offset", "day, entry or configuration change between blocks"),
    "run": ("run-to-run offset", "re-zero, model re-mount or tunnel restart between runs"),
    "config": ("configuration offset", "the configuration changes the response"),
    "configuration": ("configuration offset", "the configuration changes the response"),
    "entry": ("entry offset", "tunnel entry, model installation or balance change"),
    "day": ("day-to-day offset", "tunnel conditions or balance zero change between days"),
}

_TEMPERATURE = re.compile(r"(temp|^t_|_t$|^t\d|^tt$|^t0$)", re.IGNORECASE)
_PRESSURE = re.compile(r"(press|^p0$|^ps$|^pt$|^p_static|^p_total|baro)", re.IGNORECASE)


def word(var: str) -> str:
    """The plain word for a variable (its own name when unknown)."""
    if var in WORDS:
        return WORDS[var]
    if var.startswith("d_"):
        return f"{var[2:]} deflection"
    return var


def _unit_text(var: str) -> str:
    u = units_of(var)
    return f" {u}" if u and u not in ("1", "-") else ""


def higher_order(var: str, order: int) -> tuple[str, str]:
    return (
        f"nonlinear {var} dependence",
        f"the response curves in {var} beyond the model's order {order} in {var}",
    )


def interaction(a: str, b: str, *more: str) -> tuple[str, str]:
    if more:
        names = [a, b, *more]
        return (
            f"{'/'.join(names)} interaction",
            f"the {word(a)}/{word(b)} coupling changes with {', '.join(word(m) for m in more)}",
        )
    key = frozenset({a, b})
    if key in _PAIRS:
        return _PAIRS[key]
    return (f"{a}/{b} interaction", f"the {word(a)} effect changes with {word(b)}")


def break_in(var: str, knot: float) -> tuple[str, str]:
    c = format_number(knot)
    if var == "alpha":
        return (
            f"stall break near alpha = {c} deg",
            f"the slope in alpha changes abruptly near {c} deg (flow separation)",
        )
    if var in ("de", "da", "dr") or var.startswith("d_"):
        return (
            f"control break near {var} = {c} deg",
            f"the {word(var)} effectiveness changes abruptly near {c} deg"
            " (saturation or flow separation over the surface)",
        )
    if var == "beta":
        return (
            f"sideslip break near beta = {c} deg",
            f"the sideslip slope changes abruptly near {c} deg (vortex breakdown or separation)",
        )
    return (
        f"break in {var} near {var} = {c}{_unit_text(var)}",
        f"the slope in {word(var)} changes abruptly near {c}{_unit_text(var)}",
    )


def coupling_break(x: str, z: str, knot: float) -> tuple[str, str]:
    """The z derivative changes past a break in x (``z*max(x-c,0)``)."""
    c = format_number(knot)
    pair = interaction(x, z)[0]
    return (
        f"{pair} break near {x} = {c}{_unit_text(x)}",
        f"the {word(z)} effect changes abruptly near {x} = {c}{_unit_text(x)}"
        + (" (flow separation changes the derivative)" if x == "alpha" else ""),
    )


def covariate(var: str) -> tuple[str, str]:
    if var in _COVARIATES:
        return _COVARIATES[var]
    if var.endswith("_dot"):
        base = var[:-4]
        return (
            f"unsteady lag: {var} history",
            f"the flow lags the motion, so the response depends on the rate of {base}",
        )
    if _TEMPERATURE.search(var):
        return (
            "temperature dependence",
            f"the response follows {var}: balance thermal sensitivity, or air density and"
            " Reynolds number changing with temperature",
        )
    if _PRESSURE.search(var):
        return (
            "pressure dependence",
            f"the response follows {var}: Reynolds number or a balance or tunnel pressure effect",
        )
    if var.startswith("d_"):
        return (f"{var[2:]} effect", f"{var} varies in the data and the response follows it")
    return (
        f"dependence on {var}",
        f"{var} is recorded but not in the model, and the residual follows it",
    )


def sweep(var_hinge: str | None = None, knot: float | None = None) -> tuple[str, str]:
    text = (
        "the response depends on the direction the factor was approached"
        " (flow separation and reattachment at different angles)"
    )
    if var_hinge is not None and knot is not None:
        text += f", from {var_hinge} = {format_number(knot)}{_unit_text(var_hinge)} on"
    return ("sweep-direction hysteresis", text)


def category(var: str) -> tuple[str, str]:
    if var in _CATEGORIES:
        return _CATEGORIES[var]
    return (f"{var} offset", f"the response shifts between the levels of {var}")


def with_interactions(explanation: str, modifier: str, factors: Sequence[str]) -> str:
    """Extend an explanation when the chosen terms also change the factors' effects."""
    others = [f for f in dict.fromkeys(factors) if f != modifier]
    if not others:
        return explanation
    return explanation + f"; it also changes the {', '.join(others)} effect with {modifier}"


def lag(rate_var: str, lags_ms: Sequence[int]) -> tuple[str, str]:
    """An unsteady lag found through lag states of a rate (``alpha_dot_lag125ms``)."""
    if not lags_ms:
        return covariate(rate_var)
    ms = lags_ms[0]
    return (
        f"unsteady lag: {rate_var} history",
        f"the flow lags the motion: the response follows {rate_var} through a first-order lag"
        f" of about {ms} ms (indicial decay b = {1000.0 / ms:.3g} 1/s)",
    )
