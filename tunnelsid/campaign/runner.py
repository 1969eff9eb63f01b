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
the folder resumable (a signal acts at once while the run waits on the rig, else right
after the write of the folder it came in); rig faults, signals and a folder that cannot be
written raise :class:`RigFault` (exit 3), bad input :class:`BadInput` (exit 2), anything
else propagates (exit 1, "internal error").
"""

from __future__ import annotations

import contextlib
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
from ..validate import json_plain
from .augment import existing_points, round_steps, tare_groups, travel_ordered
from .config import CampaignConfig, load_campaign
from .folder import (
    LOCK_FILE,
    SESSION_ENDED,
    FolderLock,
    FolderWriteError,
    measured_data,
    only_creation_files,
    raw_name,
    remove_if_only_lock,
    remove_partial_writes,
    require_consistent,
    set_aside_unreadable_points,
    writing,
)
from .journal import Journal, Step, file_sha256
from .live import LiveModel, candidate_points, live_terms, targets_met
from .plan import load_test_matrix, plan_steps, with_confirmation
from .reduction import (
    ReductionContext,
    load_raw,
    points_dataset,
    reduction_config,
    replay,
    run_step_reduction,
    step_raw,
    write_points,
    write_raw,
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
        self._interruptible = 0  # > 0 while waiting on the rig: a stop signal raises at once
        self._pending_signal: int | None = None  # a stop signal that came during a write
        self._points_repair: str | None = None  # an unreadable points.nc set aside
        # from the first instant: a stop signal while the folder is created or the rig
        # reached is a stop as any other, never the default handler's half-written exit
        self._previous_handlers = self._install_signal_handlers()
        try:
            self.lock = self._lock_folder(out, resume)
        except BaseException:
            self._restore_signal_handlers()
            raise
        try:
            self.journal = self._open_folder(resume)
            meta = self.journal.meta()
            self.factors: list[str] = meta["factors"]
            self.candidates = _candidates(meta, self.journal.path)
        except BaseException as exc:
            if self.journal is not None:
                self.journal.close()
            self._close_rig()
            self._unlock(failed=True)
            self._restore_signal_handlers()
            stop = self._start_stopped(exc)
            if stop is exc:
                raise
            raise stop from None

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
        try:
            out.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise BadInput(f"--out {out}: cannot create the folder ({exc.strerror})") from None
        try:
            return FolderLock(out).acquire()
        except BadInput:
            raise  # another run holds it: the folder and its lock file are that run's
        except BaseException:
            if self._created:
                remove_if_only_lock(out)
            raise

    def _unlock(self, failed: bool = False) -> None:
        """Release the lock; a folder this run created and left empty goes too (while the
        lock is still held, so that no other run can have taken it in between)."""
        if failed and self._created:
            remove_if_only_lock(self.out)
        self.lock.release()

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
                if only_creation_files(out):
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
            try:
                require_consistent(out, journal, refuse)
                self._points_repair = set_aside_unreadable_points(out)
            except BaseException:
                journal.close()
                raise
            return journal
        if jpath.exists():
            raise BadInput(f"--out {out}: already holds a campaign (use --resume to continue it)")
        if out.exists() and any(p.name != LOCK_FILE for p in out.iterdir()):
            hint = (
                " (a run killed while creating it: use --resume)"
                if only_creation_files(out)
                else ""
            )
            raise BadInput(f"--out {out}: exists and is not empty{hint}")
        return self._create(out)

    def _create(self, out: Path) -> Journal:
        """Plan the campaign, check it against the envelope, then create the folder."""
        cfg = self.cfg
        with self._rig_wait():  # nothing written yet: a stop signal acts at once (a long
            # optimal-design search is stopped by Ctrl-C, not run to its end)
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
                "rig_sha256": file_sha256(out / "rig.toml"),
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
                "design_figures": json_plain(
                    getattr(design_obj, "figures", None) or {}, nonfinite="keep"
                ),
                "occupancy_predicted": self._predict(steps),
                "augment_rounds": 0,
                "tare_groups": tare_groups(steps),
                "created": time.time(),
                "software": f"tunnelsid {__version__}",
            },
        )
        return journal

    # -- the run ------------------------------------------------------------------------
    def run(self) -> CampaignResult:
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
            self._restore_signal_handlers()
            self._close_rig()
            self.journal.close()
            self._unlock()

    def _restore_signal_handlers(self) -> None:
        for signum, handler in self._previous_handlers.items():
            signal.signal(signum, handler)
        self._previous_handlers = {}

    def _start_stopped(self, exc: BaseException) -> BaseException:
        """The error a start that failed on ``exc`` raises: a stop signal (one that came
        while the rig was being reached; the tunnel has not moved) is a stop as any other,
        RigFault (exit 3), with nothing measured and nothing half-written."""
        if not isinstance(exc, _Signal):
            return exc
        journal = self.out / Journal.FILE
        where = (
            f"the campaign folder {self.out} is consistent: resume with --resume"
            if journal.exists()
            else f"no campaign folder was left at {self.out}: run it again"
            if not self.out.exists()
            else f"the folder {self.out} holds no journal yet: run it again with --resume"
        )
        return RigFault(
            f"stopped by {exc.args[0]} while the campaign was starting, before the tunnel"
            f" moved: nothing measured; {where}"
        )

    def _install_signal_handlers(self) -> dict[int, Any]:
        """SIGTERM, SIGINT and SIGHUP stop the run the safe way (main thread only: signal
        handlers cannot be set elsewhere, and there the default handlers stay)."""
        if threading.current_thread() is not threading.main_thread():
            return {}

        def handler(signum: int, frame: Any) -> None:
            if self._stopping:  # a second signal must not break the safe sequence
                return
            if not self._interruptible:  # writing the folder: stop at the next safe point
                self._pending_signal = signum
                return
            raise _Signal(signum)

        return {s: signal.signal(s, handler) for s in STOP_SIGNALS}

    @contextlib.contextmanager
    def _rig_wait(self):
        """A wait on the rig (settling, acquiring; or the planning, before anything is
        written), where a stop signal acts at once. Anywhere
        else (the journal, raw files, points.nc) it waits for the next of these or the next
        step: an exception raised inside a library's write can leave its lock held (the
        netCDF writer's: the run hung with the wind on) or the write half done."""
        self._check_stop()
        self._interruptible += 1
        try:
            yield
        finally:
            self._interruptible -= 1

    @contextlib.contextmanager
    def _uninterrupted(self):
        """Writing the folder from inside a rig wait (a rig event recorded)."""
        saved, self._interruptible = self._interruptible, 0
        try:
            yield
        finally:
            self._interruptible = saved
        if saved:
            self._check_stop()

    def _check_stop(self) -> None:
        """Act on a stop signal that came while the folder was being written."""
        if self._pending_signal is not None and not self._stopping:
            raise _Signal(self._pending_signal)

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
        self._check_stop()  # one that came while the folder was created: before anything else
        remove_partial_writes(self.out)
        steps = self.journal.steps()
        self._check_envelope(steps)
        if self.rig is None:
            with self._rig_wait():
                self.rig = self._open_rig()
        self._event("session", "campaign session started", detail={"resume": self.taken})
        self.units = self.journal.meta().get("units") or self._channel_units()
        self.journal.set_meta({"units": self.units, "settle_rule": self._settle_rule()})
        self.ctx = ReductionContext(self.reduction)
        replay(self.ctx, steps)
        self.live = self._live_model(steps)
        self.t_offset = self._time_offset(steps)
        if self._points_repair:  # rebuilt before the tunnel moves, and said so
            self.write_points()
            self._event("repair", self._points_repair)
        status = self._loop()
        self._check_stop()  # one that came in the last writes or the augment decision
        occupancy = self.occupancy()
        self.journal.set_meta({"occupancy": occupancy})
        ds = self.write_points()
        self._check_stop()  # a stopped run is never reported complete
        self._event("session", f"{SESSION_ENDED}: {status}")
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
        try:
            with self._uninterrupted():
                self._event(f"rig-{ev['kind']}", str(ev.get("message", "")), self._step_id, detail)
        except Exception as exc:  # noqa: BLE001 - a full disk must not stop the safe sequence
            sys.stderr.write(
                f"tunnelsid run: rig-{ev['kind']}: {ev.get('message', '')} (not recorded:"
                f" {type(exc).__name__}: {exc})\n"
            )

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
                self._check_stop()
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
        # the verdict on the points measured, in whichever session they were
        if status == "complete" and self.cfg.stop.pse_target and self.live.rows:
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
        with self._rig_wait():
            health = rig.health()
        if not health.ok:
            raise RigFault(f"rig not healthy before step {step.id}: {'; '.join(health.faults)}")
        setpoints = step.setpoints
        sweep = self._sweep(step)
        self.journal.commanded(step.id, sweep)
        step = self.journal.step(step.id)
        with self._rig_wait():
            rig.set(setpoints).wait()  # the rig's settle rule (campaign changes applied at open)
        self.journal.settled(step.id)
        samples = acq.samples
        if step.kind == "zero" and self.cfg.zeros.samples:
            samples = self.cfg.zeros.samples
        with self._rig_wait():
            data = rig.acquire(samples / acq.rate, acq.rate)
        raw = step_raw(data, step, self._campaign_time_offset(data))
        name = raw_name(step.id)
        with writing(self.out / name):  # the folder, not the rig: not a link error
            write_raw(raw, self.out / name)
            sha = file_sha256(self.out / name)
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
        # with the sequential strategy the line keeps its last round's verdict (the family
        # that judges the targets), not the single live model's figures beside it
        if stop.criterion != "live" or not self.journal.meta().get("strategy_rounds"):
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
        """Design exhausted: if a PSE target is unmet, add points where variance is highest
        (the sequential strategy, ``criterion = "live"``, has rounds of its own)."""
        stop = self.cfg.stop
        if stop.criterion == "live":
            return self._sequential_round()
        rounds = int(self.journal.meta().get("augment_rounds", 0))
        if not stop.augment or rounds >= stop.augment_rounds or not stop.pse_target:
            return 0
        rows = self.live.rows
        report = self.live_fit()
        if targets_met(report, stop.pse_target):
            return 0
        from ..design import augment

        done, _ = tsdata.split_confirmation(pd.DataFrame(rows))  # held-out points inform no design
        existing = existing_points(done, self.factors)
        new = augment(existing, self.cfg.design["spec"], stop.augment, stop.criterion)
        return self._add_round(
            new,
            existing,
            len(rows),
            f"{len(new)} points added where the prediction variance is highest",
            {"report": report},
        )

    def _sequential_round(self) -> int:
        """One round of the sequential strategy (:func:`.sequential.plan_round`): fit the
        competing models, judge them against the targets, add points or stop."""
        from .sequential import plan_round

        meta = self.journal.meta()
        if meta.get("strategy_status"):
            return 0
        frame = pd.DataFrame(self.live.rows)
        rounds = int(meta.get("augment_rounds", 0))
        plan = plan_round(
            frame, self.candidates, self.factors, self.cfg.live, self.cfg.stop, rounds
        )
        self._fit_text = plan.verdict.text()
        history = list(meta.get("strategy_rounds") or []) + [
            json_plain(plan.verdict.to_json(), nonfinite="keep")
        ]
        if plan.status is not None:
            self.journal.set_meta({"strategy_rounds": history, "strategy_status": plan.status})
            self._event("stop", f"sequential strategy after {len(frame)} points: {plan.status}")
            return 0
        last = self.journal.steps("WHERE kind='data'", last=True, limit=1)
        points = travel_ordered(
            plan.points,
            self.factors,
            meta["ranges"],
            self.rig_config,
            start=last[0].setpoints if last else None,
        )
        fit_frame, _ = tsdata.split_confirmation(frame)
        return self._add_round(
            points,
            existing_points(fit_frame, self.factors),
            len(frame),
            f"{len(points)} points added where the models' prediction variance and"
            f" disagreement are highest ({self._fit_text})",
            {"choice": plan.choice},
            {"strategy_rounds": history},
        )

    def _add_round(
        self,
        points: pd.DataFrame,
        existing: pd.DataFrame,
        data_done: int,
        message: str,
        detail: dict[str, Any],
        meta: dict[str, Any] | None = None,
    ) -> int:
        """Plan a round's ``points`` as steps (:func:`.augment.round_steps`), check them
        against the envelope and add them to the journal with the round's ``meta`` and an
        ``augment`` event; returns the number of points added."""
        before = self.journal.meta()
        rounds = int(before.get("augment_rounds", 0))
        groups = int(before.get("tare_groups") or 0)
        first = 1 + max(s.point for s in self.journal.steps("WHERE kind='data'"))
        new, steps = round_steps(
            self.cfg,
            points,
            existing,
            self.factors,
            round_no=rounds + 1,
            first_point=first,
            tare_group_start=groups,
            data_done=data_done,
        )
        self._check_envelope_dicts(steps)
        self.journal.add_steps(
            steps,
            meta={
                "augment_rounds": rounds + 1,
                "tare_groups": groups + tare_groups(steps),
                **(meta or {}),
            },
        )
        self._event(
            "augment", message, detail={"points": new[self.factors].to_dict("records"), **detail}
        )
        return len(new)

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
        with writing(self.out / "points.nc"):
            return write_points(self.out, self.journal, self.ctx, self.units, self.live_reports)


# --------------------------------------------------------------------------- helpers


def _ranges(design_obj: Any, matrix: pd.DataFrame, factors: list[str]) -> dict[str, list[float]]:
    """Factor ranges: the design's region, else the span of the matrix."""
    space_ranges = getattr(getattr(design_obj, "factors", None), "ranges", None) or {}
    return {
        f: [float(x) for x in space_ranges.get(f, (matrix[f].min(), matrix[f].max()))]
        for f in factors
    }


def _candidates(meta: dict[str, Any], journal: Path) -> pd.DataFrame:
    """The live model's candidate points of the journal's meta, one column per factor
    (BadInput naming the journal for rows of another length: a journal edited by hand)."""
    factors, rows = meta["factors"], meta["candidates"]
    bad = next((r for r in rows if len(r) != len(factors)), None)
    if bad is not None:
        raise BadInput(
            f"journal {journal}: meta candidates holds the row {bad!r}: expected"
            f" {len(factors)} numbers, one per factor {factors} (the journal was edited by hand?)"
        )
    return pd.DataFrame(rows, columns=factors)


def _terms(meta: dict[str, Any]):
    from ..terms import parse_terms

    return parse_terms(meta["terms"])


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
