"""The campaign runner: envelope check, set, settle, acquire, reduce, record, per step.

``run_campaign(campaign, out_dir, resume=False, rig=None, progress=True)`` owns ``out_dir``:

    campaign.toml   the campaign file as run          rig.toml     the rig file as run
    matrix.csv      the test matrix in run order       journal.sqlite   the journal (WAL)
    raw/step_NNNNN.nc   raw samples of every step, written atomically before the journal
                        records them
    points.nc, points.csv   the campaign dataset, regenerated atomically from the journal
    events.log      one JSON line per event (faults, trips, stops, sessions)

A SIGKILL at any instant leaves the journal at its last transaction: resuming reduces a step
found acquired from its raw file, takes again the one step that was interrupted before its
samples were recorded, and never touches a reduced step. A resume first verifies the journal
against ``raw/`` and ``points.nc`` (:func:`tunnelsid.campaign.folder.verify_folder`) and
refuses a folder where they disagree, rather than take measured points again.

One process per folder: the run holds ``DIR/.tunnelsid.lock`` (``flock``, released by the
kernel however the process ends). Every way a run can stop after the rig is connected (a rig
fault or safety trip, SIGTERM, SIGINT, SIGHUP, an OSError writing the folder, an unexpected
exception) runs the rig's safe sequence, records a ``stop`` or ``fault`` event and leaves
the folder resumable; rig faults, signals and a folder that cannot be written raise
:class:`RigFault` (exit 3), bad input :class:`BadInput` (exit 2), anything else propagates
(exit 1, "internal error").
"""

from __future__ import annotations

import json
import math
import os
import signal
import sqlite3
import sys
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import xarray as xr

from .. import __version__
from .. import data as tsdata
from ..errors import BadInput, RigFault
from ..reduce import BRIDGES
from .config import CampaignConfig, load_campaign
from .folder import LOCK_FILE, FolderLock, measured_data, remove_partial_writes, verify_folder
from .journal import Journal, Step, file_sha256
from .live import LiveModel, candidate_points, live_terms, targets_met
from .plan import load_test_matrix, plan_steps, with_confirmation
from .reduction import (
    ReductionContext,
    points_dataset,
    reduction_config,
    replay,
    run_step_reduction,
    step_raw,
)

#: points.nc/csv are regenerated from the journal at most this often while running (wall s),
#: and always at a live refit, a fault and the end (the journal holds every point anyway).
POINTS_EVERY = 2.0
#: Rig event kinds recorded in the campaign's journal and event log.
RIG_EVENTS = ("warn", "trip", "safe", "fault")
#: Signals that stop a run the safe way (the safe sequence, an event, exit 3).
STOP_SIGNALS = (signal.SIGTERM, signal.SIGINT, signal.SIGHUP)


class _Signal(BaseException):
    """A stop signal arrived (raised by the runner's handler in the main thread)."""

    def __init__(self, signum: int) -> None:
        super().__init__(signal.Signals(signum).name)
        self.signum = signum


class FolderWriteError(Exception):
    """Writing the campaign folder failed (disk full, read-only, removed)."""


@dataclass
class CampaignResult:
    """What a campaign run leaves: the folder, its dataset and how it ended."""

    out_dir: Path
    dataset: xr.Dataset
    status: str
    n_data: int
    n_planned: int
    taken: int
    live: list[dict[str, Any]] = field(default_factory=list)
    events: list[dict[str, Any]] = field(default_factory=list)
    design_figures: dict[str, Any] = field(default_factory=dict)
    occupancy: dict[str, Any] = field(default_factory=dict)
    strategy: list[dict[str, Any]] = field(default_factory=list)

    def to_json(self) -> dict[str, Any]:
        last = self.live[-1] if self.live else None
        return {
            "out_dir": str(self.out_dir),
            "status": self.status,
            "n_points": self.n_data,
            "n_planned": self.n_planned,
            "taken_this_run": self.taken,
            "points": str(self.out_dir / "points.nc"),
            "live_model": last,
            "design_figures": self.design_figures,
            "occupancy": self.occupancy,
            "strategy": self.strategy,
            "events": [e for e in self.events if e["kind"] != "session"],
        }


def run_campaign(
    campaign: str | os.PathLike | CampaignConfig,
    out_dir: str | os.PathLike,
    *,
    resume: bool = False,
    rig: Any = None,
    progress: bool = True,
    rig_overrides: dict[str, Any] | None = None,
) -> CampaignResult:
    """Run (or resume) a campaign into ``out_dir``; returns a :class:`CampaignResult`.

    ``rig``: None (open the campaign's rig file), a rig file path, or a connected object that
    implements :class:`tunnelsid.rig.protocol.Rig` (as ``open_rig`` returns it; the runner
    does not connect it again, and closes only the rigs it opened).
    Steps settle by the rig's own rule (``rig.settle_rule``, changed for this run by the
    campaign's ``[acquisition]`` settle keys and restored afterwards).
    ``rig_overrides`` go to ``open_rig`` (e.g. ``port=``), over the campaign's own.
    Raises BadInput for a bad campaign or an out-of-envelope matrix (before the tunnel
    moves) and RigFault for a fault or a trip (the folder stays resumable).
    """
    cfg = campaign if isinstance(campaign, CampaignConfig) else load_campaign(campaign)
    out = Path(out_dir)
    runner = _Runner(cfg, out, resume=resume, rig=rig, progress=progress, overrides=rig_overrides)
    return runner.run()


class _Runner:
    def __init__(self, cfg, out: Path, *, resume, rig, progress, overrides) -> None:
        from ..rig import load_rig_file

        self.cfg = cfg
        self.out = out
        self.progress = progress
        self.taken = 0
        self.live_reports: list[dict[str, Any]] = []
        if resume and (out / "rig.toml").exists():
            self.rig_file = out / "rig.toml"  # the rig file as run
        elif isinstance(rig, (str, os.PathLike)):
            self.rig_file = Path(rig)
        else:
            self.rig_file = Path(cfg.rig)
        self.rig_config = load_rig_file(self.rig_file)
        self.reduction = reduction_config(cfg.reduction, self.rig_config, cfg.tares.mode)
        self._rig_arg = rig
        self._overrides = {**cfg.rig_overrides, **(overrides or {})}
        # bad overrides (a port beyond 65535, text for a number) are bad input, found now
        self.rig_config.with_overrides(**{k: v for k, v in self._overrides.items() if k != "truth"})
        self.rig: Any = None
        self._owns_rig = False
        self._rig_rule: Any = None  # a passed-in rig's own settle rule, restored at the end
        self._last_write = time.monotonic()
        self._fit_text = "no fit yet"
        self._closed = False
        self._step_id: int | None = None
        self.journal: Journal | None = None
        self._session_t0: float | None = None  # rig clock at this session's first sample
        self._made_safe = False  # the safe sequence ran for the error being raised
        self._stopping = False  # stopping: further signals wait for the safe sequence
        self.lock = self._lock_folder(out, resume)
        try:
            self.journal = self._open_folder(resume)
        except BaseException:
            self._close_rig()
            self._unlock(failed=True)
            raise
        meta = self.journal.meta()
        self.factors: list[str] = meta["factors"]
        self.candidates = pd.DataFrame(meta["candidates"], columns=self.factors)

    def _close_rig(self) -> None:
        if self.rig is None:
            return
        if self._owns_rig:
            _quiet_close(self.rig)
        elif self._rig_rule is not None:
            self.rig.settle_rule = self._rig_rule
            self._rig_rule = None

    # -- the lock -----------------------------------------------------------------------
    def _lock_folder(self, out: Path, resume: bool) -> FolderLock:
        """Create the folder if needed and lock it (BadInput naming the holder's pid)."""
        if resume and not out.is_dir():
            what = "no such campaign folder" if not out.exists() else "not a folder"
            raise BadInput(f"--resume: {out}: {what}")
        if out.exists() and not out.is_dir():
            raise BadInput(f"--out {out}: exists and is not a folder")
        self._created = not out.exists()
        out.mkdir(parents=True, exist_ok=True)
        try:
            return FolderLock(out).acquire()
        except BaseException:
            if self._created:
                _remove_if_only_lock(out)
            raise

    def _unlock(self, failed: bool = False) -> None:
        """Release the lock; a folder this run created and left empty goes too."""
        self.lock.release()
        if failed and self._created:
            _remove_if_only_lock(self.out)

    # -- the folder ---------------------------------------------------------------------
    def _open_folder(self, resume: bool) -> Journal:
        out, cfg = self.out, self.cfg
        jpath = out / Journal.FILE
        if resume:
            refuse = (
                f"; refusing to resume (points already measured would be taken again):"
                f" see tunnelsid check {out}"
            )
            if not jpath.exists():
                measured = measured_data(out)
                if measured:
                    raise BadInput(f"--resume: {jpath} is missing but {measured[0]}{refuse}")
                if _only_creation_files(out):
                    # never started, or killed while the folder was being created
                    return self._create(out)
                raise BadInput(f"--resume: {out} holds no campaign journal")
            try:
                journal = Journal(jpath)
            except BadInput as exc:
                if measured_data(out) or jpath.stat().st_size > 0:
                    raise BadInput(f"--resume: {exc}{refuse}") from None
                return self._create(out)  # killed between creating the file and its schema
            meta = journal.meta()
            if not meta.get("planned"):
                measured = measured_data(out)
                if measured:
                    journal.close()
                    raise BadInput(
                        f"--resume: journal {jpath} holds no plan but {measured[0]}{refuse}"
                    )
                journal.close()
                return self._create(out)
            if meta.get("campaign_sha256") != cfg.sha256:
                journal.close()
                raise BadInput(
                    f"--resume: {cfg.source} differs from the campaign file this folder was"
                    f" started with ({out / 'campaign.toml'}); resume with that one"
                )
            problems = verify_folder(out, journal)
            if problems:
                journal.close()
                more = f" (and {len(problems) - 1} more)" if len(problems) > 1 else ""
                raise BadInput(
                    f"--resume: the journal {jpath} disagrees with the folder: {problems[0]}"
                    f"{more}{refuse}"
                )
            return journal
        if jpath.exists():
            raise BadInput(f"--out {out}: already holds a campaign (use --resume to continue it)")
        if out.exists() and any(p.name != _LOCK_NAME for p in out.iterdir()):
            hint = (
                " (a run killed while creating it: use --resume)"
                if _only_creation_files(out)
                else ""
            )
            raise BadInput(f"--out {out}: exists and is not empty{hint}")
        return self._create(out)

    def _create(self, out: Path) -> Journal:
        """Plan the campaign, check it against the envelope, then create the folder."""
        cfg = self.cfg
        matrix, factors, design_obj = load_test_matrix(cfg, self.rig_config)
        if cfg.stop.criterion == "live":
            from .sequential import check_start

            check_start(matrix, factors, cfg.live.max_order, cfg.live.splines)
        n_design = int((matrix["confirmation"] == 0).sum())
        n_conf = cfg.confirmation.count(n_design)
        matrix = with_confirmation(matrix, factors, design_obj, n_conf, cfg.confirmation.seed)
        steps = plan_steps(cfg, matrix, factors)
        self._check_envelope_dicts(steps)  # a bad matrix is refused before anything exists
        self.rig = self._open_rig()  # and a rig that cannot be reached leaves no folder
        (out / "raw").mkdir(exist_ok=True)
        tsdata.write_text(out / "campaign.toml", cfg.text or cfg.source.read_text("utf-8"))
        tsdata.write_text(out / "rig.toml", self.rig_file.read_text(encoding="utf-8"))
        tsdata.write_table(matrix, out / "matrix.csv")
        # an empty point table first, so the folder is readable from the first instant
        empty = points_dataset([], factors, {}, {"campaign": cfg.name})
        tsdata.write_table(
            empty,
            out / "points.nc",
            title=f"tunnelsid campaign {cfg.name}: reduced points",
            history="campaign folder created",
        )
        tsdata.write_table(empty, out / "points.csv")
        ranges = _ranges(design_obj, matrix, factors)
        candidates = candidate_points(ranges, design_obj)
        journal = Journal(out / Journal.FILE, create=True)
        # the plan and its meta land in one transaction: the commit point of creation
        journal.add_steps(
            steps,
            meta={
                "planned": True,
                "campaign": cfg.name,
                "campaign_sha256": cfg.sha256,
                "campaign_source": str(cfg.source),
                "rig_source": str(self.rig_file),
                "design_source": str(cfg.design.get("matrix") or cfg.design.get("spec_source")),
                "factors": factors,
                "ranges": ranges,
                "candidates": candidates[factors].to_numpy().tolist(),
                "terms": [str(t) for t in live_terms(cfg.live.model, factors, design_obj)],
                "n_design": n_design,
                "confirmation": {
                    "n": int(matrix["confirmation"].sum()),
                    "seed": cfg.confirmation.seed,
                    "points": [int(p) for p in matrix.loc[matrix.confirmation == 1, "point"]],
                    "rule": "scrambled Sobol points inside the design region, randomised"
                    " into the run order; held out of every fit",
                },
                "design_figures": _plain(getattr(design_obj, "figures", None) or {}),
                "occupancy_predicted": self._predict(steps),
                "augment_rounds": 0,
                "tare_groups": _groups(steps),
                "created": time.time(),
                "software": f"tunnelsid {__version__}",
            },
        )
        return journal

    # -- the run ------------------------------------------------------------------------
    def run(self) -> CampaignResult:
        previous = self._install_signal_handlers()
        try:
            try:
                return self._run()
            except BaseException as exc:
                stop = self._abort(exc)
                if stop is exc:
                    raise
                raise stop from exc
        finally:
            self._closed = True
            for signum, handler in previous.items():
                signal.signal(signum, handler)
            self._close_rig()
            self.journal.close()
            self._unlock()

    def _install_signal_handlers(self) -> dict[int, Any]:
        """SIGTERM, SIGINT and SIGHUP stop the run the safe way (main thread only: signal
        handlers cannot be set elsewhere, and there the default handlers stay)."""
        if threading.current_thread() is not threading.main_thread():
            return {}

        def handler(signum: int, frame: Any) -> None:
            if not self._stopping:  # a second signal must not break the safe sequence
                raise _Signal(signum)

        return {s: signal.signal(s, handler) for s in STOP_SIGNALS}

    def _abort(self, exc: BaseException) -> BaseException:
        """The run is stopping on ``exc``: make the tunnel safe (unless done for this very
        error), record the stop and return the exception to raise."""
        self._stopping = True
        if isinstance(exc, _Signal | KeyboardInterrupt):
            name = exc.args[0] if isinstance(exc, _Signal) else "SIGINT"
            why = f"stopped by {name}"
        elif isinstance(exc, FolderWriteError | OSError | sqlite3.OperationalError):
            why = f"writing the campaign folder failed: {type(exc).__name__}: {exc}"
        elif isinstance(exc, BadInput | RigFault):
            why = str(exc)
        else:
            why = f"internal error: {type(exc).__name__}: {exc}"
        if not self._made_safe:
            detail = self._safe(None, why) if self.rig is not None else {"why": why}
            self._record_stop(f"step {self._step_id}: {why}", detail)
        else:
            detail = {"safe_sequence": "done"}
        if isinstance(exc, RigFault | BadInput):
            return exc
        if isinstance(exc, _Signal | KeyboardInterrupt | FolderWriteError | OSError) or (
            isinstance(exc, sqlite3.OperationalError)
        ):
            return RigFault(
                f"{why} - safe sequence {detail.get('safe_sequence', 'not needed')}; the"
                f" campaign folder {self.out} is consistent: resume with --resume"
            )
        return exc  # a bug: exit 1 with the original error, the tunnel made safe

    def _record_stop(self, message: str, detail: dict[str, Any]) -> None:
        """The stop event, as far as the folder can still be written (a full disk may
        refuse the journal, the event log or both; stderr always gets the line)."""
        try:
            self._event("stop", message, self._step_id, detail)
            return
        except Exception:  # noqa: BLE001 - best effort: the journal may be unwritable
            pass
        sys.stderr.write(f"tunnelsid run: stop: {message}\n")

    def _run(self) -> CampaignResult:
        remove_partial_writes(self.out)
        steps = self.journal.steps()
        self._check_envelope(steps)
        if self.rig is None:
            self.rig = self._open_rig()
        self._event("session", "campaign session started", detail={"resume": self.taken})
        self.units = self.journal.meta().get("units") or self._channel_units()
        self.journal.set_meta({"units": self.units, "settle_rule": self._settle_rule()})
        self.ctx = ReductionContext(self.reduction)
        replay(self.ctx, steps)
        self.live = self._live_model(steps)
        self.t_offset = self._time_offset(steps)
        status = self._loop()
        occupancy = self.occupancy()
        self.journal.set_meta({"occupancy": occupancy})
        ds = self.write_points()
        self._event("session", f"campaign session ended: {status}")
        return CampaignResult(
            out_dir=self.out,
            dataset=ds,
            status=status,
            n_data=int(ds.sizes.get("point", 0)),
            n_planned=sum(1 for s in self.journal.steps() if s.kind == "data"),
            taken=self.taken,
            live=self.live_reports,
            events=self.journal.events(),
            design_figures=self.journal.meta().get("design_figures") or {},
            occupancy=occupancy,
            strategy=list(self.journal.meta().get("strategy_rounds") or []),
        )

    def _predict(self, steps: Sequence[Any]) -> dict[str, Any]:
        """Tunnel time of ``steps`` from the rig file (:mod:`tunnelsid.campaign.timing`)."""
        from .timing import predict_occupancy

        p = predict_occupancy(
            steps,
            self.rig_config,
            self.cfg.acquisition,
            zero_samples=self.cfg.zeros.samples,
        )
        p.pop("per_step_s")
        return p

    def occupancy(self) -> dict[str, Any]:
        """Tunnel time: predicted when the campaign was planned, predicted for the steps
        taken (augmentations included), and measured on the campaign clock (s)."""
        from .timing import measured_occupancy

        done = [s for s in self.journal.steps() if s.state == "reduced"]
        return {
            "predicted_at_design": self.journal.meta().get("occupancy_predicted"),
            "predicted": self._predict(done) if done else None,
            "measured": measured_occupancy(done),
        }

    def _open_rig(self) -> Any:
        from ..rig import open_rig

        self._owns_rig = self._rig_arg is None or isinstance(self._rig_arg, (str, os.PathLike))
        if not self._owns_rig:
            rig = self._rig_arg
        else:
            source = self._rig_arg if self._rig_arg is not None else self.rig_file
            rig = open_rig(source, **self._overrides)  # connected
        self._apply_settle_rule(rig)
        if hasattr(rig, "on_event"):  # the rig's own warnings, trips and safe sequences
            rig.on_event(self._rig_event)
        return rig

    def _apply_settle_rule(self, rig: Any) -> None:
        """The campaign's ``[acquisition]`` settle keys change the rig's own settle rule; a
        rig passed in gets its rule back when the campaign ends (``_close_rig``)."""
        changes = self.cfg.acquisition.settle_changes()
        rule = getattr(rig, "settle_rule", None)
        if rule is None:
            if changes:
                raise BadInput(
                    f"[acquisition] {', '.join(sorted(changes))}: this rig settles by its own"
                    " rule (it has no settle_rule to change); leave them to the rig"
                )
            return
        self._rig_rule = rule
        rig.settle_rule = rule.changed(**changes)

    def _rig_event(self, ev: dict[str, Any]) -> None:
        """Record a rig event (balance warning, trip, safe sequence) as campaign data."""
        if self._closed or self.journal is None or ev.get("kind") not in RIG_EVENTS:
            return
        detail = {k: v for k, v in ev.items() if k not in ("kind", "message")}
        self._event(f"rig-{ev['kind']}", str(ev.get("message", "")), self._step_id, detail)

    def _settle_rule(self) -> dict[str, Any] | None:
        """The rig's settle rule as this session runs it (None: a rig with its own)."""
        rule = getattr(self.rig, "settle_rule", None)
        return rule.describe() if rule is not None else None

    def _channel_units(self) -> dict[str, str]:
        try:
            return {name: info.units for name, info in self.rig.describe().items()}
        except RigFault:
            raise
        except Exception:  # noqa: BLE001 - units are decoration; a driver may not know them
            return {}

    def _time_offset(self, steps: list[Step]) -> float:
        """Campaign time continues across sessions from the last time recorded (plus 1 s,
        so a resumed session never repeats a time); the rig clock may restart at zero."""
        last = [s.reduced.get("time") for s in steps if s.reduced and "time" in s.reduced]
        finite = [t for t in last if t is not None and math.isfinite(t)]
        return max(finite) + 1.0 if finite else 0.0

    def _loop(self) -> str:
        bar = self._bar()
        status = "complete"
        try:
            while True:
                step = self.journal.next_step()
                if step is None:
                    added = self._maybe_augment()
                    if added:
                        bar.total = self._n_data_planned()
                        bar.refresh()
                        continue
                    break
                bar.set_postfix_str(f"{_describe(step)} | {self._fit_text}", refresh=False)
                self._do_step(step)
                if step.kind == "data":
                    bar.update(1)
                    stop = self._after_data_point()
                    if time.monotonic() - self._last_write >= POINTS_EVERY:
                        self.write_points()
                    if stop:
                        status = stop
                        self._skip_rest(stop)
        finally:
            bar.close()
        verdict = self.journal.meta().get("strategy_status")
        if status == "complete" and verdict:
            status = f"complete: {verdict}"
        if status == "complete" and self.cfg.stop.pse_target and self.live_reports:
            if not targets_met(self.live_fit(), self.cfg.stop.pse_target):
                status = "complete: PSE target not met"
        return status

    def _bar(self):
        from tqdm import tqdm

        steps = self.journal.steps()
        done = sum(1 for s in steps if s.kind == "data" and s.done)
        return tqdm(
            total=self._n_data_planned(),
            initial=done,
            desc=f"campaign {self.cfg.name}",
            unit="pt",
            file=sys.stderr,
            disable=not self.progress,
            dynamic_ncols=True,
        )

    def _n_data_planned(self) -> int:
        return sum(1 for s in self.journal.steps() if s.kind == "data" and s.state != "skipped")

    # -- one step -----------------------------------------------------------------------
    def _do_step(self, step: Step) -> None:
        self._step_id = step.id
        if step.state == "acquired":  # taken before a crash: its samples are on disk
            raw = self._load_raw(step)
        else:
            try:
                raw = self._take(step)
            except RigFault as exc:
                self._fault(step, exc)
            except (OSError, TimeoutError) as exc:  # a driver's raw link error is a rig fault
                self._fault(step, RigFault(f"rig link error: {type(exc).__name__}: {exc}"))
            step = self.journal.step(step.id)
        row = run_step_reduction(self.ctx, step, raw)
        self.journal.reduced(step.id, row)
        if step.kind == "data":
            self.live.add(row)

    def _take(self, step: Step) -> xr.Dataset:
        """Command, settle and acquire one step; returns the raw record written to disk."""
        rig, acq = self.rig, self.cfg.acquisition
        health = rig.health()
        if not health.ok:
            raise RigFault(f"rig not healthy before step {step.id}: {'; '.join(health.faults)}")
        setpoints = step.setpoints
        sweep = self._sweep(step)
        self.journal.commanded(step.id, sweep)
        step = self.journal.step(step.id)
        rig.set(setpoints).wait()  # the rig's settle rule (campaign changes applied at open)
        self.journal.settled(step.id)
        samples = acq.samples
        if step.kind == "zero" and self.cfg.zeros.samples:
            samples = self.cfg.zeros.samples
        data = rig.acquire(samples / acq.rate, acq.rate)
        raw = step_raw(data, step, self._campaign_time_offset(data))
        name = f"raw/step_{step.id:05d}.nc"
        try:
            _write_raw(raw, self.out / name)
            sha = file_sha256(self.out / name)
        except OSError as exc:  # the folder, not the rig: not a link error
            raise FolderWriteError(f"{self.out / name}: {exc}") from exc
        self.journal.acquired(step.id, name, sha)
        self.taken += 1
        return raw

    def _campaign_time_offset(self, samples: xr.Dataset) -> float:
        """Offset turning rig-clock sample times into seconds since the campaign started."""
        t = np.asarray(samples["time"].values, dtype=float) if "time" in samples.coords else None
        if t is None or t.size == 0:
            return 0.0
        if self._session_t0 is None:
            self._session_t0 = float(t[0])
        return self.t_offset - self._session_t0

    def _sweep(self, step: Step) -> int:
        """Direction alpha was last moved before this step: +1 up, -1 down, 0 never moved."""
        a = step.setpoints.get("alpha")
        if a is None:
            return 0
        for prev in self.journal.steps("WHERE id < ?", (step.id,), last=True):
            b = prev.setpoints.get("alpha")
            if b is not None and b != a:
                return int(np.sign(a - b))
        return 0

    def _load_raw(self, step: Step) -> xr.Dataset:
        if not step.raw:
            raise BadInput(f"step {step.id}: journal says acquired but names no raw file")
        return load_raw(self.out / step.raw)

    # -- faults -------------------------------------------------------------------------
    def _safe(self, step: Step | None, why: str) -> dict[str, Any]:
        """Run the rig's safe sequence (once more after reconnecting when the first try
        fails: a signal may have cut a transaction short); the outcome as event detail."""
        detail: dict[str, Any] = {"why": why}
        reconnected = False
        for attempt in range(2):
            try:
                if attempt:
                    _quiet_close(self.rig)
                    reconnected = True
                    self.rig.connect()
                self.rig.safe().wait()
                detail["safe_sequence"] = "done"
                break
            except Exception as exc:  # noqa: BLE001 - the trip is recorded whatever happens
                detail["safe_sequence"] = f"failed: {type(exc).__name__}: {exc}"
        try:
            h = self.rig.health()
            detail["health"] = {"ok": h.ok, "state": h.state, "faults": list(h.faults)}
        except Exception as exc:  # noqa: BLE001
            detail["health"] = f"unreadable: {exc}"
        if reconnected:  # a link opened only for the safe sequence is not left open
            _quiet_close(self.rig)
        return detail

    def _fault(self, step: Step, exc: RigFault) -> None:
        self._stopping = True
        detail = self._safe(step, str(exc))
        self._made_safe = True
        detail["exception"] = type(exc).__name__
        self._event("fault", f"step {step.id} ({step.kind}): {exc}", step.id, detail)
        try:
            self.write_points()
        except Exception:  # noqa: BLE001 - the journal already holds everything
            pass
        raise type(exc)(
            f"{exc} - safe sequence {detail['safe_sequence']}; the campaign folder {self.out}"
            " is consistent: clear the fault, then resume with --resume"
        ) from exc

    def _event(self, kind: str, message: str, step: int | None = None, detail: Any = None):
        ev = self.journal.event(kind, message, step, detail)
        line = json.dumps(ev, default=str)
        with open(self.out / "events.log", "a", encoding="utf-8") as fh:
            fh.write(line + "\n")
            fh.flush()
            os.fsync(fh.fileno())
        if self.progress and kind != "session":
            sys.stderr.write(f"tunnelsid run: {kind}: {message}\n")
        return ev

    # -- live model and stop rules ------------------------------------------------------
    def _after_data_point(self) -> str | None:
        live, stop = self.cfg.live, self.cfg.stop
        n = len(self.live.rows)
        if stop.max_points is not None and n >= stop.max_points:
            if stop.criterion == "live":  # the last round's verdict on what the budget bought
                self._sequential_round()
                if not any(s.kind == "data" and not s.done for s in self.journal.steps()):
                    return None
            return f"stopped: max_points {stop.max_points} reached"
        if live.every <= 0 or n % live.every:
            return None
        report = self.live_fit()
        self.write_points()
        self._fit_text = _postfix(report)
        if stop.pse_target and n >= stop.min_points and targets_met(report, stop.pse_target):
            self._event("stop", f"PSE targets met after {n} points", detail=report)
            return "stopped: PSE target met"
        return None

    def _live_model(self, steps: list[Step]) -> LiveModel:
        meta, live = self.journal.meta(), self.cfg.live
        model = LiveModel(
            live.responses,
            self.factors,
            _terms(meta),
            self.candidates,
            method=live.method,
            max_order=live.max_order,
            ranges=meta["ranges"],
        )
        for s in steps:
            if s.kind == "data" and s.state == "reduced" and s.reduced is not None:
                model.add(s.reduced)
        return model

    def live_fit(self) -> dict[str, Any]:
        report = self.live.report()
        report["time"] = time.time()
        self.live_reports.append(report)
        return report

    def _maybe_augment(self) -> int:
        """Design exhausted: if a PSE target is unmet, add points where variance is highest."""
        stop = self.cfg.stop
        if stop.criterion == "live":
            return self._sequential_round()
        meta = self.journal.meta()
        rounds = int(meta.get("augment_rounds", 0))
        if not stop.augment or rounds >= stop.augment_rounds or not stop.pse_target:
            return 0
        rows = self.live.rows
        report = self.live_fit()
        if targets_met(report, stop.pse_target):
            return 0
        from ..design import augment

        done, _ = tsdata.split_confirmation(pd.DataFrame(rows))  # held-out points inform no design
        existing = self._existing_points(done)
        new = augment(existing, self.cfg.design["spec"], stop.augment, stop.criterion)
        new, steps, groups = self._round_steps(new, existing, rounds, meta, len(rows))
        self.journal.add_steps(
            steps, meta={"augment_rounds": rounds + 1, "tare_groups": groups + _groups(steps)}
        )
        self._event(
            "augment",
            f"{len(new)} points added where the prediction variance is highest",
            detail={"points": new[self.factors].to_dict("records"), "report": report},
        )
        return len(new)

    def _existing_points(self, done: pd.DataFrame) -> pd.DataFrame:
        """The factor settings (commanded where recorded) and point ids of the points taken."""
        cols = self.factors + [f"{f}_set" for f in self.factors if f"{f}_set" in done] + ["point"]
        return done[[c for c in cols if c in done]]

    def _round_steps(
        self, points: pd.DataFrame, existing: pd.DataFrame, rounds: int, meta: dict, data_done: int
    ) -> tuple[pd.DataFrame, list, int]:
        """An augmentation round's new points as journal steps (numbered after the last data
        point, envelope-checked): ``(new rows, steps, tare groups before the round)``."""
        first = 1 + max(s.point for s in self.journal.steps("WHERE kind='data'"))
        new = _augment_rows(points, self.factors, first, existing)
        groups = int(meta.get("tare_groups") or 0)
        steps = plan_steps(
            self.cfg,
            new,
            self.factors,
            origin=f"augment-{rounds + 1}",
            tare_group_start=groups,
            data_done=data_done,
            initial=False,
        )
        self._check_envelope_dicts(steps)
        return new, steps, groups

    def _sequential_round(self) -> int:
        """One round of the sequential strategy (:mod:`tunnelsid.campaign.sequential`):
        fit the competing models, judge them against the targets, add points or stop."""
        from .sequential import choose_points, fit_family, judge

        stop, live = self.cfg.stop, self.cfg.live
        meta = self.journal.meta()
        if meta.get("strategy_status"):
            return 0
        rounds = int(meta.get("augment_rounds", 0))
        frame = pd.DataFrame(self.live.rows)
        fit_frame, held_out = tsdata.split_confirmation(frame)
        families = {
            r: fit_family(
                fit_frame, r, self.factors, max_order=live.max_order, splines=live.splines
            )
            for r in live.responses
            if r in fit_frame.columns
        }
        families = {r: f for r, f in families.items() if f}
        verdict = judge(
            families,
            held_out,
            self.candidates,
            confirmation_rms=stop.confirmation_rms,
            interval_target=stop.interval_target,
            n_points=len(frame),
        )
        self._fit_text = verdict.text()
        history = list(meta.get("strategy_rounds") or []) + [_plain(verdict.to_json())]
        n_done = len(frame)
        budget = (stop.max_points - n_done) if stop.max_points is not None else stop.augment
        status = None
        if verdict.targets_met:
            status = "targets met"
        elif rounds >= stop.augment_rounds or budget <= 0 or stop.augment <= 0:
            status = "budget spent, targets not met: " + ", ".join(verdict.unmet)
        if status is not None:
            self.journal.set_meta({"strategy_rounds": history, "strategy_status": status})
            self._event("stop", f"sequential strategy after {n_done} points: {status}")
            return 0
        points, why = choose_points(
            families, self.candidates, min(stop.augment, budget), self.factors
        )
        points = self._travel_ordered(points)
        existing = self._existing_points(fit_frame)
        new, steps, groups = self._round_steps(points, existing, rounds, meta, n_done)
        self.journal.add_steps(
            steps,
            meta={
                "augment_rounds": rounds + 1,
                "tare_groups": groups + _groups(steps),
                "strategy_rounds": history,
            },
        )
        self._event(
            "augment",
            f"{len(new)} points added where the models' prediction variance and disagreement"
            f" are highest ({self._fit_text})",
            detail={"points": new[self.factors].to_dict("records"), "choice": why},
        )
        return len(new)

    def _travel_ordered(self, points: pd.DataFrame) -> pd.DataFrame:
        """New points in a travel-minimising order from where the rig stands, each factor
        weighed by its axis rate (:func:`tunnelsid.design.order.travel_order`)."""
        from ..design.order import travel_order
        from .timing import travel_costs

        ranges = self.journal.meta()["ranges"]
        lo = np.array([ranges[f][0] for f in self.factors], dtype=float)
        hi = np.array([ranges[f][1] for f in self.factors], dtype=float)
        half = np.where(hi > lo, 0.5 * (hi - lo), 1.0)
        mid = 0.5 * (hi + lo)
        costs = travel_costs(self.rig_config, ranges)
        cost = np.array([costs[f] for f in self.factors])
        U = (points[self.factors].to_numpy(dtype=float) - mid) / half
        last = self.journal.steps("WHERE kind='data'", last=True, limit=1)
        start = None
        if last:
            sp = last[0].setpoints
            start = (
                np.array([sp.get(f, m) for f, m in zip(self.factors, mid, strict=True)]) - mid
            ) / half
        return points.iloc[travel_order(U, cost, start)].reset_index(drop=True)

    def _skip_rest(self, reason: str) -> None:
        pending = [s.id for s in self.journal.steps() if s.kind == "data" and not s.done]
        if pending:
            self.journal.skip(pending, reason)
        self._event("stop", reason)

    # -- envelope -----------------------------------------------------------------------
    def _check_envelope(self, steps: list[Step]) -> None:
        self._check_envelope_dicts(
            [
                {"setpoints": s.setpoints, "id": s.id, "kind": s.kind, "point": s.point}
                for s in steps
                if not s.done
            ]
        )

    def _check_envelope_dicts(self, steps: list[dict]) -> None:
        """Every planned state against the rig envelope (per-axis and combined limits),
        before the tunnel moves: a bad matrix is refused as a whole."""
        from ..rig.safety import Safety

        safety = Safety(self.rig_config)
        state: dict[str, float] = {}
        for i, s in enumerate(steps):
            try:
                safety.validate(s["setpoints"])
            except BadInput as exc:
                raise BadInput(
                    f"campaign {self.cfg.source}: step {s.get('id', i)}: {exc}"
                ) from None
            state.update(s["setpoints"])
            bad = safety.violations(state)
            if bad:
                what = "design point" if s["kind"] == "data" else f"{s['kind']} point"
                raise BadInput(
                    f"campaign {self.cfg.source}: {what} {s.get('point', '')} (step"
                    f" {s.get('id', i)}, setpoints {s['setpoints']}) is outside the rig envelope:"
                    f" {'; '.join(bad)}; refused before the tunnel moves"
                )

    # -- outputs ------------------------------------------------------------------------
    def write_points(self) -> xr.Dataset:
        self._last_write = time.monotonic()
        return write_points(self.out, self.journal, self.ctx, self.units, self.live_reports)


def write_points(out: Path, journal: Journal, ctx, units, live=None) -> xr.Dataset:
    """points.nc and points.csv from the journal's reduced data rows (atomic writes)."""
    meta = journal.meta()
    rows = [s.reduced for s in journal.steps("WHERE kind='data' AND state='reduced'")]
    attrs = _provenance(meta, ctx)
    if live:
        attrs["live_model"] = json.dumps(live[-1], default=str)
    ds = points_dataset(rows, meta["factors"], units, attrs)
    title = f"tunnelsid campaign {meta.get('campaign') or out.name}: reduced points"
    tsdata.write_table(ds, out / "points.nc", title=title, history=f"{len(rows)} points reduced")
    tsdata.write_table(ds, out / "points.csv")
    return ds


# --------------------------------------------------------------------------- helpers


def _provenance(meta: dict[str, Any], ctx: ReductionContext) -> dict[str, Any]:
    """Dataset attrs: where the points come from and how they were reduced."""
    return {
        "campaign": meta.get("campaign"),
        "campaign_sha256": meta.get("campaign_sha256"),
        "campaign_source": meta.get("campaign_source"),
        "rig_source": meta.get("rig_source"),
        "design_source": meta.get("design_source"),
        "terms": ",".join(meta.get("terms", [])),
        "software": f"tunnelsid {__version__}",
        **ctx.attrs(),
    }


def _write_raw(ds: xr.Dataset, path: Path) -> None:
    step = ds.attrs.get("step", path.stem)
    tsdata.write_netcdf(
        ds,
        path,
        title=f"tunnelsid raw samples of campaign step {step}",
        history=f"raw samples of step {step} ({ds.attrs.get('kind', 'data')}) acquired",
    )


def load_raw(path: Path) -> xr.Dataset:
    """One step's raw samples (dimension sample)."""
    try:
        with xr.open_dataset(path, engine="netcdf4") as ds:
            return tsdata.annotate(ds.load())
    except (OSError, ValueError) as exc:
        raise BadInput(f"raw samples {path}: unreadable ({exc})") from None


def _ranges(design_obj: Any, matrix: pd.DataFrame, factors: list[str]) -> dict[str, list[float]]:
    """Factor ranges: the design's region, else the span of the matrix."""
    space_ranges = getattr(getattr(design_obj, "factors", None), "ranges", None) or {}
    return {
        f: [float(x) for x in space_ranges.get(f, (matrix[f].min(), matrix[f].max()))]
        for f in factors
    }


def _plain(obj: Any) -> Any:
    """Plain JSON types (numpy scalars and arrays converted) for the journal's meta."""
    from ..validate import json_plain

    return json_plain(obj, nonfinite="keep")


_LOCK_NAME = LOCK_FILE


def _remove_if_only_lock(out: Path) -> None:
    """Remove a folder that holds nothing but its lock file (a run that never started)."""
    try:
        if {p.name for p in out.iterdir()} <= {_LOCK_NAME}:
            (out / _LOCK_NAME).unlink(missing_ok=True)
            out.rmdir()
    except OSError:
        pass


def _only_creation_files(out: Path) -> bool:
    """True for a folder that a run left before its journal existed."""
    if not out.exists():
        return True
    if not out.is_dir():
        return False
    names = {p.name for p in out.iterdir() if not p.name.startswith(".")}
    raw = out / "raw"
    return names <= {
        "campaign.toml",
        "rig.toml",
        "matrix.csv",
        "points.nc",
        "points.csv",
        "raw",
    } and (not raw.exists() or not any(raw.iterdir()))


def _groups(steps: list[dict]) -> int:
    return len({s["tare_group"] for s in steps if s["kind"] == "tare"})


def _terms(meta: dict[str, Any]):
    from ..terms import parse_terms

    return parse_terms(meta["terms"])


def _augment_rows(
    new: pd.DataFrame, factors: list[str], first_point: int, existing
) -> pd.DataFrame:
    """Augmented runs as matrix rows: a run that repeats a point taken keeps its point id
    (a replicate), a new location gets a new id from ``first_point``; run order follows."""
    if not set(factors) <= set(new.columns):
        raise BadInput(f"design.augment returned columns {list(new.columns)}, not the factors")
    df = new[factors].reset_index(drop=True).astype(float)
    taken = {}
    for _, row in existing.iterrows():
        key = tuple(np.round([row.get(f"{f}_set", row[f]) for f in factors], 9))
        taken.setdefault(key, int(row["point"]))
    ids, fresh = [], first_point
    for _, row in df.iterrows():
        key = tuple(np.round(row[factors].to_numpy(dtype=float), 9))
        if key not in taken:
            taken[key] = fresh
            fresh += 1
        ids.append(taken[key])
    df["point"] = ids
    df["run_order"] = np.arange(len(df)) + first_point
    df["block"] = int(new["block"].iloc[0]) if "block" in new else 0
    df["replicate"] = [sum(1 for j in ids[:i] if j == p) for i, p in enumerate(ids)]
    df["check_standard"] = 0
    return df


def _describe(step: Step) -> str:
    """The current step for the progress line: 'point 12: alpha=8 beta=2'."""
    where = " ".join(f"{k}={v:g}" for k, v in step.setpoints.items() if k != "qbar")
    if step.kind == "data":
        return f"point {step.point}: {where}"
    return f"{'wind-off zero' if step.kind == 'zero' else 'tare'}: {where}"


def _postfix(report: dict[str, Any]) -> str:
    parts = []
    for r, m in report.get("models", {}).items():
        if "pse" in m:
            parts.append(f"{r} PSE {m['pse']:.2g}")
        c = m.get("confirmation")
        if c and c.get("n"):
            parts.append(
                f"{r} confirmation rms {c['rms']:.2g} ({100 * c['coverage_95']:.0f} % of"
                f" {c['n']} in the 95 % intervals)"
            )
    mv = report.get("max_variance")
    if mv:
        where = ",".join(f"{k}={v:.3g}" for k, v in mv["where"].items())
        parts.append(f"max var at {where}")
    return "; ".join(parts) or "live model: too few points yet"


def _quiet_close(rig: Any) -> None:
    try:
        rig.close()
    except Exception:  # noqa: BLE001 - closing a dead link must not hide the real error
        pass


def _zero_track(folder: Path, steps: Sequence[Any]) -> tuple[np.ndarray, np.ndarray] | None:
    """Times (s) and mean bridge outputs (mV/V) of every wind-off zero, in time order."""
    track = []
    for step in steps:
        if step.kind == "zero":
            raw = load_raw(folder / step.raw)
            bridges = [float(np.nanmean(raw[b].values)) for b in BRIDGES]
            track.append((float(np.nanmean(raw["time"].values)), bridges))
    if len(track) < 2:
        return None
    track.sort()
    return np.array([t for t, _ in track]), np.array([b for _, b in track])


def reduce_campaign(
    campaign_dir: str | os.PathLike,
    *,
    reduction: dict[str, Any] | None = None,
    zeros: str = "previous",
) -> xr.Dataset:
    """Re-reduce a campaign folder from its raw samples, without the tunnel.

    Runs every recorded step through the same causal chain as the live run (zeros, tare
    polars, data points in step order). With the folder's own settings the result equals
    its points.nc; ``reduction`` (a ``[reduction]`` table, optionally with ``tares_mode``)
    re-reduces with other settings, e.g. the wall corrections switched on. ``zeros``:
    "previous" (as live: the last wind-off zero before each point) or "interpolate"
    (linear in time between the zeros that bracket each point: the balance's thermal drift
    between zeros removed, what only a reduction after the run can do).
    """
    if zeros not in ("previous", "interpolate"):
        raise BadInput(f"reduce: zeros {zeros!r}: expected previous or interpolate")
    from ..rig import load_rig_file
    from ..validate import read_toml

    folder = Path(campaign_dir)
    if not (folder / Journal.FILE).exists():
        raise BadInput(f"{folder}: not a campaign folder (no {Journal.FILE})")
    raw_cfg, _ = read_toml(folder / "campaign.toml", "campaign file")
    settings = dict(raw_cfg.get("reduction", {}))
    tares_mode = raw_cfg.get("tares", {}).get("mode", "fit")
    if reduction:
        reduction = dict(reduction)
        tares_mode = reduction.pop("tares_mode", tares_mode)
        settings.update(reduction)
    cfg = reduction_config(settings, load_rig_file(folder / "rig.toml"), tares_mode)
    rows = []
    with Journal(folder / Journal.FILE) as journal:
        meta = journal.meta()
        steps = list(journal.steps("WHERE state IN ('acquired', 'reduced') AND raw IS NOT NULL"))
        ctx = ReductionContext(cfg, _zero_track(folder, steps) if zeros == "interpolate" else None)
        for step in steps:
            row = run_step_reduction(ctx, step, load_raw(folder / step.raw))
            if step.kind == "data":
                rows.append(row)
    attrs = {**_provenance(meta, ctx), "rereduced_from": str(folder)}
    return points_dataset(rows, meta["factors"], meta.get("units") or {}, attrs)
