"""The campaign folder's guards: one process at a time, and the journal checked against disk.

- :class:`FolderLock`: an OS-level lock (``fcntl.flock`` on ``DIR/.tunnelsid.lock``) held for
  the whole run. The kernel releases it when the process ends, however it ends (a SIGKILL
  too); a second process gets :class:`BadInput` (exit 2) naming the holder's pid.
- :func:`verify_folder`: the journal is the truth, and it is checked before a resume trusts
  it. Every step the journal says was acquired has its raw file, with the SHA-256 recorded
  when it was written; every raw file on disk belongs to a step the journal recorded (only
  the one step in flight at a kill may have samples the journal has not recorded yet); the
  point table holds no point the journal does not; the copies ``campaign.toml`` and
  ``rig.toml`` (which the re-reduction reads; a calibration's ``schedule.csv``) are the
  files the run used (their SHA-256 in the journal's meta, :data:`COPIES`). Any
  disagreement (a journal emptied or rolled back by a lost ``-wal`` file, raw files
  replaced or deleted, a copy edited) is reported, and ``run --resume`` refuses instead of
  taking measured points again.
- :func:`folder_report`: the state of a folder for ``tunnelsid check DIR``.
- :func:`writing`: a failed write of the folder (a full disk, a read-only or removed folder)
  is a :class:`FolderWriteError` naming the file; a run stops on it the safe way (exit 3).
"""

from __future__ import annotations

import contextlib
import fcntl
import os
import re
import shutil
import time
from collections import Counter
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from ..data import fsync_folder
from ..errors import BadInput
from ..outputs import remove_temporary_files, temporary_files
from .journal import STATES, Journal, file_sha256

LOCK_FILE = ".tunnelsid.lock"
#: The files a run keeps as it ran them and the journal meta key of each one's SHA-256
#: (a campaign's copies the re-reduction reads; a calibration's schedule of steps).
COPIES = (
    ("campaign.toml", "campaign_sha256"),
    ("rig.toml", "rig_sha256"),
    ("schedule.csv", "schedule_sha256"),
)
_RAW_RE = re.compile(r"^step_(\d+)\.nc$")


def raw_name(step_id: int) -> str:
    """The raw-samples file of journal step ``step_id``, relative to the folder (what
    :data:`_RAW_RE` reads back)."""
    return f"raw/step_{int(step_id):05d}.nc"


class FolderWriteError(Exception):
    """Writing a run's folder failed (disk full, read-only, removed); the message names the
    file (:func:`write_failure`)."""


def write_failure(path: Path, exc: BaseException) -> str:
    """What a failed write of the folder says: the file, the error (netCDF reports a full
    disk as a RuntimeError "HDF error") and the space left on that disk."""
    try:
        free = f"{shutil.disk_usage(path.parent).free / 1e6:.3g} MB free there"
    except OSError:
        free = "free space unknown"
    return f"{path}: {type(exc).__name__}: {exc} ({free})"


@contextlib.contextmanager
def writing(path: Path) -> Iterator[None]:
    """A write of ``path`` in a run's folder: an OSError, or the RuntimeError the netCDF
    library raises for one, is a :class:`FolderWriteError` naming the file."""
    try:
        yield
    except (OSError, RuntimeError) as exc:
        raise FolderWriteError(write_failure(path, exc)) from exc


class FolderLock:
    """Exclusive lock of one campaign folder for the life of a run (``with FolderLock(d):``)."""

    def __init__(self, folder: str | os.PathLike) -> None:
        self.folder = Path(folder)
        self.path = self.folder / LOCK_FILE
        self.fd: int | None = None

    def acquire(self) -> FolderLock:
        """Take the lock or raise BadInput naming the process that holds it."""
        fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            pid = _read_pid(fd)
            os.close(fd)
            raise BadInput(
                f"--out {self.folder}: in use by another tunnelsid run (pid {pid});"
                " one process per campaign folder"
            ) from None
        os.ftruncate(fd, 0)
        os.pwrite(fd, f"{os.getpid()}\n".encode("ascii"), 0)
        os.fsync(fd)
        self.fd = fd
        return self

    def release(self) -> None:
        """Release the lock (the file stays: removing it would let two processes hold
        locks on different files of the same name)."""
        if self.fd is not None:
            os.close(self.fd)
            self.fd = None

    def __enter__(self) -> FolderLock:
        return self.acquire()

    def __exit__(self, *exc: Any) -> None:
        self.release()


def _read_pid(fd: int) -> str:
    try:
        text = os.pread(fd, 32, 0).decode("ascii", "replace").strip()
    except OSError:
        text = ""
    return text if text.isdigit() else "unknown"


def lock_holder(folder: str | os.PathLike) -> str | None:
    """The pid (text) of the process running in ``folder``, None when none is."""
    path = Path(folder) / LOCK_FILE
    if not path.is_file():
        return None
    fd = os.open(path, os.O_RDONLY)
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_SH | fcntl.LOCK_NB)
        except BlockingIOError:
            return _read_pid(fd)
        fcntl.flock(fd, fcntl.LOCK_UN)
        return None
    finally:
        os.close(fd)


def raw_files(folder: Path) -> dict[int, Path]:
    """Step id -> raw sample file found in ``folder/raw``."""
    raw = folder / "raw"
    out: dict[int, Path] = {}
    if raw.is_dir():
        for p in raw.iterdir():
            m = _RAW_RE.match(p.name)
            if m:
                out[int(m.group(1))] = p
    return out


def stored_points(folder: Path) -> tuple[int, list[int] | None]:
    """Points in ``folder/points.nc`` and the journal step of each (None without a step
    column); (0, []) when there is no point table."""
    path = folder / "points.nc"
    if not path.exists():
        return 0, []
    import xarray as xr

    try:
        with xr.open_dataset(path, engine="netcdf4") as ds:
            n = int(ds.sizes.get("point", 0))
            steps = [int(s) for s in ds["step"].values] if "step" in ds and n else None
    except (OSError, ValueError, KeyError) as exc:
        raise BadInput(f"{path}: unreadable point table ({exc})") from None
    return n, (steps if n else [])


def measured_data(folder: Path, points: tuple[int, list[int] | None] | None = None) -> list[str]:
    """What in a folder without a usable journal shows that points were measured.
    ``points``: :func:`stored_points` when the caller has read it (else read here, an
    unreadable table counting as none)."""
    found = []
    raws = raw_files(folder)
    if raws:
        found.append(f"{len(raws)} raw sample files in {folder / 'raw'}")
    if points is None:
        try:
            points = stored_points(folder)
        except BadInput:
            points = (0, [])
    n = points[0]
    if n:
        found.append(f"{n} points in {folder / 'points.nc'}")
    return found


def verify_folder(
    folder: Path,
    journal: Journal,
    *,
    checksums: bool = True,
    points: tuple[int, list[int] | None] | None = None,
) -> list[str]:
    """Every way the journal and the files of ``folder`` disagree (empty: they agree).
    ``points``: :func:`stored_points` when the caller has read it."""
    problems: list[str] = []
    meta = journal.meta()
    run = "calibration" if meta.get("kind") == "balance calibration" else "campaign"
    for name, key in COPIES:
        copy = folder / name  # the files as run: the re-reduction reads them
        if meta.get(key) and not copy.is_file():
            problems.append(f"{name} (the file the {run} was run with) is missing")
        elif meta.get(key) and checksums and file_sha256(copy) != meta[key]:
            problems.append(f"{name} differs from the file the {run} was run with")
    steps = {s.id: s for s in journal.steps()}
    recorded = journal.raw_checksums()
    in_flight = [s.id for s in steps.values() if s.state in ("commanded", "settled")]
    for sid, (name, sha) in sorted(recorded.items()):
        state = steps[sid].state
        if state not in ("acquired", "reduced"):
            continue
        path = folder / name
        if not path.is_file():
            problems.append(f"step {sid} is {state} but its raw file {name} is missing")
        elif checksums and sha and file_sha256(path) != sha:
            problems.append(f"raw file {name} differs from the one the journal recorded")
    for sid, path in sorted(raw_files(folder).items()):
        rel = f"raw/{path.name}"
        step = steps.get(sid)
        if step is None:
            problems.append(f"raw file {rel} belongs to no step of the journal")
        elif step.state in ("pending", "skipped") or (
            step.state in ("commanded", "settled") and sid not in in_flight[:1]
        ):
            problems.append(
                f"raw file {rel} exists but the journal says step {sid} is {step.state}"
            )
        elif step.state in ("acquired", "reduced") and recorded.get(sid, (None,))[0] != rel:
            problems.append(f"raw file {rel} is not the file the journal recorded for step {sid}")
    if len(in_flight) > 1:
        problems.append(f"steps {in_flight} are all in flight (one process at a time takes one)")
    reduced = {s.id for s in steps.values() if s.kind == "data" and s.state == "reduced"}
    if points is None:
        try:
            points = stored_points(folder)
        except BadInput:  # derived from the journal and raw/: a resume rebuilds it
            points = (0, None)
    n, point_steps = points
    if point_steps is not None:
        unknown = sorted(set(point_steps) - reduced)
        if unknown:
            problems.append(
                f"points.nc holds points of steps {unknown[:5]} that the journal has not reduced"
            )
    elif n > len(reduced):
        problems.append(f"points.nc holds {n} points but the journal only {len(reduced)}")
    return problems


def set_aside_unreadable_points(folder: Path) -> str | None:
    """Rename an unreadable ``points.nc`` to ``points.unreadable-<UTC time>.nc`` beside it
    (never deleted: it is the user's file, if a derived one) so that the run rebuilds it
    from the journal and the raw files; what was done, None when the table was readable or
    absent. Call with the folder locked and the journal verified."""
    path = folder / "points.nc"
    try:
        stored_points(folder)
        return None
    except BadInput as exc:
        why = str(exc)
    stamp = time.strftime("%Y%m%dT%H%M%SZ", time.gmtime())
    aside = folder / f"points.unreadable-{stamp}.nc"
    k = 1
    while aside.exists():
        k += 1
        aside = folder / f"points.unreadable-{stamp}-{k}.nc"
    os.replace(path, aside)
    fsync_folder(folder)
    return f"{why}: kept as {aside.name}, points.nc rebuilt from the journal and raw/"


def require_consistent(
    folder: Path, journal: Journal, refuse: str, *, what: str = "--resume"
) -> None:
    """Refuse to use ``folder`` when its journal and files disagree (:func:`verify_folder`,
    checksums included): BadInput, one line starting ``what`` (the command or option
    refused: a resume, a re-reduction) with the first disagreement (naming its file), how
    many more, then ``refuse`` (what the refusal protects)."""
    problems = verify_folder(folder, journal)
    if problems:
        more = f" (and {len(problems) - 1} more)" if len(problems) > 1 else ""
        raise BadInput(
            f"{what}: the journal {folder / Journal.FILE} disagrees with the folder:"
            f" {problems[0]}{more}{refuse}"
        )


def folder_report(folder: str | os.PathLike, *, checksums: bool = True) -> dict[str, Any]:
    """The state of a campaign folder: journal integrity, steps by state, agreement of the
    journal with ``raw/`` and ``points.nc``, the lock holder, leftover temporary files.

    ``status``: "complete", "resumable" (consistent, steps left or its last session not
    ended: :func:`session_finished`), "running" (another process
    holds the lock), "not started" (no plan yet, nothing measured) or "inconsistent"
    (``problems`` says why; ``run --resume`` refuses such a folder). ``repairs``: what a
    resume mends (an unreadable points.nc, rebuilt from the journal).
    """
    folder = Path(folder)
    if not folder.exists():
        raise BadInput(f"check: {folder}: no such folder")
    if not folder.is_dir():
        raise BadInput(f"check: {folder}: not a folder (expected a campaign folder)")
    report: dict[str, Any] = {"dir": str(folder), "problems": [], "repairs": []}
    report["locked_by"] = lock_holder(folder)
    report["temporary_files"] = [str(p.relative_to(folder)) for p in partial_writes(folder)]
    jpath = folder / Journal.FILE
    problems = report["problems"]
    if not jpath.exists() and not (folder / "campaign.toml").exists():
        raise BadInput(f"check: {folder}: not a campaign folder (no {Journal.FILE})")
    try:
        journal = Journal(jpath)
    except BadInput as exc:
        problems.append(str(exc))
        measured = measured_data(folder)
        problems.extend(f"the journal is unusable but {m}" for m in measured)
        report.update(status="inconsistent" if measured else "not started")
        report["journal"] = {"ok": False}
        return report
    with journal:
        try:
            points = stored_points(folder)  # read once, for the checks and the count
        except BadInput as exc:  # derived: `run --resume` rebuilds it (the file kept aside)
            points = (0, None)
            report["repairs"].append(f"{exc}: run --resume rebuilds it from the journal")
        meta = journal.meta()
        counts = Counter(s.state for s in journal.steps())
        kinds = Counter(s.kind for s in journal.steps() if s.state == "reduced")
        report["journal"] = {
            "ok": True,
            "schema_version": meta.get("schema_version"),
            "planned": bool(meta.get("planned")),
            "campaign": meta.get("campaign"),
        }
        report["steps"] = {state: counts.get(state, 0) for state in STATES}
        report["reduced"] = dict(kinds)
        if not meta.get("planned"):
            measured = measured_data(folder, points)
            problems.extend(f"the journal holds no plan but {m}" for m in measured)
            report["status"] = "inconsistent" if measured else "not started"
        else:
            problems.extend(verify_folder(folder, journal, checksums=checksums, points=points))
            left = sum(n for state, n in counts.items() if state not in ("reduced", "skipped"))
            done = not left and session_finished(journal)
            report["status"] = "inconsistent" if problems else ("complete" if done else "resumable")
    if report["locked_by"] and report["status"] != "inconsistent":
        report["status"] = "running"
    report["points"] = points[0]
    return report


#: The event the runner records last when a campaign session ends as it should.
SESSION_ENDED = "campaign session ended"


def session_finished(journal: Journal) -> bool:
    """False when the journal's last session did not end (a stop signal, a fault, a kill
    after its last step, before its last writes and its augment decision: the resume
    finishes it); True when it ended, or when the journal records no sessions (a
    calibration's)."""
    last = [e for e in journal.events() if e["kind"] in ("session", "stop", "fault")]
    if not any(e["kind"] == "session" for e in last):
        return True
    return last[-1]["kind"] == "session" and last[-1]["message"].startswith(SESSION_ENDED)


def partial_writes(folder: Path) -> list[Path]:
    """Temporary files of atomic writes that a kill interrupted, in the folder and ``raw/``
    (:func:`tunnelsid.outputs.temporary_files`: the names every writer's temporary files
    carry; never the real files)."""
    return [*temporary_files(folder), *temporary_files(folder / "raw")]


def remove_partial_writes(folder: Path) -> None:
    """Remove :func:`partial_writes` (call with the folder locked: no writer is live): each
    folder is listed once, then every temporary file it held is removed, or restored when
    it is the old copy of a file a killed replacement had not put back."""
    for where in (folder, folder / "raw"):
        remove_temporary_files(where, live_too=True)


def remove_if_only_lock(out: Path) -> None:
    """Remove a folder that holds nothing but its lock file (a run that never started)."""
    try:
        if {p.name for p in out.iterdir()} <= {LOCK_FILE}:
            (out / LOCK_FILE).unlink(missing_ok=True)
            out.rmdir()
    except OSError:
        pass


def only_creation_files(out: Path) -> bool:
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
