"""``tunnelsid demo``: the whole main job on the built-in simulated tunnel.

Design the matrix, serve the simulated tunnel over Modbus TCP on 127.0.0.1 (a free port),
run the campaign through the real Modbus driver, reduce, fit models by MOF, diagnose them
and add the significant missing effects, build the database, export it and write the report.
Every stage is the package's own public API; nothing here computes anything itself.
"""

from __future__ import annotations

import argparse
import os
import shutil
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from ..cli import add_command, emit
from ..errors import BadInput

#: Responses the demo models, in the order they are reported.
RESPONSES = ("CL", "CD", "Cm", "CY", "Cl", "Cn")
#: Breakpoint spacing of the demo database per factor (deg).
GRID_STEP = {"alpha": 1.0, "beta": 2.0, "de": 5.0, "da": 5.0, "dr": 5.0}
#: At most this many missing effects are added per model (each one a diagnosis round).
MAX_ADDITIONS = 4
#: Responses given an indicial (unsteady) model from the dynamic runs.
UNSTEADY = ("CZ", "Cm")
#: Dynamic test: forced oscillations (alpha_0 x amplitude x reduced frequency) to identify,
#: and a pitch-up ramp, a pitch-down ramp and a Schroeder sweep held out to validate.
OSCILLATION = {"alpha0s": [6.0, 12.0], "amplitudes": [2.0], "ks": [0.02, 0.05, 0.09]}
DYNAMIC_QBAR = 1000.0  # Pa
#: Air density for the dynamic runs' airspeed V = sqrt(2 qbar / rho), kg/m^3 (sea level, ISA)
AIR_DENSITY = 1.225


@dataclass
class DemoResult:
    """What the demo produced: the paths of every output and the numbers of its summary."""

    out_dir: Path
    campaign_dir: Path
    n_points: int
    factors: list[str]
    design_figures: dict[str, Any]
    models: dict[str, Any] = field(default_factory=dict)
    diagnoses: dict[str, Any] = field(default_factory=dict)
    unsteady: dict[str, Any] = field(default_factory=dict)
    quasi_steady: dict[str, Any] = field(default_factory=dict)
    validation: dict[str, dict[str, Any]] = field(default_factory=dict)
    dynamic: Any = None
    database: Path | None = None
    exports: dict[str, Path] = field(default_factory=dict)
    report: Path | None = None
    seconds: float = 0.0
    strategy: list[dict[str, Any]] = field(default_factory=list)
    status: str = ""
    occupancy: dict[str, Any] = field(default_factory=dict)

    def to_json(self) -> dict[str, Any]:
        return {
            "out_dir": str(self.out_dir),
            "campaign": str(self.campaign_dir),
            "points": str(self.out_dir / "points.nc"),
            "n_points": self.n_points,
            "factors": self.factors,
            "design": self.design_figures,
            "models": {
                r: {
                    "path": str(self.out_dir / "models" / f"{r}.json"),
                    "terms": [str(t) for t in m.terms],
                    "rms_fit": m.rms_fit,
                    "noise_sigma": m.noise_sigma,
                    "versions": len(m.history) + 1,
                    "at_noise_floor": self.diagnoses[r].at_noise_floor,
                    "confirmation": _confirmation(m),
                }
                for r, m in self.models.items()
            },
            "campaign_status": self.status,
            "strategy": self.strategy,
            "occupancy": self.occupancy,
            "unsteady": {
                r: {
                    "path": str(self.out_dir / "models" / f"{r}_indicial.json"),
                    "validation_rms": v["rms"],
                    "noise_sigma": v["noise_sigma"],
                    "quasi_steady_rms": v.get("rms_reference"),
                }
                for r, v in self.validation.items()
            },
            "database": str(self.database) if self.database else None,
            "exports": {k: str(v) for k, v in self.exports.items()},
            "report": str(self.report) if self.report else None,
            "seconds": round(self.seconds, 2),
        }

    def summary(self) -> str:
        lines = [
            f"tunnelsid demo: {self.n_points} points run on the simulated tunnel over Modbus TCP"
            f" in {self.seconds:.0f} s (factors {', '.join(self.factors)})",
            f"  design: {self.design_figures.get('n_runs', '?')} runs, I criterion (average"
            f" prediction variance) {self.design_figures.get('i_criterion', float('nan')):.3f},"
            f" D-efficiency {self.design_figures.get('d_efficiency', float('nan')):.3f}",
        ]
        if self.strategy:
            last = self.strategy[-1]
            lines.append(
                f"  sequential strategy: {len(self.strategy)} rounds, {self.status}"
                f" ({last['n_points']} points, {last['n_confirmation']} of them confirmation)"
            )
        occ = self.occupancy or {}
        measured, predicted = occ.get("measured"), occ.get("predicted")
        at_design = occ.get("predicted_at_design")
        if measured and predicted and at_design:
            lines.append(
                f"  tunnel time from the rig file {predicted['span_s']:.0f} s for the points"
                f" run ({at_design['span_s']:.0f} s planned at design, wind on"
                f" {predicted['wind_on_s']:.0f} s, travel {predicted['travel_s']:.0f} s);"
                f" on the simulator's clock {measured['span_s']:.0f} s (it runs faster than"
                " the wall clock, so the computer's own time counts that many times over)"
            )
        lines.append("  models (rms fit against noise sigma from replicates; confirmation):")
        for r, m in self.models.items():
            noise = "n/a" if m.noise_sigma is None else f"{m.noise_sigma:.2e}"
            status = "at the noise floor" if self.diagnoses[r].at_noise_floor else "effects remain"
            c = _confirmation(m)
            conf = (
                f"; confirmation rms {c['rms']:.2e}, {100 * c['coverage_95']:.0f} % of"
                f" {c['n']} in the 95 % intervals"
                if c
                else ""
            )
            lines.append(
                f"    {r:<3} {len(m.terms):>2} terms, {len(m.history) + 1} versions, rms fit"
                f" {m.rms_fit:.2e} vs noise {noise} ({status}){conf}"
            )
        for r, v in self.validation.items():
            lines.append(
                f"    {r:<3} indicial model: held-out rms {v['rms']:.2e} vs noise"
                f" {v['noise_sigma']:.2e} (quasi-steady {v.get('rms_reference', float('nan')):.2e})"
            )
        lines.append(f"  campaign folder: {self.campaign_dir}")
        lines.append(f"  points (zeros interpolated): {self.out_dir / 'points.nc'}")
        lines.append(f"  models:          {self.out_dir / 'models'}")
        if self.database:
            lines.append(f"  database:        {self.database}")
        for kind, path in self.exports.items():
            lines.append(f"  export {kind:<9} {path}")
        if self.report:
            lines.append(f"  report:          {self.report}")
        return "\n".join(lines)


def _confirmation(model: Any) -> dict[str, Any] | None:
    """The model's confirmation statistics (rms, coverage, count), None without any."""
    c = getattr(model, "confirmation", None)
    if not c or not c.get("n"):
        return None
    return {k: c.get(k) for k in ("n", "rms", "expected_rms", "coverage_95")}


def _log(progress: bool, text: str) -> None:
    if progress:
        sys.stderr.write(f"demo: {text}\n")
        sys.stderr.flush()


def demo_grid(factors: list[str], ds: Any) -> dict[str, Any]:
    """The demo's breakpoint grid: each factor's tested range at the GRID_STEP spacing.

    Model variables that are not factors (covariates a diagnosis added: time, temperatures,
    the sweep direction) are neither tabulated nor fixed here: the database holds them at
    its stated references (:func:`tunnelsid.database.build.covariate_references` over the
    campaign's points given as ``support``: their mean, ``sweep`` at 0), so it describes
    the aircraft, not the day of the test.
    """
    grid: dict[str, Any] = {}
    for f in factors:
        lo, hi = float(ds[f].min()), float(ds[f].max())
        step = GRID_STEP.get(f, (hi - lo) / 10.0)
        values = np.arange(np.ceil(lo / step - 1e-9) * step, hi + 1e-9, step)
        grid[f] = {"values": [float(v) for v in values]}
    return {"grid": grid}


#: The first line of the marker file in a demo's folder.
DEMO_MARKER = "tunnelsid demo"


def run_demo(out_dir: str | Path = "tunnelsid-demo", *, progress: bool = True) -> DemoResult:
    """Run the whole main job into ``out_dir``, which may hold an earlier demo.

    The earlier demo is renamed aside (``.NAME.old-PID``) while the new one runs, removed
    once it has finished and put back if it fails; a demo killed in between leaves its
    partial folder (marked as a demo's), and the next run removes the old one.
    """
    from ..outputs import MARKER, remove_stale_temps

    start = time.monotonic()
    out = Path(out_dir).resolve()
    remove_stale_temps(out)
    old = None
    if out.exists() or out.is_symlink():
        earlier = out.is_dir() and ((out / "demo.json").exists() or _demo_marker(out / MARKER))
        if not out.is_dir() or out.is_symlink() or (not earlier and any(out.iterdir())):
            raise BadInput(f"--out {out}: exists and is not an earlier demo's folder; pick another")
        old = out.with_name(f".{out.name}.old-{os.getpid()}")
        os.replace(out, old)
    try:
        out.mkdir(parents=True)
        (out / MARKER).write_text(DEMO_MARKER + "\n", encoding="utf-8")  # a killed one is ours
        demo = _run_into(out, progress, start)
    except BaseException:
        shutil.rmtree(out, ignore_errors=True)
        if old is not None:
            os.replace(old, out)
        raise
    if old is not None:
        shutil.rmtree(old, ignore_errors=True)
    return demo


def _demo_marker(path: Path) -> bool:
    """True when ``path`` is the marker a demo writes (other commands' folders carry the
    same marker file with their own name in it: a calibration is never a demo)."""
    try:
        return path.is_file() and path.read_text(encoding="utf-8").startswith(DEMO_MARKER)
    except (OSError, UnicodeDecodeError):
        return False


def _run_into(out: Path, progress: bool, start: float) -> DemoResult:
    """The main job into the fresh folder ``out``."""
    from .. import data as tsdata
    from ..campaign import load_campaign, reduce_campaign, run_campaign
    from ..campaign.sequential import best_of, fit_family, term_cap
    from ..database import build_database, export, write_jsbsim_aircraft
    from ..diagnose import improve
    from ..rig import load_rig_file, serve_in_background

    campaign_file = tsdata.bundled_file("designs", "demo.toml")
    campaign = load_campaign(campaign_file)
    factors = list(campaign.design["spec"]["factors"])
    sim_file = tsdata.bundled_file("rigs", "sim.toml")

    _log(progress, "serving the simulated tunnel over Modbus TCP on 127.0.0.1")
    speed = campaign.rig_overrides.get("speed")
    server = serve_in_background(sim_file, port=0, speed=speed)
    try:
        _log(progress, f"rig on 127.0.0.1:{server.port}; running the campaign over Modbus TCP")
        result = run_campaign(
            campaign,
            out / "campaign",
            progress=progress,
            rig=tsdata.bundled_file("rigs", "sim-modbus.toml"),
            rig_overrides={"port": server.port},
        )
        _log(progress, "dynamic runs: forced oscillations, ramps and a Schroeder sweep")
        dynamic = _dynamic_runs(server.port, out / "dynamic")
    finally:
        server.stop()
    _log(progress, "re-reducing with the wind-off zeros interpolated between the bracketing zeros")
    ds = reduce_campaign(out / "campaign", zeros="interpolate")
    tsdata.write_table(
        ds, out / "points.nc", history="re-reduced from campaign (zeros interpolated in time)"
    )

    responses = [r for r in RESPONSES if r in ds.data_vars]
    models: dict[str, Any] = {}
    diagnoses: dict[str, Any] = {}
    for r in responses:
        _log(progress, f"modelling {r}")
        # the sequential strategy's family: MOF at two orders, with and without the local
        # basis, the best by leave-one-out error; then the diagnosis adds effects while they
        # lower the leave-one-out error, within the strategy's mean-leverage cap. The
        # confirmation points choose nothing: their statistics judge the final model.
        family = fit_family(
            ds, r, factors, max_order=campaign.live.max_order, splines=campaign.live.splines
        )
        model = family[best_of(family)]
        improved = improve(
            ds,
            model,
            max_steps=MAX_ADDITIONS,
            max_terms=term_cap(model.n_points, len(factors)),
            validation="press",
        )
        model, d = improved.model, improved.diagnosis
        model.save(out / "models" / f"{r}.json")
        models[r], diagnoses[r] = model, d

    unsteady, references, validation = _unsteady_models(dynamic, out, progress)

    _log(progress, "building the database")
    grid = demo_grid(factors, ds)
    geometry = load_rig_file(sim_file).model
    grid["reference"] = {k: float(geometry[k]) for k in ("S", "b", "c") if k in geometry}
    provenance = {"campaign": str(out / "campaign"), "campaign_file": str(campaign_file)}
    db = build_database(
        [*models.values(), *unsteady.values()], grid, provenance=provenance, support=ds
    )
    db_path = export(db, "netcdf", out / "database.nc")

    exports: dict[str, Path] = {}
    check_points = tsdata.to_frame(ds).iloc[:: max(1, int(ds.sizes["point"]) // 8)]
    for kind, name in (("csv", "database.csv"), ("daveml", "aero.dml"), ("jsbsim", "aero.xml")):
        _log(progress, f"exporting {kind}")
        extra = {"check_points": check_points} if kind == "daveml" else {}
        exports[kind] = Path(export(db, kind, out / "exports" / name, **extra))
    exports["jsbsim-aircraft"] = write_jsbsim_aircraft(db, out / "exports" / "jsbsim", "f16_tunnel")

    demo = DemoResult(
        out_dir=out,
        campaign_dir=out / "campaign",
        n_points=int(ds.sizes["point"]),
        factors=factors,
        design_figures=dict(result.design_figures or {}),
        models=models,
        diagnoses=diagnoses,
        unsteady=unsteady,
        quasi_steady=references,
        validation=validation,
        dynamic=dynamic,
        database=Path(db_path),
        exports=exports,
        strategy=list(result.strategy),
        status=result.status,
        occupancy=dict(result.occupancy),
    )
    _log(progress, "writing the report")
    demo.seconds = time.monotonic() - start
    demo.report = _write_report(demo, ds)
    demo.seconds = time.monotonic() - start
    import json

    tsdata.write_text(out / "demo.json", json.dumps(demo.to_json(), indent=2) + "\n")
    return demo


def _dynamic_runs(port: int, out: Path) -> Any:
    """Forced oscillations and held-out ramps and sweep on the served rig's dynamic mode."""
    from .. import data as tsdata
    from ..campaign.dynamic import run_dynamic, trajectories_of
    from ..design.dynamic import oscillation_schedule, ramp, schroeder_sweep
    from ..rig import load_rig_file, open_rig

    geometry = load_rig_file(tsdata.bundled_file("rigs", "sim.toml")).model
    l = float(geometry.get("c", 0.23)) / 2.0
    V = float(np.sqrt(2.0 * DYNAMIC_QBAR / AIR_DENSITY))
    schedule = oscillation_schedule(
        OSCILLATION["alpha0s"], OSCILLATION["amplitudes"], OSCILLATION["ks"], l=l, V=V, cycles=3
    )
    held_out = [ramp(4, 14, 20, hold=0.3), ramp(14, 4, 20, hold=0.3)]
    held_out.append(schroeder_sweep(9, 2.5, 0.5, 5, 3.0))
    rig = open_rig(tsdata.bundled_file("rigs", "sim-modbus.toml"), port=port)  # connected
    try:
        runs = run_dynamic(
            rig,
            [*trajectories_of(schedule), *held_out],
            qbar=DYNAMIC_QBAR,
            out=out,
            realtime=UNSTEADY,
        )
    finally:
        rig.close()
    runs.attrs["n_identify"] = int(runs.sizes["run"]) - len(held_out)
    return runs


def _unsteady_models(dynamic: Any, out: Path, progress: bool) -> tuple[dict, dict, dict]:
    """Indicial models identified on the oscillations, validated on the held-out runs
    against the quasi-steady model of the same data."""
    from ..model.indicial import validate
    from ..model.indicial_identify import identify, quasi_steady

    n = int(dynamic.attrs["n_identify"])
    train = dynamic.isel(run=range(n))
    test = dynamic.isel(run=range(n, int(dynamic.sizes["run"])))
    models, references, validation = {}, {}, {}
    for r in UNSTEADY:
        _log(progress, f"indicial model of {r}")
        models[r], references[r] = identify(train, r), quasi_steady(train, r)
        validation[r] = validate(models[r], test, reference=references[r])
        models[r].save(out / "models" / f"{r}_indicial.json")
    return models, references, validation


def _write_report(demo: DemoResult, ds: Any) -> Path:
    """The demo report: the campaign, then per response its model, history and diagnosis."""
    import pandas as pd

    from ..report import (
        diagnosis_section,
        history_section,
        model_section,
        table_section,
        text_section,
        write_report,
    )

    figures = {k: v for k, v in demo.design_figures.items() if isinstance(v, (int, float))}
    models = pd.DataFrame(
        [
            {
                "response": r,
                "terms": len(m.terms),
                "versions": len(m.history) + 1,
                "rms fit": m.rms_fit,
                "noise sigma": m.noise_sigma,
                "status": "at the noise floor"
                if demo.diagnoses[r].at_noise_floor
                else "significant effects remain",
            }
            for r, m in demo.models.items()
        ]
    )
    outputs = pd.DataFrame(
        {
            "output": ["campaign folder", "models", "database", *demo.exports],
            "path": [
                str(demo.campaign_dir),
                str(demo.out_dir / "models"),
                str(demo.database),
                *map(str, demo.exports.values()),
            ],
        }
    )
    sections = [
        text_section(
            "Campaign",
            f"{demo.n_points} points over {', '.join(demo.factors)}, run on the simulated"
            f" tunnel through the Modbus TCP driver on 127.0.0.1, reduced from the balance"
            f" bridges to coefficients; the whole demo took {demo.seconds:.0f} s."
            + (
                f" The sequential strategy ran {len(demo.strategy)} rounds: {demo.status}."
                if demo.strategy
                else ""
            ),
        ),
        table_section("Models", models),
        table_section(
            "Accuracy between the tested points",
            pd.DataFrame(
                [
                    {
                        "response": r,
                        "confirmation points": c["n"],
                        "confirmation rms": c["rms"],
                        "rms the intervals claim": c["expected_rms"],
                        "inside the 95 % prediction intervals": c["coverage_95"],
                    }
                    for r, m in demo.models.items()
                    if (c := _confirmation(m))
                ]
            ),
        ),
        table_section(
            "Design figures of merit",
            pd.DataFrame({"figure": list(figures), "value": list(figures.values())}),
        ),
        table_section("Outputs", outputs),
    ]
    if demo.validation:
        from ..report.indicial import loops_figure

        n = int(demo.dynamic.attrs["n_identify"])
        held = demo.dynamic.isel(run=range(n, int(demo.dynamic.sizes["run"])))
        for r, model in demo.unsteady.items():
            v = demo.validation[r]
            s = text_section(f"Unsteady model of {r}", model.summary())
            s.add_text(
                f"Held out (ramps and a Schroeder sweep): rms {v['rms']:.3g} against the"
                f" noise {v['noise_sigma']:.3g}; the quasi-steady model gives"
                f" {v.get('rms_reference', float('nan')):.3g}."
            )
            s.add_figure(loops_figure(model, held, reference=demo.quasi_steady[r]))
            sections.append(s)
    for r, model in demo.models.items():
        sections.append(model_section(model, ds, title=f"Model of {r}"))
        sections.append(history_section(model, title=f"History of the {r} model"))
        sections.append(diagnosis_section(demo.diagnoses[r], title=f"Diagnosis of {r}"))
    return write_report(
        demo.out_dir / "report.html",
        title="tunnelsid demo: F-16 on the simulated tunnel",
        sections=sections,
        subtitle=f"{demo.n_points} points, factors {', '.join(demo.factors)}",
    )


def _run(args: argparse.Namespace) -> int:
    result = run_demo(args.out, progress=not args.json)
    emit(args, result.to_json(), result.summary())
    return 0


def register(sub: Any) -> None:
    p = add_command(
        sub,
        "demo",
        _run,
        help="the whole main job on the built-in simulated tunnel",
        description="Design, run over Modbus TCP on the simulated tunnel (the sequential "
        "database strategy), reduce, model, diagnose, build and export the database, and "
        "write the HTML report. An earlier demo in --out is replaced once the new one has "
        "finished; any other non-empty folder is refused.",
    )
    p.add_argument("--out", default="tunnelsid-demo", help="output folder (default %(default)s)")
