"""Run a loading schedule on a calibration stand, journalled as a campaign is.

``DIR/`` holds ``schedule.toml`` (as run), ``schedule.csv`` (the steps), ``journal.sqlite``
(the campaign journal: one row a step, pending -> commanded -> settled -> acquired ->
reduced), ``raw/step_NNNNN.nc`` (every sample of every step, written before the journal
says acquired) and, at the end, ``loadings.csv``: one row per loading with the applied loads
(the load cells' mean), the bridge outputs with the zeros removed (linear in time between the
bracketing zero readings) and their standard deviations. A killed run resumes: reduced steps
are never taken again, and a resume first checks the folder as a campaign's resume does
(:func:`tunnelsid.campaign.folder.require_consistent`: every raw file the journal recorded
there with its SHA-256, none it does not know), refusing a disagreement before it takes or
writes anything.
"""

from __future__ import annotations

import os
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import xarray as xr

from .. import data as tsdata
from ..balance import BRIDGES, COMPONENTS
from ..campaign.folder import FolderLock, raw_name, require_consistent
from ..campaign.journal import Journal, file_sha256
from ..errors import BadInput
from ..outputs import MARKER
from .schedule import ScheduleSpec, build_schedule

JOURNAL = "journal.sqlite"


def _steps(table: pd.DataFrame) -> list[dict[str, Any]]:
    return [
        {
            "kind": "zero" if row.role == "zero" else "data",
            "origin": str(row.role),
            "point": int(i),
            "run_order": int(row.run_order),
            "setpoints": {c: float(getattr(row, c)) for c in COMPONENTS},
        }
        for i, row in enumerate(table.itertuples(index=False))
    ]


def run_schedule(
    spec: ScheduleSpec,
    out_dir: str | os.PathLike,
    stand: Any,
    *,
    resume: bool = False,
    progress: Callable[[int, int], None] | None = None,
) -> pd.DataFrame:
    """Take every step of the schedule on ``stand`` (a connected rig-protocol device whose
    setpoints are the loads NF..YM) into ``out_dir``; returns the loadings table."""
    out = Path(out_dir)
    journal_path = out / JOURNAL
    if resume:
        if not journal_path.is_file():
            raise BadInput(f"--resume {str(out)!r}: no calibration journal there")
        if not (out / "schedule.csv").is_file():
            raise BadInput(f"--resume {str(out)!r}: no schedule.csv there (the steps as run)")
        table = pd.read_csv(out / "schedule.csv")
        journal = Journal(journal_path)
    else:
        if out.exists() and any(out.iterdir()):
            raise BadInput(
                f"--out {str(out)!r}: exists and is not empty (use --resume to continue a run)"
            )
        capacity = np.asarray(stand.capacity, dtype=float)
        table = build_schedule(spec, capacity)
        out.mkdir(parents=True, exist_ok=True)
        (out / MARKER).write_text("tunnelsid calibrate\n", encoding="utf-8")
        (out / "raw").mkdir(exist_ok=True)
        if spec.text:
            tsdata.write_text(out / "schedule.toml", spec.text)
        tsdata.write_text(out / "schedule.csv", table.to_csv(index=False))
        journal = Journal(journal_path, create=True)
        # the schedule is the plan: `tunnelsid check` verifies the folder as a campaign's
        meta = {"kind": "balance calibration", "name": spec.name, "planned": True}
        journal.add_steps(_steps(table), meta=meta)
    try:
        lock = FolderLock(out).acquire()  # one process takes the steps (BadInput naming it)
    except BaseException:
        journal.close()
        raise
    try:
        if resume:  # the journal is the truth once it agrees with the raw files on disk
            require_consistent(out, journal, f"; refusing to resume: see tunnelsid check {out}")
        total = len(journal.steps())
        while (step := journal.next_step()) is not None:
            if step.state in ("pending", "commanded", "settled"):
                journal.commanded(step.id, 0)
                stand.set(step.setpoints).wait()
                journal.settled(step.id)
                samples = stand.acquire(spec.duration, spec.rate)
                raw = raw_name(step.id)
                tsdata.write_netcdf(
                    samples,
                    out / raw,
                    title=f"tunnelsid balance calibration {spec.name}: samples of step {step.id}",
                    history=f"calibration stand samples of step {step.id} ({step.origin})",
                )
                journal.acquired(step.id, raw, file_sha256(out / raw))
                step = journal.step(step.id)
            with xr.open_dataset(out / str(step.raw)) as ds:
                row = {
                    name: float(ds[name].mean()) for name in (*BRIDGES, *COMPONENTS, "T_balance")
                }
                row.update({f"{b}_std": float(ds[b].std(ddof=1)) for b in BRIDGES})
                row["time"] = float(ds["time"].mean())
                row["n_samples"] = int(ds.sizes["sample"])
            journal.reduced(step.id, row)
            if progress is not None:
                progress(step.id + 1, total)
    finally:
        try:
            stand.safe().wait()
        finally:
            journal.close()
            lock.release()
    loadings = loadings_table(out, table)
    tsdata.write_text(out / "loadings.csv", loadings.to_csv(index=False))
    return loadings


def loadings_table(out_dir: str | os.PathLike, schedule: pd.DataFrame) -> pd.DataFrame:
    """The journal's reduced steps as loadings: zeros removed linearly in time between the
    bracketing zero readings (the nearest one at either end)."""
    with Journal(Path(out_dir) / JOURNAL) as journal:
        steps = [s for s in journal.steps() if s.state == "reduced"]
    rows = [{**s.reduced, "step": s.id, "point": s.point, "role": s.origin} for s in steps]
    frame = pd.DataFrame(rows)
    zeros = frame[frame.role == "zero"].sort_values("time")
    if zeros.empty:
        raise BadInput(f"{out_dir}: no zero reading in the journal; the loadings cannot be zeroed")
    data = frame[frame.role != "zero"].copy()
    for name in BRIDGES:
        data[name] = data[name] - np.interp(data["time"], zeros["time"], zeros[name])
    data["series"] = schedule["series"].to_numpy()[data["point"].to_numpy(dtype=int)]
    cols = ["step", "role", "series", *COMPONENTS, *BRIDGES, *(f"{b}_std" for b in BRIDGES)]
    return data[cols + ["T_balance", "time", "n_samples"]].reset_index(drop=True)
