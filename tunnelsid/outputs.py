"""Output paths that never destroy inputs.

Every writer names the kind of thing it writes (``netcdf``, ``json``, ``csv``, ``html``,
``xml``, ``zarr``) and :func:`check_output` refuses to replace anything that is not that
kind's earlier output: a file must carry the format's own signature (the HDF5/netCDF magic
bytes, a JSON object, a CSV table's header and rows, an HTML or XML start), a folder
tunnelsid's marker file (:data:`MARKER`) or the zarr signature (``.zgroup``,
``zarr.json``). ``force=True`` (the commands' ``--force``) overrides that; a directory where
a file is to be written is refused always. :func:`child_path` keeps names given by options
(an aircraft name) under the output folder.

:class:`atomic_dir` replaces a folder with no instant at which neither the old nor the new one
exists: the new folder is built beside it and swapped in with ``renameat2(RENAME_EXCHANGE)``
(Linux); elsewhere the old one is renamed aside first and a run that was killed in between
is repaired by the next one (the old folder renamed back). Temporary names carry the writer's
pid (``.NAME.tmp-PID-*``, ``.NAME.old-PID``), so the next write removes the leftovers of a
killed writer and never those of a live one.
"""

from __future__ import annotations

import ctypes
import os
import re
import shutil
import tempfile
from pathlib import Path

from .errors import BadInput

#: Marker file in every folder tunnelsid writes as a whole (zarr stores, demo folders).
MARKER = ".tunnelsid-output"
#: File kinds and how to say them in a message.
KINDS = {
    "netcdf": "netCDF file",
    "json": "JSON file",
    "csv": "CSV file",
    "html": "HTML file",
    "xml": "XML file",
    "zarr": "zarr store",
    "folder": "tunnelsid output folder",
}
#: The journal of a campaign or calibration folder (``campaign.journal.Journal.FILE``): a
#: folder that holds one holds measured data and is never an output's place.
JOURNAL = "journal.sqlite"
_NAME_RE = re.compile(r"^[A-Za-z0-9_][A-Za-z0-9_.-]*$")
_HEAD = 4096


def _head(path: Path) -> bytes:
    with open(path, "rb") as fh:
        return fh.read(_HEAD)


def has_signature(path: Path, kind: str) -> bool:
    """True when ``path`` looks like a ``kind`` file or folder tunnelsid could have written."""
    if kind in ("zarr", "folder"):
        if not path.is_dir():
            return False
        if (path / MARKER).exists():
            return True
        zarr = any((path / n).exists() for n in (".zgroup", "zarr.json", ".zmetadata"))
        return kind == "zarr" and zarr
    if not path.is_file():
        return False
    try:
        head = _head(path)
    except OSError:
        return False
    if not head:
        return True  # an empty file holds nothing to lose
    if kind == "netcdf":
        return head.startswith((b"\x89HDF\r\n\x1a\n", b"CDF\x01", b"CDF\x02", b"CDF\x05"))
    if b"\x00" in head:
        return False
    try:
        text = head.decode("utf-8", errors="strict").lstrip("\ufeff \t\r\n")
    except UnicodeDecodeError:
        # a multi-byte character cut at the end of the block is still text
        text = head[:-4].decode("utf-8", errors="replace").lstrip("\ufeff \t\r\n")
    if kind == "json":
        return text.startswith("{")
    if kind == "html":
        return text.lower().startswith(("<!doctype html", "<html"))
    if kind == "xml":
        return text.startswith("<")
    if kind == "csv":
        return _csv_table(text, complete=len(head) < _HEAD)
    return False


def _csv_table(text: str, *, complete: bool) -> bool:
    """True when ``text`` (the start of a file; ``complete``: all of it) reads as the CSV
    table :func:`tunnelsid.data.load` takes and tunnelsid writes: a header of two or more
    distinct, non-empty, comma-separated column names, then rows of as many fields (blank
    lines passed over). Of a longer file only the complete lines of its start count; white
    space alone holds nothing to lose."""
    import csv
    import io

    if not complete and "\n" in text:
        text = text[: text.rindex("\n") + 1]  # the last line is cut: not judged
    try:
        rows = [r for r in csv.reader(io.StringIO(text)) if r]
    except csv.Error:
        return False
    if not rows:
        return True
    names = [n.strip() for n in rows[0]]
    if len(names) < 2 or not all(names) or len(set(names)) < len(names):
        return False
    return all(len(r) == len(names) for r in rows[1:])


def check_output(
    path: str | os.PathLike,
    kind: str,
    *,
    force: bool = False,
    what: str = "-o",
    owns_journal: bool = False,
) -> Path:
    """``path`` if a ``kind`` may be written there, else :class:`BadInput` (exit 2).

    Refused: a directory where a file goes; a file where a folder goes; an existing file or
    folder that is not the kind's earlier output (unless ``force``); a parent that is a file;
    a path inside a campaign or calibration folder (:func:`measured_folder`), or a file,
    store or folder in its place (unless ``force``: what is there is the run's, never an
    output). ``owns_journal``: the writer is the command whose journal such a folder holds
    (``calibrate --out``: it checks the folder by its journal itself), so the folder itself
    is not refused here; no other writer, an :class:`atomic_dir` least of all, gets it.
    """
    if kind not in KINDS:
        raise ValueError(f"output kind {kind!r}, expected one of {', '.join(KINDS)}")
    p = Path(path)
    desc = KINDS[kind]
    folder_kind = kind in ("zarr", "folder")
    for parent in p.parents:
        if parent.exists():
            if not parent.is_dir():
                raise BadInput(f"{what} {str(path)!r}: {parent} is a file, not a folder")
            break
    owner = None if force else measured_folder(p)
    if owner == p.resolve() and kind == "folder" and owns_journal:
        owner = None  # the command's own journalled folder: written into, never over
    if owner is not None:  # a file there is the run's, never another command's earlier output
        where = "is" if owner == p.resolve() else "lies in"
        raise BadInput(
            f"{what} {str(path)!r}: {where} the campaign folder {owner} (its journal and raw"
            " samples are measured data: only the run that owns it writes there); write it"
            " elsewhere (--force to override)"
        )
    if not p.exists() and not p.is_symlink():
        return p
    if not folder_kind and p.is_dir():
        raise BadInput(f"{what} {str(path)!r}: is a directory; give the {desc} name to write")
    if folder_kind and not p.is_dir():
        if force:
            return p
        raise BadInput(
            f"{what} {str(path)!r}: exists and is a file, not a {desc};"
            " refusing to replace it (--force to override)"
        )
    if force or has_signature(p, kind) or (folder_kind and not any(p.iterdir())):
        return p
    why = f"no {MARKER} marker" if folder_kind else "not its format"
    raise BadInput(
        f"{what} {str(path)!r}: exists and is not a {desc} written by tunnelsid ({why});"
        " refusing to replace it (--force to override)"
    )


def measured_folder(path: str | os.PathLike) -> Path | None:
    """The campaign or calibration folder (one holding a :data:`JOURNAL`) that ``path`` is
    or lies in, None when there is none."""
    p = Path(path).resolve()
    for folder in (p, *p.parents):
        if (folder / JOURNAL).is_file():
            return folder
    return None


def child_path(root: str | os.PathLike, name: str, what: str) -> Path:
    """``root/name`` for a plain name given by an option: no separators, no ``..``, so the
    result stays under ``root`` (BadInput quoting the name otherwise)."""
    if not isinstance(name, str) or not _NAME_RE.match(name) or name in (".", ".."):
        raise BadInput(f"{what} {name!r}: expected a plain name (letters, digits, _ . -), no path")
    base = Path(root).resolve()
    out = (base / name).resolve()
    if out.parent != base:
        raise BadInput(f"{what} {name!r}: would write outside {root}")
    return Path(root) / name


# --------------------------------------------------------------------------- temp files


def _pid_alive(pid: int) -> bool:
    if pid == os.getpid():
        return True
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


#: A temporary name (:func:`temp_prefix`'s ``.NAME.tmp-PID-*``, or ``.NAME.old-PID``).
_TEMP_RE = re.compile(r"^\.(?P<name>.+)\.(?P<kind>tmp|old)-(?P<pid>\d+)(?:-|$)")


def temp_prefix(path: Path) -> str:
    """Prefix of the temporary names of this process's writes of ``path``."""
    return f".{path.name}.tmp-{os.getpid()}-"


def temp_target(path: str | os.PathLike) -> Path | None:
    """The path a temporary file or folder stands for (``.NAME.tmp-PID-*`` and
    ``.NAME.old-PID`` beside ``NAME``), None for any other name."""
    p = Path(path)
    m = _TEMP_RE.match(p.name)
    return p.with_name(m["name"]) if m else None


def temporary_files(folder: str | os.PathLike) -> list[Path]:
    """The temporary files and folders of writes in ``folder`` (any writer's), sorted."""
    folder = Path(folder)
    if not folder.is_dir():
        return []
    return sorted(p for p in folder.iterdir() if temp_target(p) is not None)


def remove_stale_temps(path: str | os.PathLike, *, live_too: bool = False) -> None:
    """Remove the temporary files and folders that writers of ``path`` killed before they
    finished left beside it (``.NAME.tmp-PID-*``); restore ``.NAME.old-PID`` when ``path``
    itself is gone (a replacement killed between its two renames). ``live_too``: also those
    of writers still running (for a caller that holds the folder's lock, so none is)."""
    path = Path(path)
    for p in temporary_files(path.parent):
        if _TEMP_RE.match(p.name)["name"] == path.name:
            _remove_temp(p, live_too)


def remove_temporary_files(folder: str | os.PathLike, *, live_too: bool = False) -> None:
    """:func:`remove_stale_temps` for every path of ``folder`` at once: the folder is listed
    once, whatever the number of temporary files in it."""
    for p in temporary_files(folder):
        _remove_temp(p, live_too)


def _remove_temp(p: Path, live_too: bool) -> None:
    """Remove one temporary file or folder (restore a ``.NAME.old-PID`` whose ``NAME`` is
    gone), unless its writer is alive and not ``live_too``."""
    m = _TEMP_RE.match(p.name)
    if not live_too and _pid_alive(int(m["pid"])):
        return
    path = p.with_name(m["name"])
    if m["kind"] == "old" and not path.exists():
        os.replace(p, path)  # the old output comes back: the replacement never happened
    elif p.is_dir() and not p.is_symlink():
        shutil.rmtree(p, ignore_errors=True)
    else:
        p.unlink(missing_ok=True)


# --------------------------------------------------------------------------- folders

_RENAME_EXCHANGE = 2
_AT_FDCWD = -100


def _exchange(a: Path, b: Path) -> bool:
    """Swap two paths atomically (Linux renameat2 RENAME_EXCHANGE); False if unsupported."""
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        fn = libc.renameat2
    except (OSError, AttributeError):
        return False
    fn.argtypes = [ctypes.c_int, ctypes.c_char_p, ctypes.c_int, ctypes.c_char_p, ctypes.c_uint]
    rc = fn(_AT_FDCWD, os.fsencode(a), _AT_FDCWD, os.fsencode(b), _RENAME_EXCHANGE)
    if rc == 0:
        return True
    err = ctypes.get_errno()
    if err in (22, 38, 95):  # EINVAL, ENOSYS, EOPNOTSUPP: the filesystem cannot exchange
        return False
    raise OSError(err, os.strerror(err), str(b))


def share_permissions(path: Path) -> None:
    """Give a temporary folder the umask's usual permissions (mkdtemp makes it owner-only)."""
    from .data import current_umask

    os.chmod(path, (0o777 if Path(path).is_dir() else 0o666) & ~current_umask())


class atomic_dir:
    """Context manager: a temporary folder beside ``path``, swapped onto it on success.

    ``kind`` and ``force`` as for :func:`check_output` (checked before anything is written);
    the new folder carries :data:`MARKER`. On error the temporary folder is removed and
    ``path`` is untouched; on success there is no instant without either folder.
    """

    def __init__(self, path: str | os.PathLike, *, kind: str = "folder", force: bool = False):
        self.path = Path(path)
        self.kind, self.force = kind, force

    def __enter__(self) -> Path:
        remove_stale_temps(self.path)
        check_output(self.path, self.kind, force=self.force)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.tmp = Path(tempfile.mkdtemp(prefix=temp_prefix(self.path), dir=self.path.parent))
        return self.tmp

    def __exit__(self, exc_type, exc, tb) -> bool:
        if exc_type is not None:
            shutil.rmtree(self.tmp, ignore_errors=True)
            return False
        (self.tmp / MARKER).write_text("tunnelsid\n", encoding="utf-8")
        share_permissions(self.tmp)
        if self.path.exists() and _exchange(self.tmp, self.path):
            old = self.tmp  # now holds the old folder
        else:
            old = None
            if self.path.exists():
                old = self.path.with_name(f".{self.path.name}.old-{os.getpid()}")
                os.replace(self.path, old)
            os.replace(self.tmp, self.path)
        if old is not None:
            if old.is_dir() and not old.is_symlink():
                shutil.rmtree(old, ignore_errors=True)
            else:
                old.unlink(missing_ok=True)
        return False
