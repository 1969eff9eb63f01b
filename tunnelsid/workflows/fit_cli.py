"""``tunnelsid fit``: MOF selection over factors, or least squares on terms, plus additions.

A workflow: ``--add`` items that are suggestion ids or effect names diagnose the fitted
model (:func:`tunnelsid.diagnose.expand_additions`); the refit is
:func:`tunnelsid.model.history.refit_with`.

tunnelsid fit DATA --response CL --factors alpha,beta [--max-order 3] [-o MODEL.json]
tunnelsid fit DATA --response CL --terms 1,alpha,alpha^2 --add s1 --add alpha*beta
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from typing import Any

from ..errors import BadInput


def register(subparsers: Any) -> None:
    from ..cli import add_command

    p = add_command(
        subparsers,
        "fit",
        run_fit,
        help="fit a model: MOF term selection over factors, or least squares on given terms",
        description=(
            "Fit a model of one response. With --factors, multivariate orthogonal functions "
            "select terms from the factors' polynomial space and stop at the minimum predicted "
            "squared error (noise bound from replicates where the data has them). With "
            "--terms, least squares on those terms. --add refits with more terms: a "
            "suggestion id from 'tunnelsid diagnose' (s1, s2...), an effect name or terms. "
            "Confirmation points (the data's confirmation column, and --confirm) are never "
            "fitted: the model states its rms error and 95 % interval coverage there. "
            "--improve adds the significant missing effects while the validation error falls."
        ),
    )
    p.add_argument(
        "data",
        metavar="DATA",
        nargs="+",
        help=(
            "point table (.csv, .nc), campaign folder, zarr store or folder of campaign"
            " folders; several are fitted together (streamed chunk by chunk)"
        ),
    )
    p.add_argument("--response", "-r", required=True, help="response column, e.g. CL")
    group = p.add_mutually_exclusive_group(required=True)
    group.add_argument("--factors", help="comma-separated factors for MOF selection")
    group.add_argument("--terms", help="comma-separated model terms, e.g. 1,alpha,alpha*beta")
    p.add_argument("--max-order", type=int, default=3, help="total polynomial order (MOF)")
    p.add_argument(
        "--per-factor",
        default=None,
        help="per-factor order caps for MOF, e.g. alpha=4,de=2",
    )
    p.add_argument(
        "--noise-bound",
        choices=("bonferroni", "5sigma", "sigma"),
        default="bonferroni",
        help="PSE bound rule from the noise estimate (default bonferroni)",
    )
    p.add_argument("--sigma-max2", type=float, default=None, help="give the PSE bound directly")
    p.add_argument(
        "--noise-sigma",
        type=float,
        default=None,
        help="known noise standard deviation of the response (data without replicates)",
    )
    p.add_argument(
        "--method",
        choices=("mof", "stepwise"),
        default="mof",
        help="with --factors: MOF with PSE (default) or stepwise F-to-enter/F-to-remove",
    )
    p.add_argument("--f-in", type=float, default=4.0, help="stepwise F-to-enter (default 4)")
    p.add_argument("--f-out", type=float, default=4.0, help="stepwise F-to-remove (default 4)")
    p.add_argument(
        "--knots",
        action="append",
        default=[],
        metavar="VAR=C1,C2",
        help="spline candidates max(VAR-C,0)^k at these knots (with --factors); repeatable",
    )
    p.add_argument("--spline-order", type=int, default=1, help="order k of the spline terms")
    p.add_argument(
        "--local",
        default=None,
        metavar="VAR=K,...",
        help="a local smooth basis (hinges up to order K at knots chosen from VAR's levels,"
        " alone and times the other factors) among the MOF candidates, e.g. alpha=3",
    )
    p.add_argument(
        "--add",
        action="append",
        default=[],
        metavar="X",
        help="suggestion id (s1...), effect name or terms to add; repeatable",
    )
    p.add_argument(
        "--confirm",
        metavar="CONF",
        help="a confirmation table (.csv, .nc): held out of the fit, the model judged on it",
    )
    p.add_argument(
        "--improve",
        action="store_true",
        help="then add the best significant suggestion while the validation error falls"
        " (confirmation rms with confirmation points, else PRESS rms); history records each",
    )
    p.add_argument(
        "--improve-steps",
        type=int,
        default=4,
        metavar="N",
        help="with --improve: at most N additions (default 4)",
    )
    p.add_argument(
        "--improve-by",
        choices=("auto", "press", "confirmation"),
        default="auto",
        help="with --improve: the error that must fall (auto: confirmation rms when there are"
        " confirmation points, else PRESS; press keeps the confirmation points an independent"
        " check)",
    )
    p.add_argument("-o", "--output", metavar="MODEL.json", help="write the model as JSON")
    add_replicate_options(p)
    p.add_argument(
        "--exclude-outliers",
        action="store_true",
        help=(
            "refit without the points flagged as outliers (externally studentised residuals,"
            " Bonferroni over the points); the model's history keeps the fit on all points"
        ),
    )
    p.add_argument(
        "--drop-nonfinite",
        action="store_true",
        help="exclude rows with NaN or inf in the columns used (reported), instead of failing",
    )
    p.add_argument(
        "--stream",
        action="store_true",
        help="stream the data chunk by chunk (never all rows in memory); automatic for zarr"
        " stores, folders of campaigns and several DATA",
    )
    p.add_argument(
        "--scheduler",
        metavar="ADDR",
        default=None,
        help="dask.distributed scheduler (tcp://host:8786): chunks' statistics on its workers",
    )


def add_replicate_options(p: argparse.ArgumentParser) -> None:
    """``--replicate-factors``, ``--replicate-tolerance`` and ``--weights`` (fit and
    diagnose)."""
    p.add_argument(
        "--weights",
        default="auto",
        metavar="auto|none|COLUMN",
        help=(
            "point weights: auto (standard errors of the point means, else a variance model"
            " in qbar when the replicate groups show unequal noise, else equal; the default),"
            " none, or a column holding 1/variance"
        ),
    )
    p.add_argument(
        "--replicate-factors",
        default=None,
        metavar="A,B",
        help="columns whose settings define replicate groups (default: the model's factors)",
    )
    p.add_argument(
        "--replicate-tolerance",
        default=None,
        metavar="FRAC|A=TOL,...",
        help=(
            "points within this of each other are one setting: a fraction of each factor's"
            " range (0.01) or per factor in its units (alpha=0.1,beta=0.05); default 3 median"
            " readback spreads (<factor>_std) or 0.5 %% of the range"
        ),
    )


def replicate_kwargs(args: argparse.Namespace) -> dict[str, Any]:
    """The replicate and weight options of ``args`` as keyword arguments of fit / diagnose."""
    from ..data import parse_tolerance

    out: dict[str, Any] = {}
    weights = getattr(args, "weights", "auto")
    if weights != "auto":
        out["weights"] = None if weights == "none" else weights
    if getattr(args, "replicate_factors", None):
        out["replicate_factors"] = _split(args.replicate_factors, "--replicate-factors")
    if getattr(args, "replicate_tolerance", None):
        out["replicate_tolerance"] = parse_tolerance(args.replicate_tolerance)
    return out


def _split(text: str, what: str) -> list[str]:
    from ..terms import _split_top

    items = [s.strip() for s in _split_top(text, ",")]
    if not items or any(not s for s in items):
        raise BadInput(f"{what} {text!r}: empty item in the list")
    return items


def _per_factor(text: str | None, option: str = "--per-factor") -> dict[str, int] | None:
    if not text:
        return None
    out: dict[str, int] = {}
    for item in _split(text, option):
        name, sep, value = item.partition("=")
        try:
            if not sep:
                raise ValueError
            out[name.strip()] = int(value)
        except ValueError:
            raise BadInput(f"{option} {item!r}: expected name=order, e.g. alpha=3") from None
    return out


def _knots(items: Sequence[str], order: int) -> list:
    from ..model.splines import spline_terms

    out: list = []
    for item in items:
        name, sep, values = item.partition("=")
        try:
            if not sep or not name.strip():
                raise ValueError
            knots = [float(v) for v in values.split(",")]
        except ValueError:
            raise BadInput(f"--knots {item!r}: expected VAR=C1,C2,... e.g. alpha=12,16") from None
        out += [t for t in spline_terms(name.strip(), knots, order) if t not in out]
    return out


def run_fit(args: argparse.Namespace) -> int:
    from ..chunked import is_chunked
    from ..cli import emit
    from ..data import load
    from ..diagnose import expand_additions
    from ..model import fit
    from ..model.history import refit_with

    source = args.data[0] if len(args.data) == 1 else list(args.data)
    streamed = bool(args.stream or args.scheduler or is_chunked(source))
    in_memory = args.add or args.method == "stepwise" or getattr(args, "improve", False)
    if streamed and (in_memory or getattr(args, "confirm", None)):
        raise BadInput(
            "--add, --improve, --confirm and --method stepwise need the data in memory: give"
            " one .nc/.csv or campaign folder without --stream/--scheduler"
        )
    data = source if streamed else load(source)
    options: dict[str, Any] = {"exclude_nonfinite": args.drop_nonfinite}
    replicate = replicate_kwargs(args)
    if args.exclude_outliers:
        replicate["exclude_outliers"] = True
    if replicate and args.method == "stepwise" and args.factors:
        names = ", ".join("--" + k.replace("_", "-") for k in replicate)
        raise BadInput(f"{names}: not available with --method stepwise")
    if streamed:
        options.update(stream=True, scheduler=args.scheduler)
    if args.factors:
        factors = _split(args.factors, "--factors")
        from ..terms import MAX_ORDER

        if not 1 <= args.max_order <= MAX_ORDER:
            raise BadInput(f"--max-order {args.max_order}: must be between 1 and {MAX_ORDER}")
        splines = _knots(args.knots, args.spline_order)
        if args.method == "stepwise":
            from ..model.stepwise import fit_stepwise
            from ..terms import polynomial_terms

            cand = polynomial_terms(factors, args.max_order, _per_factor(args.per_factor))
            model = fit_stepwise(
                data,
                args.response,
                cand + [t for t in splines if t not in cand],
                f_in=args.f_in,
                f_out=args.f_out,
                **options,
            )
        else:
            model = fit(
                data,
                args.response,
                factors=factors,
                max_order=args.max_order,
                per_factor=_per_factor(args.per_factor),
                sigma_max2=args.sigma_max2,
                noise_sigma=args.noise_sigma,
                noise_bound=args.noise_bound,
                candidates=splines,
                splines=_per_factor(args.local, "--local"),
                **options,
                **replicate,
            )
    else:
        model = fit(
            data,
            args.response,
            terms=args.terms,
            sigma_max2=args.sigma_max2,
            **options,
            **replicate,
        )
    if args.add:
        if args.drop_nonfinite:  # the rows the base model used, for diagnosis and the refit
            from ..data import from_frame, to_frame
            from ..model.linear import finite_rows

            used = [model.response, *model.variables]
            data = from_frame(to_frame(data).loc[finite_rows(data, used, exclude_nonfinite=True)])
        additions = expand_additions(data, model, args.add)
        if additions:
            model = refit_with(data, model, additions, **options)
    if args.confirm:
        from ..data import split_confirmation
        from ..model.confirmation import attach_confirmation

        _, held_out = split_confirmation(data, args.confirm)
        source = "table" if model.confirmation is None else "campaign+table"
        attach_confirmation(model, held_out, source=source)
    improvement = None
    if args.improve:
        from ..diagnose import improve

        if args.improve_steps < 0:
            raise BadInput(f"--improve-steps {args.improve_steps}: must be >= 0")
        improvement = improve(
            data,
            model,
            confirm=args.confirm,
            max_steps=args.improve_steps,
            validation=args.improve_by,
        )
        model = improvement.model
    n_out = int(model.info.get("n_excluded") or 0)
    if n_out:
        sys.stderr.write(f"tunnelsid fit: excluded {n_out} rows with NaN or inf\n")
    if args.output:
        model.save(args.output)
    payload = model.to_json()
    text = model.summary()
    if improvement is not None:
        text = improvement.summary() + "\n\n" + text
    if args.output:
        text += f"\nmodel written to {args.output}"
    emit(args, payload, text)
    return 0
