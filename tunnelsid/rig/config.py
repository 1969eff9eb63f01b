"""The rig file (``rigs/*.toml``): one tunnel, its model, balance, envelope and link.

``load_rig_file(path) -> RigConfig`` reads and validates it; every error is a ``BadInput``
naming the file and the field (``rigs/x.toml: balance.C1: expected 6 rows of 6 numbers``).
Units: angles deg, lengths m, forces N, moments N*m, qbar and p0 Pa, temperatures K, bridge
outputs mV/V, time s (rig clock). Unknown sections are an error (typos do not pass silently);
every section but ``[transport]`` has defaults.

Sections
--------

Overrides (``open_rig(path, port=..., speed=...)``, ``RigConfig.with_overrides``) replace
transport keys, ``[sim]`` keys, ``truth``, ``faults``, ``effects`` or ``unsteady``.

``[transport]`` (CONVENTIONS, "Rig file")
    ``kind``: ``simulated`` (in-process simulated tunnel, no sockets) | ``modbus-tcp`` |
    ``modbus-rtu`` | ``serial-line``. ``host``, ``port``, ``device_id``, ``word_order``
    (``big``: high word first, ABCD; ``little``: CDAB), ``timeout`` (s per request),
    ``retries`` (after the first try), ``backoff`` (s, doubled per retry), ``serial_port``
    (RTU: a device path or ``socket://127.0.0.1:N``), ``baudrate``, ``parity`` (N|E|O),
    ``stream_port`` (optional serial-line balance conditioner for high-rate samples),
    ``stream_baudrate``.

``[[registers]]``
    The register map: ``name``, ``table`` (holding | input | coil | discrete), ``address``
    (0-based), ``type`` (float32 | int16 | uint16 | bit, and float64 | uint32 for clocks and
    counters), ``units``, ``scale`` and ``offset``
    (engineering value = raw * scale + offset; default 1 and 0). A setpoint and its readback
    share a name. When the file gives none, the default map of ``tunnelsid.rig.modbus`` is used
    (the one ``tunnelsid rig serve`` exposes).

``[model]``
    ``name``, ``scale`` (informational, e.g. 0.0667); reference geometry ``S`` (m^2), ``c``
    (m), ``b`` (m); ``mrc`` = position of the moment reference centre relative to the balance
    moment centre in body axes (x forward, y right, z down), m. Reduction:
    ``M_mrc = M_bmc - mrc x F``.

``[balance]``
    Components in the order NF, AF, SF, RM, PM, YM (NF = -Z, AF = -X, SF = Y; RM, PM, YM about
    x, y, z at the balance moment centre); ``components`` may say so (and must, if given, in
    that order). ``capacity`` (6; N, N*m), ``C1`` (6x6, mV/V per N or
    N*m), ``C2`` (6x21 on h(F) = [F_i F_j for i <= j], row-major), bridge output
    ``R = zero + C1 F + C2 h(F)`` (mV/V). ``zero`` (6, mV/V, wind-off zeros at ``T_ref``),
    ``zero_drift`` (6, mV/V per K of T_balance - T_ref), ``T_ref`` (K), ``noise`` (6, mV/V rms
    per raw sample). Optional, as ``tunnelsid calibrate`` writes them: ``extra_terms`` (terms
    of order 3 in NF..YM) with ``C3`` (6 x k), ``uncertainty`` (6; N, N*m: 1-sigma load
    uncertainty of the calibration, carried into the coefficients' error budget) and a
    ``provenance`` table.

``[weight]``
    The metric part: ``W`` (N) and ``cg`` (3, m, relative to the balance moment centre, body
    axes). The support yaws (beta) then pitches (alpha), so gravity in body axes is
    ``W (-sin alpha, 0, cos alpha)`` and its moment at the balance centre is ``cg x F_g``.

``[axes.<name>]`` for alpha, beta, de, da, dr (the model support and control actuators)
    ``limits`` [lo, hi] (envelope, deg), ``rate`` (largest rate, deg/s), ``wn`` (natural
    frequency of the second-order servo, rad/s), ``zeta`` (damping; < 1 overshoots),
    ``tolerance`` (deg, settled when within it for ``[support] hold`` s), ``noise`` (deg rms
    of the readback), ``safe`` (the safe position).

``[support]``
    ``hold`` (s), ``settle_timeout`` (s, rig clock: the default of ``status.wait()``),
    ``balance_stability`` (mV/V, 0 = off): the settle rule, ``tunnelsid.rig.base.SettleRule``.

``[flow]``
    ``limits`` [lo, hi] for qbar (Pa), ``rate`` (Pa/s), ``tau`` (s, first-order fan lag),
    ``turbulence`` (relative rms fluctuation of qbar), ``turbulence_tau`` (s, correlation
    time), ``tolerance`` (relative, for settling), ``p0`` (Pa), ``T_amb`` (K), ``heating``
    (K/s of T0 rise at ``q_ref``), ``q_ref`` (Pa), ``cooling_tau`` (s), ``balance_tau`` (s, lag
    of T_balance behind T0), ``loss_threshold`` (relative: qbar below this fraction of the
    command during an acquisition is a loss of dynamic pressure), ``noise_qbar`` (Pa rms of
    the qbar transducer, besides the turbulence), ``noise_T`` (K rms of T0 and T_balance),
    ``noise_p0`` (Pa rms). These noises, with ``[balance] noise`` and ``[axes.*] noise``,
    are also what tells a frozen sensor from a quiet one: a channel the file gives noise
    (stated in the file: the defaults, the simulator's, never count) that reads one value on
    every sample of an acquisition is a rig fault (``tunnelsid.rig.base.reading_problem``);
    give 0, or no noise, for one that may read constant.

``[envelope]``
    ``combined``: a list of linear inequalities ``{name, coefficients = {alpha = 1, beta = 1},
    max = 30}`` meaning ``sum coefficient * value <= max``, checked with the per-axis limits
    on every setpoint before it is sent.

``[safety]``
    ``warn_pct``, ``abort_pct`` (balance load per component in % of capacity, on raw samples),
    ``combined_abort_pct`` (sum over components of % of capacity / 100, as a percentage).
    The safe state is every axis's ``safe`` and qbar 0.

``[truth]``
    The aerodynamic truth, passed to ``tunnelsid.rig.truth.load_truth``: ``kind = "f16"``
    (default), ``"gtm"``, ``"daveml"``, ``"python"``, ``"database"``.

``[sim]``
    ``speed`` (sim seconds per wall second; 0 = as fast as possible, no sleeping), ``seed``,
    ``dt`` (s, integration step), ``stream_rate`` (Hz, the server's balance stream),
    ``buffer`` (samples kept by the server).

``[[effects]]`` (hidden effects, for testing diagnosis; none by default)
    ``kind = "terms"``: ``coefficient`` (CX, CY, CZ, Cl, Cm, Cn), ``terms`` (CONVENTIONS term
    syntax over any recorded variable: alpha, beta, de, da, dr, qbar, time, T_balance, T0, p0,
    sweep, mach, V, alpha_dot, q) and ``coefficients``: increment = sum c_i term_i.
    ``kind = "lag"``: first-order state ``x_dot = -b(alpha) x + a(alpha) alpha_dot``, increment
    ``-x``; ``a`` and ``b`` are ``{terms, coefficients}`` in alpha (a in 1/deg, b in 1/s).
    ``kind = "hysteresis"``: a relay on ``variable`` (default alpha) that switches on above
    ``on`` and off below ``off``; increment = state * sum c_i term_i.
    Each effect has an optional ``name``.

``[[unsteady]]`` (the indicial model of the truth, active in every mode)
    ``coefficient``, ``a``, ``b`` as for a lag effect, and ``cq`` ``{terms, coefficients}``:
    ``C += (l/V) C_q(alpha) q - x`` with q in deg/s, ``l`` = ``[dynamic] l`` (m).

``[dynamic]``
    ``l`` (m, characteristic length, default c/2), ``max_rate`` (deg/s), ``max_accel``
    (deg/s^2), ``sample_rate`` (Hz, default of ``move``), ``wn`` (rad/s, the stiffer servo
    gain of the oscillation drive while it follows a trajectory).

``[faults]``
    Faults active from the start, by name (see ``tunnelsid.rig.sim.FAULTS``), each ``true`` or
    a table of parameters: ``stuck_actuator = {axis = "alpha"}``, ``loss_of_qbar = true``,
    ``balance_overload = {component = "NF", pct = 150}``, ``silent_peer``,
    ``modbus_exception = {code = 4}``, ``corrupt_frames = {every = 10}``, ``drop_connection``,
    ``nan_readings = {channel = "bridge_NF"}``, ``frozen_readings = {channel = "qbar"}``.
"""

from __future__ import annotations

import copy
import os
from collections.abc import Mapping
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

from ..balance import COMPONENTS, Calibration
from ..data import BODY_COEFFICIENTS
from ..errors import BadInput
from ..validate import integer as _integer
from ..validate import number as _num
from ..validate import read_toml

#: keys of a rig file's [balance] table; the calibration stage writes the same table
BALANCE_KEYS = (
    "capacity",
    "C1",
    "C2",
    "extra_terms",
    "C3",
    "zero",
    "zero_drift",
    "T_ref",
    "noise",
    "uncertainty",
    "provenance",
)
AXES = ("alpha", "beta", "de", "da", "dr")
TRANSPORTS = ("simulated", "modbus-tcp", "modbus-rtu", "serial-line")
#: register types and the 16-bit registers (or bits) each takes
REGISTER_TYPES = {"float32": 2, "float64": 4, "int16": 1, "uint16": 1, "uint32": 2, "bit": 1}

_AXIS_DEFAULTS = {
    "alpha": dict(limits=(-10.0, 30.0), rate=8.0, wn=9.0, zeta=0.55, tolerance=0.02, noise=0.003),
    "beta": dict(limits=(-15.0, 15.0), rate=5.0, wn=7.0, zeta=0.6, tolerance=0.02, noise=0.003),
    "de": dict(limits=(-25.0, 25.0), rate=40.0, wn=25.0, zeta=0.6, tolerance=0.05, noise=0.01),
    "da": dict(limits=(-21.5, 21.5), rate=40.0, wn=25.0, zeta=0.6, tolerance=0.05, noise=0.01),
    "dr": dict(limits=(-30.0, 30.0), rate=40.0, wn=25.0, zeta=0.6, tolerance=0.05, noise=0.01),
}


@dataclass(frozen=True)
class AxisConfig:
    name: str
    limits: tuple[float, float]
    rate: float
    wn: float
    zeta: float
    tolerance: float
    noise: float
    safe: float = 0.0


@dataclass(frozen=True)
class Register:
    name: str
    table: str
    address: int
    type: str = "float32"
    units: str = ""
    scale: float = 1.0
    offset: float = 0.0

    @property
    def width(self) -> int:
        """Registers (or bits) the value takes."""
        return REGISTER_TYPES[self.type]


@dataclass(frozen=True)
class RigConfig:
    """A validated rig file. ``raw`` keeps the parsed TOML (written to campaign folders)."""

    source: str
    transport: dict[str, Any]
    registers: tuple[Register, ...]
    model: dict[str, Any]
    balance: dict[str, Any]
    weight: dict[str, Any]
    axes: dict[str, AxisConfig]
    support: dict[str, float]
    flow: dict[str, Any]
    envelope: tuple[dict[str, Any], ...]
    safety: dict[str, float]
    truth: Any
    sim: dict[str, Any]
    effects: tuple[dict[str, Any], ...]
    unsteady: tuple[dict[str, Any], ...]
    dynamic: dict[str, float]
    faults: dict[str, dict[str, Any]]
    raw: dict[str, Any] = field(repr=False, default_factory=dict)

    @property
    def kind(self) -> str:
        return self.transport["kind"]

    def with_overrides(self, **overrides: Any) -> RigConfig:
        """A copy with transport keys (host, port, device_id, timeout, retries, backoff,
        serial_port, stream_port, kind), sim keys (speed, seed, stream_rate), ``truth``,
        ``faults``, ``effects`` or ``unsteady`` replaced."""
        transport = dict(self.transport)
        sim = dict(self.sim)
        changes: dict[str, Any] = {}
        for key, value in overrides.items():
            if value is None:
                continue
            if key in _TRANSPORT_KEYS:
                where = f"{self.source}: override {key}"
                transport[key] = value if key == "kind" else _transport_value(key, value, where)
            elif key in ("speed", "seed", "stream_rate", "dt", "buffer"):
                sim[key] = value
            elif key == "truth":
                changes["truth"] = value
            elif key == "faults":
                changes["faults"] = _faults(value, f"{self.source}: faults")
            elif key == "effects":
                changes[key] = _effects(list(value), f"{self.source}: effects")
            elif key == "unsteady":
                changes[key] = _unsteady(list(value), f"{self.source}: unsteady")
            else:
                raise BadInput(f"{self.source}: unknown override {key!r}")
        kind = transport.get("kind")
        if kind not in TRANSPORTS:
            raise BadInput(f"{self.source}: transport.kind {kind!r}: expected one of {TRANSPORTS}")
        return replace(self, transport=transport, sim=_sim(sim, self.source), **changes)


def _transport_value(key: str, v: Any, where: str) -> Any:
    """One ``[transport]`` value (from the file or an override) checked against its type;
    ``port`` must be a TCP port number, 0 to 65535 (0: any free port, for servers)."""
    typ = _TRANSPORT_KEYS[key]
    w = where
    if typ is float:
        return _num(v, w, nonneg=True)
    if typ is int:
        if isinstance(v, bool) or not isinstance(v, int):
            raise BadInput(f"{w}: expected an integer, got {v!r}")
        if key == "port" and not 0 <= v <= 65535:
            raise BadInput(f"{w}: {v} is not a TCP port (0 to 65535)")
        if key != "port" and v < 0:
            raise BadInput(f"{w}: must be >= 0, got {v}")
        return v
    if v is not None and not isinstance(v, str):
        raise BadInput(f"{w}: expected a string, got {v!r}")
    return v


_TRANSPORT_KEYS = {
    "kind": str,
    "host": str,
    "port": int,
    "device_id": int,
    "word_order": str,
    "timeout": float,
    "retries": int,
    "backoff": float,
    "serial_port": str,
    "baudrate": int,
    "parity": str,
    "stream_port": str,
    "stream_baudrate": int,
}

_SECTIONS = {
    "transport",
    "registers",
    "model",
    "balance",
    "weight",
    "axes",
    "support",
    "flow",
    "envelope",
    "safety",
    "truth",
    "sim",
    "effects",
    "unsteady",
    "dynamic",
    "faults",
}


def load_rig_file(path: str | os.PathLike | Mapping[str, Any]) -> RigConfig:
    """Read and validate a rig file (a path to TOML, or an already parsed mapping)."""
    if isinstance(path, RigConfig):
        return path
    if isinstance(path, Mapping):
        return rig_config_from_dict(path, "<rig>")
    p = Path(path)
    raw, _ = read_toml(p, "rig file")
    return rig_config_from_dict(raw, str(p))


def default_rig_path(name: str = "sim.toml") -> Path:
    """A rig file shipped with the package (``rigs/`` of the repository)."""
    from ..data import bundled_file

    return bundled_file("rigs", name)


# --------------------------------------------------------------------------- validation


def _vec(v: Any, n: int, where: str) -> tuple[float, ...]:
    if not isinstance(v, list | tuple) or len(v) != n:
        raise BadInput(f"{where}: expected a list of {n} numbers, got {v!r}")
    return tuple(_num(x, f"{where}[{i}]") for i, x in enumerate(v))


def _matrix(v: Any, rows: int, cols: int, where: str) -> tuple[tuple[float, ...], ...]:
    if not isinstance(v, list | tuple) or len(v) != rows:
        raise BadInput(f"{where}: expected {rows} rows of {cols} numbers")
    return tuple(_vec(r, cols, f"{where}[{i}]") for i, r in enumerate(v))


def _table(raw: Mapping[str, Any], key: str, where: str) -> dict[str, Any]:
    v = raw.get(key, {})
    if not isinstance(v, Mapping):
        raise BadInput(f"{where}.{key}: expected a table")
    return dict(v)


def _known(section: Mapping[str, Any], allowed: set[str], where: str) -> None:
    for k in section:
        if k not in allowed:
            raise BadInput(f"{where}.{k}: unknown field (expected one of {sorted(allowed)})")


def _terms_block(v: Any, where: str) -> dict[str, Any]:
    from ..terms import parse_terms

    if not isinstance(v, Mapping):
        raise BadInput(f"{where}: expected a table {{terms = [...], coefficients = [...]}}")
    _known(v, {"terms", "coefficients"}, where)
    terms = v.get("terms")
    coefs = v.get("coefficients")
    if not isinstance(terms, list) or not isinstance(coefs, list) or len(terms) != len(coefs):
        raise BadInput(f"{where}: terms and coefficients must be lists of the same length")
    try:
        parsed = parse_terms([str(t) for t in terms])
    except BadInput as exc:
        raise BadInput(f"{where}.terms: {exc}") from None
    return {
        "terms": [str(t) for t in parsed],
        "coefficients": [_num(c, f"{where}.coefficients[{i}]") for i, c in enumerate(coefs)],
    }


#: variables a hidden effect may use (what the simulator records at every sample)
EFFECT_VARIABLES = (
    *("alpha", "beta", "de", "da", "dr", "qbar", "time", "T_balance", "T0", "p0", "sweep"),
    *("mach", "V", "alpha_dot", "q", "p_hat", "q_hat", "r_hat"),
)
#: variables a relay can switch on (the state the integrator steps)
RELAY_VARIABLES = EFFECT_VARIABLES[:11] + ("alpha_dot", "q")


def _check_variables(block: Mapping[str, Any], allowed: tuple[str, ...], where: str) -> None:
    from ..terms import parse_terms, term_variables

    for v in term_variables(parse_terms(block["terms"])):
        if v not in allowed:
            raise BadInput(f"{where}.terms: variable {v!r} is not one of {list(allowed)}")


def _coefficient(v: Any, where: str) -> str:
    if v not in BODY_COEFFICIENTS:
        raise BadInput(f"{where}: {v!r} is not one of {BODY_COEFFICIENTS}")
    return v


def _array_of_tables(items: Any, where: str, name: str) -> list[tuple[str, Mapping[str, Any]]]:
    """A TOML array of tables ``[[name]]`` as (``where[i]`` for messages, table) pairs."""
    if not isinstance(items, list):
        raise BadInput(f"{where}: expected an array of tables [[{name}]]")
    out = []
    for i, e in enumerate(items):
        w = f"{where}[{i}]"
        if not isinstance(e, Mapping):
            raise BadInput(f"{w}: expected a table")
        out.append((w, e))
    return out


def _effects(items: Any, where: str) -> tuple[dict[str, Any], ...]:
    out = []
    for i, (w, e) in enumerate(_array_of_tables(items, where, "effects")):
        kind = e.get("kind", "terms")
        if kind == "terms":
            _known(e, {"kind", "name", "coefficient", "terms", "coefficients"}, w)
            body = _terms_block({k: e.get(k) for k in ("terms", "coefficients")}, w)
            _check_variables(body, EFFECT_VARIABLES, w)
        elif kind == "lag":
            _known(e, {"kind", "name", "coefficient", "a", "b"}, w)
            body = {
                "a": _terms_block(e.get("a"), f"{w}.a"),
                "b": _terms_block(e.get("b"), f"{w}.b"),
            }
            _check_variables(body["a"], ("alpha",), f"{w}.a")
            _check_variables(body["b"], ("alpha",), f"{w}.b")
        elif kind == "hysteresis":
            _known(
                e,
                {"kind", "name", "coefficient", "variable", "on", "off", "terms", "coefficients"},
                w,
            )
            body = _terms_block({k: e.get(k) for k in ("terms", "coefficients")}, w)
            _check_variables(body, EFFECT_VARIABLES, w)
            body["variable"] = str(e.get("variable", "alpha"))
            if body["variable"] not in RELAY_VARIABLES:
                raise BadInput(f"{w}.variable: {body['variable']!r} not one of {RELAY_VARIABLES}")
            body["on"] = _num(e.get("on"), f"{w}.on")
            body["off"] = _num(e.get("off"), f"{w}.off")
            if body["off"] > body["on"]:
                raise BadInput(f"{w}: off ({body['off']}) must not exceed on ({body['on']})")
        else:
            raise BadInput(f"{w}.kind: {kind!r}: expected terms, lag or hysteresis")
        out.append(
            {
                "kind": kind,
                "name": str(e.get("name", f"{kind}-{i}")),
                "coefficient": _coefficient(e.get("coefficient"), f"{w}.coefficient"),
                **body,
            }
        )
    return tuple(out)


def _unsteady(items: Any, where: str) -> tuple[dict[str, Any], ...]:
    out = []
    for w, e in _array_of_tables(items, where, "unsteady"):
        _known(e, {"coefficient", "a", "b", "cq"}, w)
        item = {
            "kind": "lag",
            "name": f"unsteady-{e.get('coefficient')}",
            "coefficient": _coefficient(e.get("coefficient"), f"{w}.coefficient"),
            "a": _terms_block(e.get("a"), f"{w}.a"),
            "b": _terms_block(e.get("b"), f"{w}.b"),
        }
        _check_variables(item["a"], ("alpha",), f"{w}.a")
        _check_variables(item["b"], ("alpha",), f"{w}.b")
        if "cq" in e:
            item["cq"] = _terms_block(e["cq"], f"{w}.cq")
            _check_variables(item["cq"], EFFECT_VARIABLES, f"{w}.cq")
        out.append(item)
    return tuple(out)


FAULT_NAMES = (
    "silent_peer",
    "drop_connection",
    "modbus_exception",
    "corrupt_frames",
    "stuck_actuator",
    "balance_overload",
    "loss_of_qbar",
    "nan_readings",
    "frozen_readings",
)


def _faults(raw: Any, where: str) -> dict[str, dict[str, Any]]:
    if not isinstance(raw, Mapping):
        raise BadInput(f"{where}: expected a table of fault names")
    out: dict[str, dict[str, Any]] = {}
    for name, v in raw.items():
        if name not in FAULT_NAMES:
            raise BadInput(f"{where}.{name}: unknown fault (expected one of {FAULT_NAMES})")
        if v is False:
            continue
        if v is True:
            out[name] = {}
        elif isinstance(v, Mapping):
            out[name] = dict(v)
        else:
            raise BadInput(f"{where}.{name}: expected true, false or a table of parameters")
    return out


def _sim(raw: Mapping[str, Any], source: str) -> dict[str, Any]:
    w = f"{source}: sim"
    _known(raw, {"speed", "seed", "dt", "stream_rate", "buffer"}, w)
    return {
        "speed": _num(raw.get("speed", 1.0), f"{w}.speed", nonneg=True),
        "seed": _integer(raw.get("seed", 0), f"{w}.seed", minimum=0),
        "dt": _num(raw.get("dt", 0.002), f"{w}.dt", positive=True),
        "stream_rate": _num(raw.get("stream_rate", 1000.0), f"{w}.stream_rate", positive=True),
        "buffer": _integer(raw.get("buffer", 200_000), f"{w}.buffer", minimum=1, maximum=10**8),
    }


def _default_balance() -> dict[str, Any]:
    """A plausible 6-component internal balance for a ~1/15 scale model."""
    cap = [600.0, 150.0, 300.0, 25.0, 45.0, 30.0]
    fs = [1.6, 1.2, 1.4, 1.5, 1.6, 1.4]  # mV/V at capacity
    C1 = [[0.0] * 6 for _ in range(6)]
    for i in range(6):
        C1[i][i] = fs[i] / cap[i]
    inter = {
        (0, 3): 0.012,
        (0, 4): -0.02,
        (1, 0): 0.015,
        (2, 5): 0.018,
        (4, 0): 0.025,
        (5, 2): -0.02,
    }
    for (i, j), frac in inter.items():
        C1[i][j] = frac * fs[i] / cap[j]
    C2 = [[0.0] * 21 for _ in range(6)]
    # h(F) index of F_i F_j (i <= j), row-major over the upper triangle
    idx = {}
    k = 0
    for i in range(6):
        for j in range(i, 6):
            idx[(i, j)] = k
            k += 1
    for i in range(6):
        C2[i][idx[(i, i)]] = 0.002 * fs[i] / cap[i] ** 2
    C2[0][idx[(0, 4)]] = 0.003 * fs[0] / (cap[0] * cap[4])
    C2[4][idx[(0, 4)]] = -0.002 * fs[4] / (cap[0] * cap[4])
    return {
        "capacity": cap,
        "C1": C1,
        "C2": C2,
        "zero": [0.012, -0.008, 0.004, 0.01, -0.015, 0.006],
        "zero_drift": [2e-4, -1.5e-4, 1e-4, 1.2e-4, -2e-4, 1e-4],
        "T_ref": 293.15,
        "noise": [4e-4] * 6,
    }


def rig_config_from_dict(raw: Mapping[str, Any], source: str = "<rig>") -> RigConfig:
    """Validate a parsed rig file; ``source`` names it in error messages."""
    if not isinstance(raw, Mapping):
        raise BadInput(f"{source}: expected a table at the top level")
    raw = copy.deepcopy(dict(raw))
    for k in raw:
        if k not in _SECTIONS:
            raise BadInput(f"{source}: unknown section [{k}] (expected one of {sorted(_SECTIONS)})")

    # transport
    t = _table(raw, "transport", source)
    w = f"{source}: transport"
    _known(t, set(_TRANSPORT_KEYS), w)
    kind = t.get("kind")
    if kind not in TRANSPORTS:
        raise BadInput(f"{w}.kind: {kind!r}: expected one of {list(TRANSPORTS)}")
    transport: dict[str, Any] = {
        "kind": kind,
        "host": "127.0.0.1",
        "port": 5020,
        "device_id": 1,
        "word_order": "big",
        "timeout": 1.0,
        "retries": 2,
        "backoff": 0.05,
        "serial_port": None,
        "baudrate": 115200,
        "parity": "N",
        "stream_port": None,
        "stream_baudrate": 921600,
    }
    for k in _TRANSPORT_KEYS:
        if k in t and k != "kind":
            transport[k] = _transport_value(k, t[k], f"{w}.{k}")
    if transport["word_order"] not in ("big", "little"):
        raise BadInput(f"{w}.word_order: {transport['word_order']!r}: expected big or little")
    if transport["parity"] not in ("N", "E", "O"):
        raise BadInput(f"{w}.parity: expected N, E or O")
    if kind == "modbus-rtu" and not transport["serial_port"]:
        raise BadInput(f"{w}.serial_port: required for modbus-rtu")
    if kind == "serial-line" and not transport["serial_port"]:
        raise BadInput(f"{w}.serial_port: required for serial-line")

    # registers
    registers = []
    seen: set[tuple[str, str]] = set()
    for rw, r in _array_of_tables(raw.get("registers", []), f"{source}: registers", "registers"):
        _known(r, {"name", "table", "address", "type", "units", "scale", "offset"}, rw)
        name = r.get("name")
        if not isinstance(name, str) or not name:
            raise BadInput(f"{rw}.name: expected a channel name")
        table = r.get("table")
        if table not in ("holding", "input", "coil", "discrete"):
            raise BadInput(f"{rw}.table: {table!r}: expected holding, input, coil or discrete")
        addr = r.get("address")
        if isinstance(addr, bool) or not isinstance(addr, int) or not 0 <= addr <= 65535:
            raise BadInput(f"{rw}.address: expected an integer 0..65535, got {addr!r}")
        typ = r.get("type", "bit" if table in ("coil", "discrete") else "float32")
        if typ not in REGISTER_TYPES:
            raise BadInput(f"{rw}.type: {typ!r}: expected one of {list(REGISTER_TYPES)}")
        if (typ == "bit") != (table in ("coil", "discrete")):
            raise BadInput(f"{rw}.type: {typ!r} does not fit table {table!r}")
        if (name, table) in seen:
            raise BadInput(f"{rw}.name: {name!r} appears twice in table {table!r}")
        seen.add((name, table))
        registers.append(
            Register(
                name=name,
                table=table,
                address=addr,
                type=typ,
                units=str(r.get("units", "")),
                scale=_num(r.get("scale", 1.0), f"{rw}.scale"),
                offset=_num(r.get("offset", 0.0), f"{rw}.offset"),
            )
        )
    if any(r.scale == 0 for r in registers):
        raise BadInput(f"{source}: registers: scale must not be 0")

    # model
    m = _table(raw, "model", source)
    w = f"{source}: model"
    _known(m, {"name", "S", "c", "b", "mrc", "scale"}, w)
    model = {
        "name": str(m.get("name", "model")),
        "S": _num(m.get("S", 0.1239), f"{w}.S", positive=True),
        "c": _num(m.get("c", 0.2300), f"{w}.c", positive=True),
        "b": _num(m.get("b", 0.6096), f"{w}.b", positive=True),
        "mrc": _vec(m.get("mrc", [0.0, 0.0, 0.0]), 3, f"{w}.mrc"),
        "scale": _num(m.get("scale", 1.0), f"{w}.scale", positive=True),
    }

    # balance
    bal = {**_default_balance(), **_table(raw, "balance", source)}
    w = f"{source}: balance"
    _known(bal, {*BALANCE_KEYS, "components"}, w)
    if "components" in bal and list(bal["components"]) != list(COMPONENTS):
        raise BadInput(f"{w}.components: must be {list(COMPONENTS)} in this order")
    balance = {
        "capacity": _vec(bal["capacity"], 6, f"{w}.capacity"),
        "C1": _matrix(bal["C1"], 6, 6, f"{w}.C1"),
        "C2": _matrix(bal["C2"], 6, 21, f"{w}.C2"),
        "zero": _vec(bal["zero"], 6, f"{w}.zero"),
        "zero_drift": _vec(bal["zero_drift"], 6, f"{w}.zero_drift"),
        "T_ref": _num(bal["T_ref"], f"{w}.T_ref", positive=True),
        "noise": _vec(bal["noise"], 6, f"{w}.noise"),
    }
    if any(c <= 0 for c in balance["capacity"]):
        raise BadInput(f"{w}.capacity: every capacity must be > 0")
    import numpy as np

    if (
        abs(np.linalg.det(np.asarray(balance["C1"]))) < 1e-300
        or np.linalg.cond(np.asarray(balance["C1"])) > 1e12
    ):
        raise BadInput(f"{w}.C1: singular (the loads cannot be recovered)")
    if any(n < 0 for n in balance["noise"]):
        raise BadInput(f"{w}.noise: must be >= 0")
    if "extra_terms" in bal:
        balance["extra_terms"] = bal["extra_terms"]
        balance["C3"] = bal.get("C3")
        Calibration.from_mapping(balance, w)  # the one rule for a calibration's terms
        balance["C3"] = np.asarray(balance["C3"], dtype=float).tolist()
    if "uncertainty" in bal:
        balance["uncertainty"] = _vec(bal["uncertainty"], 6, f"{w}.uncertainty")
        if any(u < 0 for u in balance["uncertainty"]):
            raise BadInput(f"{w}.uncertainty: must be >= 0")
    if "provenance" in bal:
        if not isinstance(bal["provenance"], Mapping):
            raise BadInput(f"{w}.provenance: expected a table")
        balance["provenance"] = dict(bal["provenance"])

    wt = _table(raw, "weight", source)
    w = f"{source}: weight"
    _known(wt, {"W", "cg"}, w)
    weight = {
        "W": _num(wt.get("W", 58.9), f"{w}.W", nonneg=True),
        "cg": _vec(wt.get("cg", [0.02, 0.0, 0.01]), 3, f"{w}.cg"),
    }

    # axes
    ax_raw = _table(raw, "axes", source)
    axes: dict[str, AxisConfig] = {}
    for name in ax_raw:
        if name not in AXES:
            raise BadInput(f"{source}: axes.{name}: unknown axis (expected one of {AXES})")
    for name in AXES:
        a = {**_AXIS_DEFAULTS[name], **dict(ax_raw.get(name, {}))}
        w = f"{source}: axes.{name}"
        _known(a, {"limits", "rate", "wn", "zeta", "tolerance", "noise", "safe"}, w)
        lo, hi = _vec(a["limits"], 2, f"{w}.limits")
        if lo >= hi:
            raise BadInput(f"{w}.limits: lower {lo} must be below upper {hi}")
        safe = _num(a.get("safe", min(max(0.0, lo), hi)), f"{w}.safe")
        if not lo <= safe <= hi:
            raise BadInput(f"{w}.safe: {safe} is outside limits [{lo}, {hi}]")
        axes[name] = AxisConfig(
            name=name,
            limits=(lo, hi),
            rate=_num(a["rate"], f"{w}.rate", positive=True),
            wn=_num(a["wn"], f"{w}.wn", positive=True),
            zeta=_num(a["zeta"], f"{w}.zeta", positive=True),
            tolerance=_num(a["tolerance"], f"{w}.tolerance", positive=True),
            noise=_num(a["noise"], f"{w}.noise", nonneg=True),
            safe=safe,
        )

    s = _table(raw, "support", source)
    _known(s, {"hold", "settle_timeout", "balance_stability"}, f"{source}: support")
    support = {
        "hold": _num(s.get("hold", 0.3), f"{source}: support.hold", nonneg=True),
        "settle_timeout": _num(
            s.get("settle_timeout", 30.0), f"{source}: support.settle_timeout", positive=True
        ),
        "balance_stability": _num(
            s.get("balance_stability", 0.0), f"{source}: support.balance_stability", nonneg=True
        ),
    }

    f = _table(raw, "flow", source)
    w = f"{source}: flow"
    flow_defaults = {
        "limits": [0.0, 2500.0],
        "rate": 150.0,
        "tau": 1.2,
        "turbulence": 0.003,
        "turbulence_tau": 0.05,
        "tolerance": 0.01,
        "p0": 101325.0,
        "T_amb": 293.15,
        "heating": 0.01,
        "q_ref": 1500.0,
        "cooling_tau": 1800.0,
        "balance_tau": 300.0,
        "loss_threshold": 0.5,
        "noise_qbar": 0.2,
        "noise_T": 0.02,
        "noise_p0": 2.0,
    }
    _known(f, set(flow_defaults), w)
    flow: dict[str, Any] = {}
    for k, dv in flow_defaults.items():
        if k == "limits":
            lo, hi = _vec(f.get(k, dv), 2, f"{w}.limits")
            if not 0 <= lo < hi:
                raise BadInput(f"{w}.limits: expected 0 <= lo < hi, got [{lo}, {hi}]")
            flow[k] = (lo, hi)
        else:
            flow[k] = _num(f.get(k, dv), f"{w}.{k}", nonneg=True)
    for k in ("tau", "rate", "turbulence_tau", "cooling_tau", "balance_tau", "p0", "T_amb"):
        if flow[k] <= 0:
            raise BadInput(f"{w}.{k}: must be > 0")
    if not flow["loss_threshold"] < 1:  # a fraction of the commanded qbar
        raise BadInput(
            f"{w}.loss_threshold: {flow['loss_threshold']!r} must be below 1 (a fraction of"
            " the commanded qbar: every acquisition would be a loss of dynamic pressure)"
        )

    env = _table(raw, "envelope", source)
    _known(env, {"combined"}, f"{source}: envelope")
    combined = []
    for i, c in enumerate(env.get("combined", [])):
        w = f"{source}: envelope.combined[{i}]"
        if not isinstance(c, Mapping):
            raise BadInput(f"{w}: expected a table {{coefficients = {{...}}, max = ...}}")
        _known(c, {"name", "coefficients", "max"}, w)
        coefs = c.get("coefficients")
        if not isinstance(coefs, Mapping) or not coefs:
            raise BadInput(f"{w}.coefficients: expected a table of channel = number")
        for ch in coefs:
            if ch not in AXES and ch != "qbar":
                raise BadInput(f"{w}.coefficients.{ch}: not a setpoint channel")
        combined.append(
            {
                "name": str(c.get("name", f"combined-{i}")),
                "coefficients": {k: _num(v, f"{w}.coefficients.{k}") for k, v in coefs.items()},
                "max": _num(c.get("max"), f"{w}.max"),
            }
        )

    sf = _table(raw, "safety", source)
    w = f"{source}: safety"
    _known(sf, {"warn_pct", "abort_pct", "combined_abort_pct"}, w)
    safety = {
        "warn_pct": _num(sf.get("warn_pct", 80.0), f"{w}.warn_pct", positive=True),
        "abort_pct": _num(sf.get("abort_pct", 100.0), f"{w}.abort_pct", positive=True),
        "combined_abort_pct": _num(
            sf.get("combined_abort_pct", 200.0), f"{w}.combined_abort_pct", positive=True
        ),
    }
    if safety["warn_pct"] > safety["abort_pct"]:
        raise BadInput(f"{w}.warn_pct: must not exceed abort_pct")

    truth = raw.get("truth", {"kind": "f16"})
    if not isinstance(truth, Mapping) or "kind" not in truth:
        raise BadInput(f'{source}: truth: expected a table with a kind (e.g. kind = "f16")')
    truth = dict(truth)
    if truth["kind"] in ("daveml", "database") and "path" in truth:
        p = Path(str(truth["path"]))
        if not p.is_absolute() and source not in ("<rig>",):
            truth["path"] = str((Path(source).parent / p).resolve())

    sim = _sim(_table(raw, "sim", source), source)
    effects = _effects(raw.get("effects", []), f"{source}: effects")
    unsteady = _unsteady(raw.get("unsteady", []), f"{source}: unsteady")

    d = _table(raw, "dynamic", source)
    w = f"{source}: dynamic"
    _known(d, {"l", "max_rate", "max_accel", "sample_rate", "wn"}, w)
    dynamic = {
        "l": _num(d.get("l", model["c"] / 2), f"{w}.l", positive=True),
        "max_rate": _num(d.get("max_rate", 120.0), f"{w}.max_rate", positive=True),
        "max_accel": _num(d.get("max_accel", 3000.0), f"{w}.max_accel", positive=True),
        "sample_rate": _num(d.get("sample_rate", 200.0), f"{w}.sample_rate", positive=True),
        "wn": _num(d.get("wn", 60.0), f"{w}.wn", positive=True),
    }

    faults = _faults(raw.get("faults", {}), f"{source}: faults")

    return RigConfig(
        source=source,
        transport=transport,
        registers=tuple(registers),
        model=model,
        balance=balance,
        weight=weight,
        axes=axes,
        support=support,
        flow=flow,
        envelope=tuple(combined),
        safety=safety,
        truth=truth,
        sim=sim,
        effects=effects,
        unsteady=unsteady,
        dynamic=dynamic,
        faults=faults,
        raw=raw,
    )
