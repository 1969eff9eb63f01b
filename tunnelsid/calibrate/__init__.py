"""The calibration stage: design the balance loadings, apply them on the calibration stand,
fit the calibration with term selection, check it on held-out loads, feed the reduction.

    import tunnelsid.calibrate as tc
    result = tc.calibrate("designs/calibration.toml", "cal-out")
    print(result.fit.summary())          # terms, residuals and check loads in % capacity
    # cal-out/balance.toml: the rig file's [balance] section the reduction reads

``build_schedule(spec, capacity)`` (the loading schedule), ``run_schedule(spec, dir, stand)``
(through the rig protocol and the campaign journal), ``fit_calibration(loadings, capacity)``
(both forms, check loads) are the parts.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import tomli_w

from .. import data as tsdata
from ..campaign.folder import writing
from ..errors import BadInput
from ..validate import json_plain
from .fit import BalanceFit, CheckResult, fit_calibration, predict_loads
from .run import loadings_table, run_schedule
from .schedule import KINDS, ScheduleSpec, build_schedule, load_schedule, schedule_from_dict

__all__ = [
    "KINDS",
    "BalanceFit",
    "CalibrationResult",
    "CheckResult",
    "ScheduleSpec",
    "balance_toml",
    "build_schedule",
    "calibrate",
    "fit_calibration",
    "load_schedule",
    "loadings_table",
    "predict_loads",
    "run_schedule",
    "schedule_from_dict",
]


@dataclass(frozen=True)
class CalibrationResult:
    """What ``calibrate`` wrote and found."""

    out_dir: Path
    fit: BalanceFit
    loadings: Any  # pandas DataFrame: the loadings table (DIR/loadings.csv)
    balance_file: Path

    def to_json(self) -> dict[str, Any]:
        return {
            "out": str(self.out_dir),
            "balance_file": str(self.balance_file),
            **self.fit.to_json(),
        }


def balance_toml(fit: BalanceFit, provenance: dict[str, Any] | None = None) -> str:
    """The ``[balance]`` section as TOML text, in the rig file's layout."""
    head = (
        "# Balance calibration written by tunnelsid calibrate: paste into a rig file or name\n"
        "# this file as a campaign's reduction.calibration. Components NF AF SF RM PM YM;\n"
        "# R = C1 F + C2 h(F) (+ C3 x(F)), h(F) = [F_i F_j for i <= j] row-major (mV/V).\n"
    )
    return head + tomli_w.dumps({"balance": fit.balance_table(provenance)})


def calibrate(
    schedule: str | os.PathLike | ScheduleSpec,
    out_dir: str | os.PathLike,
    *,
    resume: bool = False,
    seed: int | None = None,
    progress: Any = None,
) -> CalibrationResult:
    """Run a schedule file on the rig's calibration stand, fit and check the calibration,
    write ``DIR/balance.toml`` and ``DIR/calibration.json`` (the HTML report is
    ``tunnelsid.report.calibration.calibration_report(result.fit, result.loadings, path)``)."""
    import json

    from ..rig.config import load_rig_file
    from ..rig.stand import SimStand

    spec = schedule if isinstance(schedule, ScheduleSpec) else load_schedule(schedule)
    if spec.rig is None:
        raise BadInput("schedule: calibration.rig: missing (the rig whose balance is calibrated)")
    config = load_rig_file(spec.rig)
    if spec.rig_overrides:
        config = config.with_overrides(**spec.rig_overrides)
    if config.kind != "simulated":
        raise BadInput(
            f"calibration.rig: transport {config.kind!r}: the calibration stand is driven "
            "in-process on the simulated balance only (transport simulated)"
        )
    stand = SimStand(config, seed=seed, hold=spec.hold, max_pct=spec.max_pct)
    stand.connect()
    try:
        loadings = run_schedule(spec, out_dir, stand, resume=resume, progress=progress)
    finally:
        stand.close()
    fit = fit_calibration(
        loadings,
        config.balance["capacity"],
        model=spec.fit_model,
        selection=spec.selection,
        tolerance_pct=spec.tolerance_pct,
    )
    out = Path(out_dir)
    # derived from the journal (a --resume writes them again): a failed write names its file
    with writing(out / "balance.toml"):
        balance_file = tsdata.write_text(
            out / "balance.toml", balance_toml(fit, {"schedule": spec.name, "rig": str(spec.rig)})
        )
    with writing(out / "calibration.json"):
        tsdata.write_text(
            out / "calibration.json",
            json.dumps(json_plain(fit.to_json()), indent=1, allow_nan=False),
        )
    return CalibrationResult(out_dir=out, fit=fit, loadings=loadings, balance_file=balance_file)
