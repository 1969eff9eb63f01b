"""The live campaign page: a read-only view of a campaign folder served on 127.0.0.1.

``start_live_page(out_dir, live=..., port=0)`` starts a standard-library HTTP server in a
daemon thread; the page (``tunnelsid.report.live_page``) draws plotly figures from JSON
snapshots pushed by Server-Sent Events (``/events``; ``/state`` gives one snapshot).

The view only *reads* the folder: the journal through a read-only SQLite connection
(``mode=ro``), ``realtime.json`` (dynamic runs) when it is there. Nothing the page does can
change the campaign, and an error while building a snapshot becomes an ``error`` field of
that snapshot, never an exception in the campaign's thread. A snapshot holds:

- ``progress``: data points reduced ``done`` of ``planned`` (not skipped), ``text``
  ``"N / M points"``; ``current``: the step being taken (or next);
- ``journal``: steps per kind and state, faults and stops, the last events;
- ``responses``: per response the live model (``LiveModel.report``: terms, PSE, rms, and
  its confirmation statistics when the campaign has confirmation points), and every data
  point's residual against the 99 % prediction interval of the live model's terms fitted
  to the (non-confirmation) points *before* it (``suspect`` when it falls outside);
- ``check_standards``: per response the check-standard values in time order, their mean,
  3-sigma limits (sample standard deviation) and the drift (least-squares slope in time,
  per hour, with its t and two-sided p; ``drifting`` when p < 0.01);
- ``variance``: the 95 % confidence half-width of the live model's mean prediction over the
  candidate points of the test region (two factors shown), its maximum, the augmentation
  points already planned and (``next_augment``, for a campaign with D/I augmentation) the
  points its next round would add were the design to end now;
- ``realtime``: the dynamic runs' real-time frequency-domain estimates, when present.
"""

from __future__ import annotations

import json
import math
import os
import sqlite3
import sys
import threading
import time
from collections.abc import Mapping, Sequence
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from .. import data as tsdata
from ..errors import BadInput
from ..validate import json_plain
from .journal import DONE, Journal, Step, open_read_only, read_events, read_meta, read_steps

#: A point whose residual leaves this prediction interval of the live model is suspect.
SUSPECT_LEVEL = 0.99
#: A check-standard drift is reported when its slope's two-sided p-value is below this.
DRIFT_P = 0.01
#: How often (s) the page's event stream looks for a new journal state.
POLL = 0.25
#: Event kinds shown as faults on the page.
FAULT_KINDS = ("fault", "rig-fault", "rig-trip", "rig-safe", "trip")


class CampaignView:
    """Snapshots of a campaign folder, read-only; incremental in the data points."""

    def __init__(
        self,
        folder: str | os.PathLike,
        *,
        responses: Sequence[str] = ("CL", "CD", "Cm"),
        method: str = "terms",
        max_order: int = 3,
        augment: tuple[Any, int, str] | None = None,
    ) -> None:
        self.folder = Path(folder)
        self.responses = list(responses)
        self.method = method
        self.max_order = max_order
        #: (design spec, points per round, criterion) of the campaign's D/I augmentation
        self.augment = augment
        self._preview: tuple[int, list[dict[str, float]]] = (-1, [])
        self._db: sqlite3.Connection | None = None
        self._lock = threading.Lock()
        self._version: Any = None
        self._snapshot: dict[str, Any] = {}
        #: per response: the terms the residual history was computed with, and the history
        self._residuals: dict[str, tuple[tuple[str, ...], list[dict[str, Any]]]] = {}

    # -- reading ------------------------------------------------------------------------
    def _connect(self) -> sqlite3.Connection | None:
        if self._db is None:
            path = self.folder / Journal.FILE
            if not path.exists():
                return None
            self._db = open_read_only(path)
        return self._db

    def _journal_version(self, db: sqlite3.Connection) -> tuple:
        """Changes whenever a transaction of the campaign commits (or a realtime file lands)."""
        row = db.execute(
            "SELECT COUNT(*), SUM(attempts), SUM(acquisitions), MAX(t_commanded), MAX(t_settled),"
            " MAX(t_acquired), MAX(t_reduced), SUM(state = 'skipped'),"
            " (SELECT COUNT(*) FROM events), (SELECT COUNT(*) FROM meta) FROM steps"
        ).fetchone()
        rt = self.folder / "realtime.json"
        return (*row, rt.stat().st_mtime_ns if rt.exists() else None)

    def snapshot(self) -> dict[str, Any]:
        """The current state of the folder (rebuilt only when the journal changed)."""
        with self._lock:
            try:
                db = self._connect()
                if db is None:  # no campaign (yet): dynamic runs only, or nothing
                    rt = _read_realtime(self.folder)
                    return {
                        "status": "running" if rt else "waiting",
                        "folder": str(self.folder),
                        "time": time.time(),
                        "realtime": rt,
                    }
                version = self._journal_version(db)
                if version != self._version:
                    self._snapshot = self._build(db)
                    self._version = version
            except (sqlite3.Error, OSError, ValueError, KeyError, BadInput) as exc:
                self._db = None  # reopen next time (a journal being created, a file replaced)
                return {"status": "error", "error": f"{type(exc).__name__}: {exc}"}
            return self._snapshot

    def close(self) -> None:
        with self._lock:
            if self._db is not None:
                self._db.close()
                self._db = None

    # -- building -----------------------------------------------------------------------
    def _build(self, db: sqlite3.Connection) -> dict[str, Any]:
        meta = read_meta(db)
        steps = read_steps(db)
        events = read_events(db)
        factors = list(meta.get("factors") or [])
        data = [s for s in steps if s.kind == "data"]
        reduced = [s for s in data if s.state == "reduced" and s.reduced is not None]
        snap: dict[str, Any] = {
            "status": "running",
            "campaign": meta.get("campaign"),
            "folder": str(self.folder),
            "time": time.time(),
            "factors": factors,
            "progress": progress(data),
            "current": current_step(steps),
            "journal": journal_state(steps, events),
        }
        rows = [dict(s.reduced, _step=s.id, _origin=s.origin) for s in reduced]
        live = self._live_report(rows, meta, factors)
        snap["live"] = {k: v for k, v in live.items() if k != "models"}
        snap["responses"] = self._responses(rows, live, meta)
        snap["check_standards"] = {
            r: check_standard_chart([s.reduced for s in reduced if s.check_standard], r)
            for r in self.responses
        }
        snap["variance"] = self._variance(rows, live, meta, factors, data)
        snap["realtime"] = _read_realtime(self.folder)
        return json_plain(snap)  # non-finite floats as null: the page reads strict JSON

    def _live_report(self, rows, meta, factors) -> dict[str, Any]:
        from ..terms import parse_terms
        from .live import LiveModel

        model = LiveModel(
            self.responses,
            factors,
            parse_terms(meta.get("terms") or ["1"]),
            pd.DataFrame(meta.get("candidates") or [], columns=factors),
            method=self.method,
            max_order=self.max_order,
            ranges=meta.get("ranges") or {},
        )
        for row in rows:
            model.add(row)  # the live model keeps confirmation points out of its fits
        return model.report() if model.rows else {"n_points": 0, "models": {}}

    def _responses(self, rows, live, meta) -> dict[str, Any]:
        from ..terms import parse_terms

        out = {}
        for r in self.responses:
            m = live.get("models", {}).get(r) or {}
            terms = m.get("terms") or meta.get("terms") or ["1"]
            if self._residuals.get(r, ((), []))[0] != tuple(terms):
                self._residuals[r] = (tuple(terms), [])  # new terms: history recomputed
            done = self._residuals[r][1]
            for i in range(len(done), len(rows)):
                done.append(point_residual(rows[:i], rows[i], r, parse_terms(terms)))
            out[r] = {
                "model": m,
                "points": done,
                "n_suspect": sum(1 for p in done if p.get("suspect")),
                "confirmation": m.get("confirmation"),
            }
        return out

    def _variance(self, rows, live, meta, factors, data_steps) -> dict[str, Any]:
        from ..model import fit_terms
        from ..terms import parse_terms

        out: dict[str, Any] = {
            "factors": factors[:2],
            "max": live.get("max_variance"),
            "augment": [
                {"point": s.point, "origin": s.origin, "state": s.state, **s.setpoints}
                for s in data_steps
                if s.origin.startswith("augment")
            ],
        }
        out["next_augment"] = self._next_augment(rows, factors)
        cands = pd.DataFrame(meta.get("candidates") or [], columns=factors)
        response = (live.get("max_variance") or {}).get("response")
        m = (live.get("models") or {}).get(response or "") or {}
        if not response or not m.get("terms") or cands.empty:
            return out
        fitting, _ = tsdata.split_confirmation(pd.DataFrame(rows))
        model = fit_terms(fitting, response, parse_terms(m["terms"]), exclude_nonfinite=True)
        lo, hi = model.interval(cands, 0.95, "confidence")
        out.update(
            response=response,
            points={f: cands[f].tolist() for f in factors[:2]},
            half_width=((hi - lo) / 2).tolist(),
        )
        return out

    def _next_augment(self, rows, factors) -> list[dict[str, float]]:
        """The points the campaign's D/I augmentation would add were the design to end now:
        ``design.augment`` on the points so far (confirmation points aside), as the runner
        calls it; recomputed only when a point arrives."""
        if self.augment is None or not rows:
            return []
        spec, n_new, criterion = self.augment
        if not spec or n_new < 1 or criterion not in ("d", "i"):
            return []
        if self._preview[0] == len(rows):
            return self._preview[1]
        from ..design import augment

        done, _ = tsdata.split_confirmation(pd.DataFrame(rows))
        cols = factors + [f"{f}_set" for f in factors if f"{f}_set" in done] + ["point"]
        try:
            new = augment(done[[c for c in cols if c in done]], spec, n_new, criterion)
        except (BadInput, np.linalg.LinAlgError):
            return []  # too few points for the design's model yet
        points = new[factors].to_dict("records")
        self._preview = (len(rows), points)
        return points


# -- pure pieces of a snapshot ---------------------------------------------------------------


def progress(data_steps: Sequence[Step]) -> dict[str, Any]:
    """``N / M points``: data steps reduced of those planned and not skipped."""
    done = sum(1 for s in data_steps if s.state == "reduced")
    skipped = sum(1 for s in data_steps if s.state == "skipped")
    planned = len(data_steps) - skipped
    return {
        "done": done,
        "planned": planned,
        "skipped": skipped,
        "text": f"{done} / {planned} points",
    }


def current_step(steps: Sequence[Step]) -> dict[str, Any] | None:
    """The step in progress (commanded, settled or acquired), else the next pending one."""
    active = [s for s in steps if s.state in ("commanded", "settled", "acquired")]
    pending = [s for s in steps if s.state == "pending"]
    s = active[0] if active else (pending[0] if pending else None)
    if s is None:
        return None
    return {
        "step": s.id,
        "kind": s.kind,
        "point": s.point,
        "state": s.state,
        "origin": s.origin,
        "setpoints": dict(s.setpoints),
    }


def journal_state(steps: Sequence[Step], events: Sequence[Mapping[str, Any]]) -> dict[str, Any]:
    """Steps per kind and state, faults and stops, sessions and the last events."""
    counts: dict[str, dict[str, int]] = {}
    for s in steps:
        counts.setdefault(s.kind, {}).setdefault(s.state, 0)
        counts[s.kind][s.state] += 1
    kinds = [e for e in events if e["kind"] in FAULT_KINDS]
    return {
        "steps": counts,
        "done": sum(1 for s in steps if s.state in DONE),
        "pending": sum(1 for s in steps if s.state not in DONE),
        "faults": [_event(e) for e in kinds],
        "stops": [_event(e) for e in events if e["kind"] == "stop"],
        "sessions": sum(1 for e in events if e["kind"] == "session" and "started" in e["message"]),
        "events": [_event(e) for e in events[-15:]],
    }


def _event(e: Mapping[str, Any]) -> dict[str, Any]:
    return {"t": e["t"], "step": e["step"], "kind": e["kind"], "message": e["message"]}


def point_residual(
    before: Sequence[Mapping[str, Any]], row: Mapping[str, Any], response: str, terms
) -> dict[str, Any]:
    """A new point against the model on ``terms`` fitted to the points before it: residual
    and the ``SUSPECT_LEVEL`` prediction interval (none while there are too few points)."""
    from ..model import fit_terms

    y = row.get(response)
    out: dict[str, Any] = {
        "step": row.get("_step"),
        "point": row.get("point"),
        "role": _role(row),
        "y": y,
        "predicted": None,
        "lower": None,
        "upper": None,
        "residual": None,
        "suspect": False,
    }
    if y is None or not np.isfinite(y) or len(before) < len(terms) + 2:
        return out
    try:
        fitting, _ = tsdata.split_confirmation(pd.DataFrame(before))
        if len(fitting) < len(terms) + 2:
            return out
        model = fit_terms(fitting, response, terms, exclude_nonfinite=True)
        one = pd.DataFrame([row])
        lo, hi = model.interval(one, SUSPECT_LEVEL, "prediction")
        pred = float(model.predict(one)[0])
    except (BadInput, np.linalg.LinAlgError, KeyError, ValueError):
        return out
    if not (np.isfinite(lo[0]) and np.isfinite(hi[0])):
        return out
    out.update(
        predicted=pred,
        lower=float(lo[0]),
        upper=float(hi[0]),
        residual=float(y - pred),
        suspect=bool(y < lo[0] or y > hi[0]),
    )
    return out


def check_standard_chart(rows: Sequence[Mapping[str, Any]], response: str) -> dict[str, Any]:
    """Control chart of the check-standard values of ``response`` in time order.

    Centre line the mean, limits mean +- 3 s (s the sample standard deviation, n - 1);
    drift: least-squares slope of value on campaign time (per hour), its standard error,
    t = slope / se on n - 2 degrees of freedom and the two-sided p; ``drifting`` when
    p < DRIFT_P; ``out`` lists the indices outside the limits.
    """
    from scipy import stats as sstats

    pts = [
        (float(r.get("time", i)), float(r[response]), r.get("point"))
        for i, r in enumerate(rows)
        if r.get(response) is not None and np.isfinite(r[response])
    ]
    pts.sort(key=lambda p: p[0])
    t = np.array([p[0] for p in pts])
    y = np.array([p[1] for p in pts])
    out: dict[str, Any] = {
        "n": int(y.size),
        "time": t.tolist(),
        "values": y.tolist(),
        "points": [p[2] for p in pts],
        "mean": None,
        "sigma": None,
        "lcl": None,
        "ucl": None,
        "out": [],
        "drift": None,
    }
    if y.size >= 1:
        out["mean"] = float(y.mean())
    if y.size >= 2:
        s = float(y.std(ddof=1))
        out.update(sigma=s, lcl=out["mean"] - 3 * s, ucl=out["mean"] + 3 * s)
        out["out"] = [int(i) for i in np.flatnonzero(np.abs(y - out["mean"]) > 3 * s)]
    if y.size >= 3 and np.ptp(t) > 0:
        th = (t - t.mean()) / 3600.0
        slope = float(th @ (y - y.mean()) / (th @ th))
        resid = y - y.mean() - slope * th
        dof = y.size - 2
        se = math.sqrt(float(resid @ resid) / dof / float(th @ th)) if dof > 0 else float("nan")
        tval = slope / se if se > 0 else (0.0 if slope == 0 else float("inf"))
        p = float(2 * sstats.t.sf(abs(tval), dof)) if np.isfinite(tval) else 0.0
        out["drift"] = {
            "per_hour": slope,
            "std_error": se,
            "t": tval,
            "p": p,
            "drifting": bool(p < DRIFT_P),
        }
    return out


def _role(row: Mapping[str, Any]) -> str:
    """``confirmation`` for a confirmation point (held out of every fit), else ``design``."""
    return "confirmation" if int(row.get(tsdata.CONFIRMATION) or 0) == 1 else "design"


def _read_realtime(folder: Path) -> Any:
    path = folder / "realtime.json"
    if not path.exists():
        return None
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None  # being replaced: the next snapshot has it


# -- the server ------------------------------------------------------------------------------


class LivePage:
    """The page's HTTP server, running in a daemon thread; ``url`` is its address."""

    def __init__(self, view: CampaignView, port: int = 0) -> None:
        if not (isinstance(port, int) and 0 <= port <= 65535):
            raise BadInput(f"--live {port!r}: expected a port number 0..65535 (0: a free one)")
        self.view = view
        self.stopping = threading.Event()
        self._plotly_js: bytes | None = None
        page = self

        class Handler(_Handler):
            owner = page

        try:
            self.server = ThreadingHTTPServer(("127.0.0.1", port), Handler)
        except OSError as exc:
            raise BadInput(f"--live {port}: cannot listen on 127.0.0.1:{port} ({exc})") from None
        self.server.daemon_threads = True
        self.port = int(self.server.server_address[1])
        self.url = f"http://127.0.0.1:{self.port}/"
        self.thread = threading.Thread(
            target=self.server.serve_forever, kwargs={"poll_interval": 0.2}, daemon=True
        )
        self.thread.start()

    def plotly_js(self) -> bytes:
        """plotly.js as shipped with the plotly package (offline), read once."""
        if self._plotly_js is None:
            from plotly.offline import get_plotlyjs

            self._plotly_js = get_plotlyjs().encode("utf-8")
        return self._plotly_js

    def close(self) -> None:
        """Stop serving (open event streams end within one poll)."""
        self.stopping.set()
        self.server.shutdown()
        self.server.server_close()
        self.thread.join(timeout=5)
        self.view.close()

    def __enter__(self) -> LivePage:
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()


class _Handler(BaseHTTPRequestHandler):
    owner: LivePage
    protocol_version = "HTTP/1.1"

    def log_message(self, format: str, *args: Any) -> None:  # noqa: A002 - the base's name
        pass  # the campaign's stderr is for the campaign

    def do_GET(self) -> None:  # noqa: N802 - the base class's name
        try:
            path = self.path.split("?", 1)[0]
            if path == "/":
                self._send(200, "text/html; charset=utf-8", _page_html())
            elif path == "/plotly.min.js":
                self._send(200, "application/javascript", self.owner.plotly_js())
            elif path == "/state":
                body = json.dumps(self.owner.view.snapshot(), allow_nan=False)
                self._send(200, "application/json", body.encode())
            elif path == "/events":
                self._stream()
            else:
                self._send(404, "text/plain", b"not found")
        except (BrokenPipeError, ConnectionResetError):
            pass  # the browser went away
        except Exception as exc:  # noqa: BLE001 - a page error must never reach the campaign
            try:
                self._send(500, "text/plain", f"{type(exc).__name__}: {exc}".encode())
            except OSError:
                pass

    def _send(self, code: int, ctype: str, body: bytes) -> None:
        self.send_response(code)
        self.send_header("Content-Type", ctype)
        self.send_header("Content-Length", str(len(body)))
        self.send_header("Cache-Control", "no-store")
        self.end_headers()
        self.wfile.write(body)

    def _stream(self) -> None:
        """Server-Sent Events: one ``state`` event per new journal state, a comment every
        10 s to keep the connection open; ends when the page closes."""
        self.send_response(200)
        self.send_header("Content-Type", "text/event-stream")
        self.send_header("Cache-Control", "no-store")
        self.send_header("Connection", "close")
        self.end_headers()
        self.close_connection = True
        self.wfile.write(b"retry: 1000\n\n")
        last, quiet, n = None, time.monotonic(), 0
        while not self.owner.stopping.is_set():
            snap = self.owner.view.snapshot()
            if snap is not last:
                n += 1
                data = json.dumps(snap, allow_nan=False)
                self.wfile.write(f"id: {n}\nevent: state\ndata: {data}\n\n".encode())
                self.wfile.flush()
                last, quiet = snap, time.monotonic()
            elif time.monotonic() - quiet > 10.0:
                self.wfile.write(b": alive\n\n")
                self.wfile.flush()
                quiet = time.monotonic()
            self.owner.stopping.wait(POLL)


def _page_html() -> bytes:
    from ..report.live_page import page_html

    return page_html().encode("utf-8")


def start_live_page(
    out_dir: str | os.PathLike,
    *,
    responses: Sequence[str] = ("CL", "CD", "Cm"),
    method: str = "terms",
    max_order: int = 3,
    augment: tuple[Any, int, str] | None = None,
    port: int = 0,
    announce: bool = True,
) -> LivePage:
    """Serve the live page of the campaign folder ``out_dir`` on 127.0.0.1:``port`` (0: a
    free port); prints ``http://127.0.0.1:PORT/`` on stderr when ``announce``. ``augment``:
    (design spec, points per round, criterion) to preview the next augmentation round."""
    view = CampaignView(
        out_dir, responses=responses, method=method, max_order=max_order, augment=augment
    )
    page = LivePage(view, port)
    if announce:
        sys.stderr.write(f"tunnelsid run: live page at {page.url}\n")
        sys.stderr.flush()
    return page
