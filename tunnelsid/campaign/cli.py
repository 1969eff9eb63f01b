"""``tunnelsid run CAMPAIGN.toml --out DIR [--resume]``, ``tunnelsid reduce DIR`` and
``tunnelsid check DIR``."""

from __future__ import annotations

import argparse
from pathlib import Path

from ..cli import add_command, emit


def register(sub: argparse._SubParsersAction) -> None:
    p = add_command(
        sub,
        "run",
        run_run,
        help="run a campaign on a rig; the campaign folder is durable and resumable",
        description="Run a campaign (design, rig, acquisition, reduction, stop rules) into DIR."
        " A killed or faulted run continues with --resume; exit 3 on a rig fault.",
    )
    p.add_argument("campaign", metavar="CAMPAIGN.toml", help="the campaign file")
    p.add_argument("--out", required=True, metavar="DIR", help="the campaign folder")
    p.add_argument("--resume", action="store_true", help="continue the campaign in DIR")
    p.add_argument("--rig", metavar="RIG.toml", help="use this rig file instead of the campaign's")
    p.add_argument("--host", help="override the rig's network host")
    p.add_argument("--port", type=int, help="override the rig's network port")
    p.add_argument(
        "--live",
        nargs="?",
        const=0,
        type=int,
        metavar="PORT",
        help="serve a live page of the campaign on 127.0.0.1:PORT (no PORT or 0: a free port;"
        " the address is printed on stderr); it only reads the campaign folder",
    )

    r = add_command(
        sub,
        "reduce",
        run_reduce,
        help="re-reduce a campaign folder from its raw samples",
        description="Re-run the reduction chain on the raw samples of a campaign folder"
        " (no tunnel). Without -o it compares with DIR/points.nc.",
    )
    r.add_argument("dir", metavar="DIR", help="a campaign folder written by tunnelsid run")
    r.add_argument("-o", "--output", metavar="OUT.nc|OUT.csv", help="write the point table here")
    r.add_argument(
        "--zeros",
        choices=("previous", "interpolate"),
        default="previous",
        help="wind-off zero of each point: the one before it (as live, default) or"
        " interpolated in time between the bracketing zeros (removes thermal drift)",
    )

    c = add_command(
        sub,
        "check",
        run_check,
        help="report a campaign folder's state: journal integrity, raw files, resumability",
        description="Check a campaign folder without changing it: the journal's integrity"
        " (SQLite quick_check, schema version), its agreement with raw/ (every file and its"
        " SHA-256) and points.nc, the steps by state, the process running in it. Exit 0 when"
        " consistent, 2 when something disagrees (run --resume refuses such a folder).",
    )
    c.add_argument("dir", metavar="DIR", help="a campaign folder written by tunnelsid run")


def run_run(args: argparse.Namespace) -> int:
    from .config import load_campaign
    from .runner import run_campaign

    overrides = {k: v for k, v in (("host", args.host), ("port", args.port)) if v is not None}
    cfg = load_campaign(args.campaign)
    page = None
    if args.live is not None:
        from .watch import start_live_page

        live, stop = cfg.live, cfg.stop
        page = start_live_page(
            args.out,
            responses=live.responses,
            method=live.method,
            max_order=live.max_order,
            augment=(cfg.design.get("spec"), stop.augment, stop.criterion),
            port=args.live,
        )
    try:
        result = run_campaign(
            cfg,
            args.out,
            resume=args.resume,
            rig=args.rig,
            progress=not args.json,
            rig_overrides=overrides,
        )
    finally:
        if page is not None:
            page.close()
    payload = result.to_json()
    text = (
        f"campaign {result.status}: {result.n_data} points of {result.n_planned} planned"
        f" ({result.taken} steps taken in this run) -> {Path(args.out) / 'points.nc'}"
    )
    occ = result.occupancy or {}
    if occ.get("measured") and occ.get("predicted"):
        text += (
            f"\n  tunnel time {occ['measured']['span_s']:.0f} s (wind on"
            f" {occ['measured']['wind_on_s']:.0f} s); predicted {occ['predicted']['span_s']:.0f} s"
            + (
                f", at design {occ['predicted_at_design']['span_s']:.0f} s"
                if occ.get("predicted_at_design")
                else ""
            )
        )
    emit(args, payload, text)
    return 0


def run_reduce(args: argparse.Namespace) -> int:
    import numpy as np

    from .. import data as tsdata
    from .reduction import reduce_campaign

    ds = reduce_campaign(args.dir, zeros=args.zeros)
    payload: dict = {
        "dir": args.dir,
        "n_points": int(ds.sizes.get("point", 0)),
        "zeros": args.zeros,
    }
    if args.output:
        tsdata.write_table(
            ds, args.output, history=f"re-reduced from {args.dir} (zeros {args.zeros})"
        )
        payload["output"] = args.output
        text = f"{payload['n_points']} points re-reduced -> {args.output}"
    else:
        stored = tsdata.load(args.dir)
        diffs = {}
        for name in tsdata.COEFFICIENT_COLUMNS:
            if name in ds and name in stored and ds.sizes == stored.sizes:
                diffs[name] = float(np.nanmax(np.abs(ds[name].values - stored[name].values)))
        payload["max_abs_difference"] = diffs
        worst = max(diffs.values()) if diffs else float("nan")
        text = (
            f"{payload['n_points']} points re-reduced from raw samples; largest difference"
            f" from {args.dir}/points.nc: {worst:.3g}"
        )
    emit(args, payload, text)
    return 0


def run_check(args: argparse.Namespace) -> int:
    import sys

    from .folder import folder_report

    report = folder_report(args.dir)
    steps = report.get("steps") or {}
    lines = [f"{args.dir}: {report['status']}"]
    if steps:
        lines.append("  steps: " + ", ".join(f"{n} {state}" for state, n in steps.items() if n))
    lines.append(f"  points.nc: {report.get('points', 0)} points")
    if report["locked_by"]:
        lines.append(f"  in use by pid {report['locked_by']}")
    if report["temporary_files"]:
        lines.append(f"  {len(report['temporary_files'])} temporary files (removed at --resume)")
    lines += [f"  problem: {p}" for p in report["problems"]]
    lines += [f"  to repair: {p}" for p in report.get("repairs", [])]
    emit(args, report, "\n".join(lines))
    if report["status"] == "inconsistent":
        sys.stderr.write(f"tunnelsid check: error: {args.dir}: {report['problems'][0]}\n")
        return 2
    return 0
