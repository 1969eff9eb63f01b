"""The campaign journal: SQLite in WAL mode, ``synchronous=FULL``, one transaction per change.

Every step of the campaign (a wind-off zero, a tare point, a data point) is a row of
``steps`` that moves pending -> commanded -> settled -> acquired -> reduced (or ``skipped``
when a stop rule ends the campaign early). A SIGKILL at any instant leaves the last committed
state: a step found ``acquired`` has its raw samples on disk and is only reduced again; a
step found ``commanded`` or ``settled`` is taken again; a ``reduced`` step is never touched.

The journal checks itself when opened: an empty (0-byte) file, a file that is not SQLite,
a failed ``PRAGMA quick_check`` or a schema newer than this code is a :class:`BadInput`
naming the file. ``meta.schema_version`` records the schema (:data:`SCHEMA_VERSION`; bump
it with every change of the tables, and add the migration to ``_MIGRATIONS``). Every raw
file's SHA-256 is recorded with the step that wrote it (``steps.raw_sha256``), so a resume
can verify the samples it trusts (:mod:`tunnelsid.campaign.folder`).
"""

from __future__ import annotations

import hashlib
import json
import sqlite3
import time
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from ..errors import BadInput
from ..outputs import JOURNAL

#: Version of the tables below, recorded as ``meta.schema_version``: 1 the first journals
#: (no version row), 2 adds ``steps.raw_sha256``.
SCHEMA_VERSION = 2
STATES = ("pending", "commanded", "settled", "acquired", "reduced", "skipped")
DONE = ("reduced", "skipped")

_SCHEMA = """
CREATE TABLE IF NOT EXISTS meta (key TEXT PRIMARY KEY, value TEXT NOT NULL);
CREATE TABLE IF NOT EXISTS steps (
    id INTEGER PRIMARY KEY,
    kind TEXT NOT NULL CHECK (kind IN ('zero', 'tare', 'data')),
    origin TEXT NOT NULL,
    tare_group INTEGER,
    point INTEGER,
    run_order INTEGER,
    block INTEGER,
    replicate INTEGER,
    check_standard INTEGER,
    setpoints TEXT NOT NULL,
    state TEXT NOT NULL DEFAULT 'pending',
    attempts INTEGER NOT NULL DEFAULT 0,
    acquisitions INTEGER NOT NULL DEFAULT 0,
    sweep INTEGER,
    raw TEXT,
    raw_sha256 TEXT,
    reduced TEXT,
    t_commanded REAL,
    t_settled REAL,
    t_acquired REAL,
    t_reduced REAL
);
CREATE TABLE IF NOT EXISTS events (
    id INTEGER PRIMARY KEY,
    t REAL NOT NULL,
    step INTEGER,
    kind TEXT NOT NULL,
    message TEXT NOT NULL,
    detail TEXT
);
"""


@dataclass(frozen=True)
class Step:
    """One row of the journal's ``steps`` table."""

    id: int
    kind: str
    origin: str
    tare_group: int | None
    point: int | None
    run_order: int | None
    block: int | None
    replicate: int | None
    check_standard: int | None
    setpoints: dict[str, float]
    state: str
    attempts: int
    acquisitions: int
    sweep: int | None
    raw: str | None
    reduced: dict[str, Any] | None

    @property
    def done(self) -> bool:
        return self.state in DONE


_COLUMNS = (
    "id, kind, origin, tare_group, point, run_order, block, replicate, check_standard, "
    "setpoints, state, attempts, acquisitions, sweep, raw, reduced"
)


#: schema version -> statements that bring a journal of the version before it up to it
_MIGRATIONS: dict[int, tuple[str, ...]] = {
    2: ("ALTER TABLE steps ADD COLUMN raw_sha256 TEXT",),
}


def file_sha256(path: str | Path) -> str:
    """SHA-256 (hex) of a file's bytes, read in 1 MiB blocks."""
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def _json(text: str, where: str) -> Any:
    """A JSON value of the journal; BadInput naming ``where`` when it is not JSON (a journal
    edited by hand, or cut short so that SQLite's own check still passes)."""
    try:
        return json.loads(text)
    except (TypeError, ValueError) as exc:
        raise BadInput(f"{where} is not valid JSON ({exc}): the journal is damaged") from None


def _step(row: tuple) -> Step:
    values = list(row)
    values[9] = _json(values[9], f"step {values[0]} setpoints")
    values[15] = _json(values[15], f"step {values[0]} reduced row") if values[15] else None
    return Step(*values)


class Journal:
    """The journal of one campaign folder (``DIR/journal.sqlite``)."""

    FILE = JOURNAL

    def __init__(self, path: str | Path, *, create: bool = False) -> None:
        self.path = Path(path)
        if not create:
            check_journal_file(self.path)
        # isolation_level=None: we open every transaction explicitly (BEGIN IMMEDIATE)
        self.db = sqlite3.connect(self.path, isolation_level=None, timeout=30.0)
        try:
            self._open(create)
        except sqlite3.DatabaseError as exc:
            self.db.close()
            raise BadInput(f"journal {self.path}: unreadable ({exc})") from None
        except BaseException:
            self.db.close()
            raise

    def _open(self, create: bool) -> None:
        self.db.execute("PRAGMA journal_mode=WAL")
        self.db.execute("PRAGMA synchronous=FULL")
        if not create:
            problem = integrity_problem(self.db)
            if problem:
                raise BadInput(f"journal {self.path}: {problem}")
        # idempotent: a journal killed between its creation and its schema gets the schema
        self.db.executescript(_SCHEMA)
        self._migrate()

    def _migrate(self) -> None:
        """Bring an older journal's tables to :data:`SCHEMA_VERSION`; refuse a newer one."""
        row = self.db.execute("SELECT value FROM meta WHERE key='schema_version'").fetchone()
        columns = {r[1] for r in self.db.execute("PRAGMA table_info(steps)")}
        if row is None:
            version = 2 if "raw_sha256" in columns else 1
        else:
            version = _json(row[0], f"journal {self.path}: meta schema_version")
            if not _is(version, META_TYPES["schema_version"]):
                raise BadInput(
                    f"journal {self.path}: meta schema_version = {row[0][:80]}: expected"
                    f" {_KIND_WORDS['count']} (the journal was edited by hand?)"
                )
        if version > SCHEMA_VERSION:
            raise BadInput(
                f"journal {self.path}: schema version {version} is newer than this tunnelsid"
                f" understands ({SCHEMA_VERSION}); use the version that wrote it"
            )
        statements = [
            (sql, ())
            for v in range(version + 1, SCHEMA_VERSION + 1)
            for sql in _MIGRATIONS.get(v, ())
        ]
        if statements or row is None:
            statements.append(
                (
                    "INSERT OR REPLACE INTO meta (key, value) VALUES ('schema_version', ?)",
                    (json.dumps(SCHEMA_VERSION),),
                )
            )
            self._tx(statements)

    def close(self) -> None:
        """Close the journal, checkpointing the WAL into the main file first (so the file
        alone holds every transaction while no run is open)."""
        try:
            self.db.execute("PRAGMA wal_checkpoint(TRUNCATE)")
        except sqlite3.Error:
            pass  # a busy or read-only folder: the WAL still holds the transactions
        self.db.close()

    def __enter__(self) -> Journal:
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()

    def _read(self, reader: Any, *args: Any, **kwargs: Any) -> Any:
        """``reader(self.db, ...)``, a damaged value's BadInput naming this journal."""
        try:
            return reader(self.db, *args, **kwargs)
        except BadInput as exc:
            raise BadInput(f"journal {self.path}: {exc}") from None

    # -- transactions -------------------------------------------------------------------
    def _tx(self, statements: Iterable[tuple[str, tuple]]) -> None:
        """Run statements in one transaction: all of them land, or none."""
        cur = self.db.cursor()
        cur.execute("BEGIN IMMEDIATE")
        try:
            for sql, params in statements:
                cur.execute(sql, params)
        except BaseException:
            cur.execute("ROLLBACK")
            raise
        cur.execute("COMMIT")

    # -- meta ---------------------------------------------------------------------------
    def set_meta(self, items: Mapping[str, Any]) -> None:
        self._tx(
            ("INSERT OR REPLACE INTO meta (key, value) VALUES (?, ?)", (k, json.dumps(v)))
            for k, v in items.items()
        )

    def meta(self) -> dict[str, Any]:
        return self._read(read_meta)

    # -- steps --------------------------------------------------------------------------
    def add_steps(self, steps: Iterable[Mapping[str, Any]], meta: Mapping[str, Any] | None = None):
        """Append planned steps (and optionally meta) in one transaction."""
        start = self.db.execute("SELECT COALESCE(MAX(id), -1) + 1 FROM steps").fetchone()[0]
        statements = []
        for i, s in enumerate(steps):
            statements.append(
                (
                    "INSERT INTO steps (id, kind, origin, tare_group, point, run_order, block,"
                    " replicate, check_standard, setpoints) VALUES (?,?,?,?,?,?,?,?,?,?)",
                    (
                        start + i,
                        s["kind"],
                        s.get("origin", "design"),
                        s.get("tare_group"),
                        s.get("point"),
                        s.get("run_order"),
                        s.get("block"),
                        s.get("replicate"),
                        s.get("check_standard"),
                        json.dumps({k: float(v) for k, v in s["setpoints"].items()}),
                    ),
                )
            )
        for k, v in (meta or {}).items():
            statements.append(
                ("INSERT OR REPLACE INTO meta (key, value) VALUES (?, ?)", (k, json.dumps(v)))
            )
        self._tx(statements)

    def steps(
        self, where: str = "", params: tuple = (), *, last: bool = False, limit: int | None = None
    ) -> list[Step]:
        """Steps matching ``where`` (an SQL condition on the columns) in step order
        (``last``: newest first), at most ``limit``."""
        return self._read(read_steps, where, params, last=last, limit=limit)

    def step(self, step_id: int) -> Step:
        return self.steps("WHERE id = ?", (step_id,))[0]

    def next_step(self) -> Step | None:
        rows = self.steps("WHERE state NOT IN ('reduced', 'skipped')", limit=1)
        return rows[0] if rows else None

    def commanded(self, step_id: int, sweep: int) -> None:
        self._tx(
            [
                (
                    "UPDATE steps SET state='commanded', attempts=attempts+1, sweep=?,"
                    " t_commanded=? WHERE id=?",
                    (int(sweep), time.time(), step_id),
                )
            ]
        )

    def settled(self, step_id: int) -> None:
        self._tx(
            [("UPDATE steps SET state='settled', t_settled=? WHERE id=?", (time.time(), step_id))]
        )

    def acquired(self, step_id: int, raw: str, sha256: str | None = None) -> None:
        """The step's samples are on disk in ``raw`` (relative path) with this SHA-256."""
        self._tx(
            [
                (
                    "UPDATE steps SET state='acquired', acquisitions=acquisitions+1, raw=?,"
                    " raw_sha256=?, t_acquired=? WHERE id=? AND state='settled'",
                    (raw, sha256, time.time(), step_id),
                )
            ]
        )

    def raw_checksums(self) -> dict[int, tuple[str | None, str | None]]:
        """step id -> (raw file, its SHA-256) for every step with samples recorded."""
        rows = self.db.execute("SELECT id, raw, raw_sha256 FROM steps WHERE raw IS NOT NULL")
        return {int(i): (raw, sha) for i, raw, sha in rows}

    def reduced(self, step_id: int, row: Mapping[str, Any]) -> None:
        self._tx(
            [
                (
                    "UPDATE steps SET state='reduced', reduced=?, t_reduced=? WHERE id=?",
                    (json.dumps(row, allow_nan=True), time.time(), step_id),
                )
            ]
        )

    def skip(self, step_ids: Iterable[int], reason: str) -> None:
        ids = list(step_ids)
        statements = [("UPDATE steps SET state='skipped' WHERE id=?", (i,)) for i in ids]
        statements.append(
            (
                "INSERT INTO events (t, step, kind, message, detail) VALUES (?,?,?,?,?)",
                (time.time(), None, "stop", f"{len(ids)} steps skipped: {reason}", None),
            )
        )
        self._tx(statements)

    # -- events -------------------------------------------------------------------------
    def event(self, kind: str, message: str, step: int | None = None, detail: Any = None) -> dict:
        t = time.time()
        self._tx(
            [
                (
                    "INSERT INTO events (t, step, kind, message, detail) VALUES (?,?,?,?,?)",
                    (t, step, kind, message, None if detail is None else json.dumps(detail)),
                )
            ]
        )
        return {"t": t, "step": step, "kind": kind, "message": message, "detail": detail}

    def events(self) -> list[dict[str, Any]]:
        return self._read(read_events)


# -- reading, also on a read-only connection (the live page) ---------------------------------


def open_read_only(path: str | Path) -> sqlite3.Connection:
    """A read-only connection to a journal (``mode=ro``: it can never write)."""
    return sqlite3.connect(f"file:{Path(path)}?mode=ro", uri=True, check_same_thread=False)


def read_meta(db: sqlite3.Connection) -> dict[str, Any]:
    """The journal's meta, every value of a known key checked (:data:`META_TYPES`)."""
    meta = {k: _json(v, f"meta {k}") for k, v in db.execute("SELECT key, value FROM meta")}
    for key, value in meta.items():
        kind = META_TYPES.get(key)
        if kind is not None and not _is(value, kind):
            raise BadInput(
                f"meta {key} = {json.dumps(value)[:80]}: expected {_KIND_WORDS[kind]}"
                " (the journal was edited by hand?)"
            )
    return meta


def _is_number(v: Any) -> bool:
    return isinstance(v, int | float) and not isinstance(v, bool)


def _is(value: Any, kind: str) -> bool:
    """True when a meta ``value`` is of ``kind`` (a name of :data:`_KIND_WORDS`)."""
    if kind == "text":
        return isinstance(value, str)
    if kind == "flag":
        return isinstance(value, bool)
    if kind == "count":
        return isinstance(value, int) and not isinstance(value, bool) and value >= 0
    if kind == "number":
        return _is_number(value)
    if kind == "table":
        return isinstance(value, dict)
    if kind == "table or null":
        return value is None or isinstance(value, dict)
    if kind == "list":
        return isinstance(value, list)
    if kind == "names":
        return isinstance(value, list) and all(isinstance(v, str) for v in value)
    if kind == "units":
        return isinstance(value, dict) and all(
            v is None or isinstance(v, str) for v in value.values()
        )
    if kind == "ranges":
        return isinstance(value, dict) and all(
            isinstance(r, list) and len(r) == 2 and all(_is_number(x) for x in r)
            for r in value.values()
        )
    if kind == "rows":
        return isinstance(value, list) and all(
            isinstance(r, list) and all(_is_number(x) for x in r) for r in value
        )
    raise ValueError(kind)


_KIND_WORDS = {
    "text": "a string",
    "flag": "true or false",
    "count": "a whole number >= 0",
    "number": "a number",
    "table": "a JSON object",
    "table or null": "a JSON object or null",
    "list": "a list",
    "names": "a list of names",
    "units": "an object of channel -> unit text (or null)",
    "ranges": "an object of factor -> [low, high]",
    "rows": "a list of rows of numbers",
}

#: The type of every meta value the runner, the calibration and the readers use (other
#: keys pass untouched): a journal edited by hand is refused naming the key and the value.
META_TYPES = {
    "schema_version": "count",
    "planned": "flag",
    "kind": "text",
    "name": "text",
    "campaign": "text",
    "campaign_sha256": "text",
    "campaign_source": "text",
    "rig_source": "text",
    "rig_sha256": "text",
    "schedule_sha256": "text",
    "design_source": "text",
    "software": "text",
    "factors": "names",
    "ranges": "ranges",
    "candidates": "rows",
    "terms": "names",
    "n_design": "count",
    "confirmation": "table",
    "design_figures": "table",
    "occupancy_predicted": "table",
    "occupancy": "table",
    "augment_rounds": "count",
    "tare_groups": "count",
    "created": "number",
    "units": "units",
    "settle_rule": "table or null",
    "strategy_rounds": "list",
    "strategy_status": "text",
}


def read_steps(
    db: sqlite3.Connection,
    where: str = "",
    params: tuple = (),
    *,
    last: bool = False,
    limit: int | None = None,
) -> list[Step]:
    """Steps matching ``where`` (an SQL condition on the columns) in step order
    (``last``: newest first), at most ``limit``."""
    sql = f"SELECT {_COLUMNS} FROM steps {where} ORDER BY id {'DESC' if last else 'ASC'}"
    if limit is not None:
        sql += f" LIMIT {int(limit)}"
    return [_step(r) for r in db.execute(sql, params)]


def read_events(db: sqlite3.Connection) -> list[dict[str, Any]]:
    out = []
    for t, step, kind, message, detail in db.execute(
        "SELECT t, step, kind, message, detail FROM events ORDER BY id"
    ):
        out.append(
            {
                "t": t,
                "step": step,
                "kind": kind,
                "message": message,
                "detail": _json(detail, "event detail") if detail else None,
            }
        )
    return out


def check_journal_file(path: Path) -> None:
    """BadInput unless ``path`` is a non-empty SQLite file (checked before SQLite opens it,
    which would silently turn an empty or missing file into a new, empty journal)."""
    if not path.exists():
        raise BadInput(f"{path}: no campaign journal here")
    if path.is_dir():
        raise BadInput(f"journal {path}: is a directory, not a journal file")
    size = path.stat().st_size
    if size == 0:
        raise BadInput(f"journal {path}: is empty (0 bytes): the journal was lost")
    with open(path, "rb") as fh:
        head = fh.read(16)
    if head != b"SQLite format 3\x00":
        raise BadInput(f"journal {path}: not an SQLite journal (starts with {head[:8]!r})")


def integrity_problem(db: sqlite3.Connection) -> str | None:
    """Why an open journal cannot be trusted (None when ``PRAGMA quick_check`` is ok)."""
    rows = [r[0] for r in db.execute("PRAGMA quick_check")]
    if rows != ["ok"]:
        return f"fails SQLite quick_check: {'; '.join(map(str, rows[:3]))}"
    return None
