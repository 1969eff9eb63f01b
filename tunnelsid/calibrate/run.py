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

import math
import os
import sqlite3
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import xarray as xr

from .. import data as tsdata
from ..balance import BRIDGES, COMPONENTS
from ..campaign.folder import (
    LOCK_FILE,
    FolderLock,
    FolderWriteError,
    raw_name,
    remove_if_only_lock,
    remove_partial_writes,
    require_consistent,
    write_failure,
    writing,
)
from ..campaign.journal import Journal, file_sha256
from ..errors import BadInput, RigFault
from ..outputs import MARKER, temp_target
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
    setpoints are the loads NF..YM) into ``out_dir``; returns the loadings table.

    The folder is locked (:class:`~tunnelsid.campaign.folder.FolderLock`) from the moment
    it exists to the last file written. A failed write of the folder (a full disk) stops
    the run the safe way: the stand's safe sequence, then RigFault (exit 3) naming the file;
    the folder stays resumable (a run stopped before its journal held the plan starts
    afresh on resume)."""
    out = Path(out_dir)
    if not resume and out.exists() and any(out.iterdir()):
        raise BadInput(
            f"--out {str(out)!r}: exists and is not empty (use --resume to continue a run)"
        )
    if resume and not out.is_dir():
        raise BadInput(f"--resume {str(out)!r}: no such calibration folder")
    capacity = np.asarray(stand.capacity, dtype=float)
    table = None if resume else build_schedule(spec, capacity)  # bad input: no folder made
    created = not out.exists()
    out.mkdir(parents=True, exist_ok=True)
    lock = FolderLock(out).acquire()  # one process takes the steps (BadInput naming it)
    journal: Journal | None = None
    try:
        try:
            if resume and not _only_creation_files(out):
                journal, table = _reopen(out)
            else:
                table = build_schedule(spec, capacity) if table is None else table
                journal = _create(spec, out, table, resume)
            _take_steps(spec, out, stand, journal, progress)
            loadings = loadings_table(out, table, journal)
            with writing(out / "loadings.csv"):
                tsdata.write_text(out / "loadings.csv", loadings.to_csv(index=False))
        except (FolderWriteError, sqlite3.OperationalError) as exc:
            why = exc if isinstance(exc, FolderWriteError) else write_failure(out / JOURNAL, exc)
            raise RigFault(
                f"writing the calibration folder failed: {why} - the stand made safe; the"
                f" calibration folder {out} is consistent: resume with --resume"
            ) from exc
        finally:
            if journal is not None:
                journal.close()
    finally:
        if created and journal is None:
            remove_if_only_lock(out)  # a run that wrote nothing leaves no folder
        lock.release()
    return loadings


#: What a calibration folder holds before its journal holds the plan (and nothing else).
CREATION_FILES = {MARKER, LOCK_FILE, "schedule.toml", "schedule.csv", "raw", JOURNAL}


def _only_creation_files(out: Path) -> bool:
    """True for a folder a run left before its journal held the plan: nothing measured,
    the journal absent, empty (a kill between creating its file and its schema) or
    without a plan."""
    journal = out / JOURNAL
    raw = out / "raw"
    sidecars = {f"{JOURNAL}-wal", f"{JOURNAL}-shm"}
    names = {p.name for p in out.iterdir() if not temp_target(p)}
    if not names <= CREATION_FILES | sidecars or (raw.is_dir() and any(raw.iterdir())):
        return False
    if not journal.exists() or journal.stat().st_size == 0:
        return True
    try:
        with Journal(journal) as opened:
            return not opened.meta().get("planned")
    except BadInput:
        return False  # unreadable: _reopen says why


def _create(spec: ScheduleSpec, out: Path, table: pd.DataFrame, resume: bool) -> Journal:
    """A new calibration folder (locked by the caller): the marker, the schedule as run
    and the journal with the plan (its commit point). ``resume``: a run stopped before the
    commit point left the files (:func:`_only_creation_files`), written again here."""
    if not resume and any(p.name != LOCK_FILE for p in out.iterdir()):
        raise BadInput(  # another run's, since we looked
            f"--out {str(out)!r}: exists and is not empty (use --resume to continue a run)"
        )
    remove_partial_writes(out)
    for name in (JOURNAL, f"{JOURNAL}-wal", f"{JOURNAL}-shm"):
        (out / name).unlink(missing_ok=True)  # empty: nothing was ever committed there
    with writing(out / MARKER):
        (out / MARKER).write_text("tunnelsid calibrate\n", encoding="utf-8")
        (out / "raw").mkdir(exist_ok=True)
    if spec.text:
        with writing(out / "schedule.toml"):
            tsdata.write_text(out / "schedule.toml", spec.text)
    with writing(out / "schedule.csv"):
        tsdata.write_text(out / "schedule.csv", table.to_csv(index=False))
    journal = Journal(out / JOURNAL, create=True)
    # the schedule is the plan: `tunnelsid check` verifies the folder as a campaign's
    meta = {
        "kind": "balance calibration",
        "name": spec.name,
        "planned": True,
        "schedule_sha256": file_sha256(out / "schedule.csv"),
    }
    try:
        journal.add_steps(_steps(table), meta=meta)
    except BaseException:
        journal.close()
        raise
    return journal


def _reopen(out: Path) -> tuple[Journal, pd.DataFrame]:
    """The journal of a calibration folder to resume (locked by the caller), once it
    agrees with the files on disk (the journal is the truth then), and its schedule."""
    if not (out / JOURNAL).is_file():
        raise BadInput(f"--resume {str(out)!r}: no calibration journal there")
    journal = Journal(out / JOURNAL)
    try:
        require_consistent(out, journal, f"; refusing to resume: see tunnelsid check {out}")
        table = _schedule(out, journal)
        remove_partial_writes(out)
    except BaseException:
        journal.close()
        raise
    return journal, table


def _schedule(out: Path, journal: Journal) -> pd.DataFrame:
    """``schedule.csv`` (the steps as run), checked against the journal's plan: BadInput
    naming the file when it cannot be read or is not the schedule the journal holds."""
    path = out / "schedule.csv"
    refuse = f"; it must be the schedule this folder was started with (see tunnelsid check {out})"
    if not path.is_file():
        raise BadInput(f"{path}: missing (the steps as run){refuse}")
    try:
        table = pd.read_csv(path)
        planned = _steps(table)
        table["series"]  # noqa: B018 - the loadings table reads it
    except (pd.errors.ParserError, pd.errors.EmptyDataError, UnicodeDecodeError) as exc:
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise BadInput(f"{path}: not a readable CSV ({first}){refuse}") from None
    except (AttributeError, KeyError, TypeError, ValueError) as exc:
        raise BadInput(
            f"{path}: not a loading schedule ({type(exc).__name__}: {exc}){refuse}"
        ) from None
    recorded = journal.steps()
    for i, (mine, step) in enumerate(zip(planned, recorded, strict=False)):
        same = (mine["kind"], mine["origin"], mine["point"], mine["run_order"]) == (
            step.kind,
            step.origin,
            step.point,
            step.run_order,
        ) and all(
            math.isclose(v, step.setpoints.get(c, math.nan), rel_tol=1e-12, abs_tol=1e-12)
            for c, v in mine["setpoints"].items()
        )
        if not same:
            raise BadInput(f"{path}: row {i + 1} is not step {i} of the journal's plan{refuse}")
    if len(planned) != len(recorded):
        raise BadInput(f"{path}: {len(planned)} steps, the journal's plan {len(recorded)}{refuse}")
    return table


def _take_steps(
    spec: ScheduleSpec,
    out: Path,
    stand: Any,
    journal: Journal,
    progress: Callable[[int, int], None] | None,
) -> None:
    """Take and reduce every step the journal has not reduced, then the stand's safe
    sequence, however the loop ends."""
    try:
        total = len(journal.steps())
        while (step := journal.next_step()) is not None:
            if step.state in ("pending", "commanded", "settled"):
                journal.commanded(step.id, 0)
                stand.set(step.setpoints).wait()
                journal.settled(step.id)
                samples = stand.acquire(spec.duration, spec.rate)
                raw = raw_name(step.id)
                with writing(out / raw):
                    tsdata.write_netcdf(
                        samples,
                        out / raw,
                        title=f"tunnelsid balance calibration {spec.name}: samples of step"
                        f" {step.id}",
                        history=f"calibration stand samples of step {step.id} ({step.origin})",
                    )
                    sha = file_sha256(out / raw)
                journal.acquired(step.id, raw, sha)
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
        stand.safe().wait()


def loadings_table(
    out_dir: str | os.PathLike, schedule: pd.DataFrame, journal: Journal | None = None
) -> pd.DataFrame:
    """The journal's reduced steps as loadings: zeros removed linearly in time between the
    bracketing zero readings (the nearest one at either end). ``journal``: the folder's, when
    the caller has it open (else opened here)."""
    if journal is None:
        with Journal(Path(out_dir) / JOURNAL) as opened:
            return loadings_table(out_dir, schedule, opened)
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
