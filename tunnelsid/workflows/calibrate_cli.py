"""``tunnelsid calibrate SCHEDULE.toml --out DIR [--resume] [--json]``: a workflow (the
calibration stage, then its report)."""

from __future__ import annotations

import argparse
import sys

from ..cli import add_command, emit


def register(sub: argparse._SubParsersAction) -> None:
    p = add_command(
        sub,
        "calibrate",
        run_calibrate,
        help="calibrate the balance: loading schedule, stand run, fit, check loads",
        description="Run a loading schedule on the rig's balance calibration stand, fit the"
        " calibration per bridge with term selection, check it on held-out loads and write"
        " DIR/balance.toml (the rig file's [balance] section), DIR/calibration.json and"
        " DIR/calibration.html.",
    )
    p.add_argument("schedule", metavar="SCHEDULE.toml", help="the loading schedule file")
    p.add_argument("--out", required=True, metavar="DIR", help="the calibration folder")
    p.add_argument("--resume", action="store_true", help="continue the run in DIR")
    p.add_argument("--seed", type=int, help="the simulated balance's noise seed")


def run_calibrate(args: argparse.Namespace) -> int:
    from ..calibrate import calibrate
    from ..report.calibration import calibration_report

    line = [False]  # a progress line is open on stderr (an error starts on its own line)

    def progress(done: int, total: int) -> None:
        if not args.json:
            sys.stderr.write(f"\rcalibration: {done} / {total} steps")
            line[0] = done != total
            if done == total:
                sys.stderr.write("\n")

    try:
        result = calibrate(
            args.schedule, args.out, resume=args.resume, seed=args.seed, progress=progress
        )
    finally:
        if line[0]:
            sys.stderr.write("\n")
    report = calibration_report(result.fit, result.loadings, result.out_dir / "calibration.html")
    payload = {**result.to_json(), "report": str(report)}
    check = result.fit.check
    ok = check is None or check.passed
    emit(args, payload, result.fit.summary() + f"\nwrote {result.balance_file} and {report}")
    return 0 if ok else 1
