"""``tunnelsid diagnose DATA --model MODEL.json [--html REPORT.html] [--json]``.

Compares the model with the measurements, shows where it fails and ranks the missing
effects (CONVENTIONS, "Diagnosis"). Exit 0 whether or not effects are missing; 2 on bad input.
"""

from __future__ import annotations

import argparse


def register(subparsers: argparse._SubParsersAction) -> None:
    from ..cli import add_command

    p = add_command(
        subparsers,
        "diagnose",
        run_diagnose,
        help="compare a model with measurements and rank the missing effects",
        description=(
            "Residuals, noise from replicates, lack of fit against pure error, the regions "
            "where the error exceeds the noise, and the ranked missing physical effects "
            "(interactions, higher orders, breaks, recorded covariates, sweep direction, "
            "blocks, unsteady lags). Add one with: tunnelsid fit DATA ... --add s1"
        ),
    )
    p.add_argument("data", metavar="DATA", help="point table (.csv, .nc) or campaign folder")
    p.add_argument("--model", "-m", required=True, metavar="MODEL.json", help="fitted model")
    p.add_argument("--html", metavar="REPORT.html", help="write the HTML report here")
    p.add_argument(
        "--confirm",
        metavar="CONF",
        help="a confirmation table (.csv, .nc): does the model hold its 95 %% prediction"
        " intervals there? (the data's own confirmation points are used too)",
    )
    p.add_argument(
        "--slice",
        default="",
        metavar="X[,Z]",
        help="factors of the model-surface slice in the report (others at their usual value)",
    )
    p.add_argument(
        "--level",
        type=float,
        default=0.01,
        help="family-wise significance level of the suggestions (default 0.01)",
    )
    p.add_argument(
        "--exclude", default="", help="comma-separated columns to leave out of the search"
    )
    p.add_argument(
        "--drop-nonfinite",
        action="store_true",
        help="exclude rows with NaN or inf in the model's columns instead of failing",
    )
    p.add_argument(
        "--add",
        action="append",
        default=[],
        metavar="X",
        help="refit with a suggestion id (s1), an effect name or terms; repeatable",
    )
    p.add_argument(
        "-o",
        "--output",
        metavar="MODEL.json",
        help="with --add: write the refitted model (its history holds the diagnosed one)",
    )
    from .fit_cli import add_replicate_options

    add_replicate_options(p)


def run_diagnose(args: argparse.Namespace) -> int:
    from ..cli import emit
    from ..diagnose import as_model, diagnose, expand_additions
    from ..errors import BadInput
    from ..report import write_diagnosis
    from .fit_cli import replicate_kwargs

    model = as_model(args.model)
    exclude = [c.strip() for c in args.exclude.split(",") if c.strip()]
    d = diagnose(
        args.data,
        model,
        level=args.level,
        exclude=exclude,
        exclude_nonfinite=args.drop_nonfinite,
        **replicate_kwargs(args),
        confirm=args.confirm,
    )
    text = d.summary()
    payload = d.to_json()
    if args.output and not args.add:
        raise BadInput("--output needs --add (the model to write is the refit)")
    if args.add:
        terms = expand_additions(d.frame, model, args.add, diagnosis=d)
        label = "+ " + ", ".join(args.add)
        refit = d.refit(terms, label=label, source=",".join(args.add))
        payload["refit"] = refit.to_json()
        text += "\n\n" + refit.summary()
        if args.output:
            refit.save(args.output)
            text += f"\nmodel written to {args.output}"
    if args.html:
        slice_vars = [c.strip() for c in args.slice.split(",") if c.strip()] or None
        path = write_diagnosis(d, args.html, slice_vars=slice_vars)
        payload["html"] = str(path)
        text += f"\nreport written to {path}"
    emit(args, payload, text)
    return 0
