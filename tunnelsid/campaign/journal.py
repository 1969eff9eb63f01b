"""The campaign journal: SQLite in WAL mode, ``synchronous=FULL``, one transaction per change.

Every step of the campaign (a wind-off zero, a tare point, a data point) is a row of
``steps`` that moves pending -> commanded -> settled -> acquired -> reduced (or ``skipped``
when a stop rule ends the campaign early). A SIGKILL at any instant leaves the last committed
state: a step found ``acquired`` has its raw samples on disk and is only reduced again; a
step found ``commanded`` or ``settled`` is taken again; a ``reduced`` step is never touched.
"""

from __future__ import annotations

import json
import sqlite3
import time
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from ..errors import BadInput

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


def _step(row: tuple) -> Step:
    values = list(row)
    values[9] = json.loads(values[9])
    values[15] = json.loads(values[15]) if values[15] else None
    return Step(*values)


class Journal:
    """The journal of one campaign folder (``DIR/journal.sqlite``)."""

    FILE = "journal.sqlite"

    def __init__(self, path: str | Path, *, create: bool = False) -> None:
        self.path = Path(path)
        if not create and not self.path.exists():
            raise BadInput(f"{self.path}: no campaign journal here")
        # isolation_level=None: we open every transaction explicitly (BEGIN IMMEDIATE)
        self.db = sqlite3.connect(self.path, isolation_level=None, timeout=30.0)
        self.db.execute("PRAGMA journal_mode=WAL")
        self.db.execute("PRAGMA synchronous=FULL")
        # idempotent: a journal killed between its creation and its schema gets the schema
        self.db.executescript(_SCHEMA)

    def close(self) -> None:
        self.db.close()

    def __enter__(self) -> Journal:
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()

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
        return read_meta(self.db)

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
        return read_steps(self.db, where, params, last=last, limit=limit)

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

    def acquired(self, step_id: int, raw: str) -> None:
        self._tx(
            [
                (
                    "UPDATE steps SET state='acquired', acquisitions=acquisitions+1, raw=?,"
                    " t_acquired=? WHERE id=? AND state='settled'",
                    (raw, time.time(), step_id),
                )
            ]
        )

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
        return read_events(self.db)


# -- reading, also on a read-only connection (the live page) ---------------------------------


def open_read_only(path: str | Path) -> sqlite3.Connection:
    """A read-only connection to a journal (``mode=ro``: it can never write)."""
    return sqlite3.connect(f"file:{Path(path)}?mode=ro", uri=True, check_same_thread=False)


def read_meta(db: sqlite3.Connection) -> dict[str, Any]:
    return {k: json.loads(v) for k, v in db.execute("SELECT key, value FROM meta")}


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
                "detail": json.loads(detail) if detail else None,
            }
        )
    return out
