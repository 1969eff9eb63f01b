"""``tunnelsid fit``: MOF selection over factors, or least squares on terms, plus additions.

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
    from ..cli import add_json_flag

    p = subparsers.add_parser(
        "fit",
        help="fit a model: MOF term selection over factors, or least squares on given terms",
        description=(
            "Fit a model of one response. With --factors, multivariate orthogonal functions "
            "select terms from the factors' polynomial space and stop at the minimum predicted "
            "squared error (noise bound from replicates where the data has them). With "
            "--terms, least squares on those terms. --add refits with more terms: a "
            "suggestion id from 'tunnelsid diagnose' (s1, s2...), an effect name or terms."
        ),
    )
    p.add_argument("data", metavar="DATA", help="point table (.csv, .nc) or campaign folder")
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
        "--add",
        action="append",
        default=[],
        metavar="X",
        help="suggestion id (s1...), effect name or terms to add; repeatable",
    )
    p.add_argument("-o", "--output", metavar="MODEL.json", help="write the model as JSON")
    p.add_argument(
        "--drop-nonfinite",
        action="store_true",
        help="exclude rows with NaN or inf in the columns used (reported), instead of failing",
    )
    add_json_flag(p)
    p.set_defaults(func=run_fit)


def _split(text: str, what: str) -> list[str]:
    from ..terms import _split_top

    items = [s.strip() for s in _split_top(text, ",")]
    if not items or any(not s for s in items):
        raise BadInput(f"{what} {text!r}: empty item in the list")
    return items


def _per_factor(text: str | None) -> dict[str, int] | None:
    if not text:
        return None
    out: dict[str, int] = {}
    for item in _split(text, "--per-factor"):
        name, sep, value = item.partition("=")
        try:
            if not sep:
                raise ValueError
            out[name.strip()] = int(value)
        except ValueError:
            raise BadInput(f"--per-factor {item!r}: expected name=order, e.g. alpha=3") from None
    return out


def _knots(items: Sequence[str], order: int) -> list:
    from .splines import spline_terms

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


def resolve_additions(data: Any, base: Any, items: Sequence[str]) -> list:
    """Terms for ``--add`` items: ``tunnelsid.diagnose.expand_additions`` when present (ids,
    effect names, terms), else the items parsed as terms."""
    from ..terms import parse_terms

    try:
        from ..diagnose import expand_additions
    except ImportError:
        expand_additions = None
    if expand_additions is not None:
        return list(expand_additions(data, base, list(items)))
    out = []
    for item in items:
        try:
            terms = parse_terms(item)
        except BadInput as exc:
            raise BadInput(
                f"--add {item!r}: not terms ({exc}); suggestion ids and effect names need"
                " tunnelsid.diagnose"
            ) from None
        out += [t for t in terms if t not in out and t not in base.terms]
    return out


def history_entry(model: Any, label: str) -> dict[str, Any]:
    """The statistics of a model that ``model.history`` keeps when it is refitted."""
    lof = model.lack_of_fit or {}
    return {
        "label": label,
        "terms": [str(t) for t in model.terms],
        "rms_fit": float(model.rms_fit),
        "pse": float(model.pse),
        "press_rms": model.info.get("press_rms"),
        "lack_of_fit_p": lof.get("p"),
        "noise_sigma": model.noise_sigma,
    }


def fit_with_additions(
    data: Any, base: Any, additions: Sequence[Any], *, exclude_nonfinite: bool = False
):
    """Refit ``base`` on its terms plus ``additions``; the base's statistics go to history."""
    from .linear import fit_terms

    if not additions:
        return base
    terms = list(base.terms) + [t for t in additions if t not in base.terms]
    model = fit_terms(
        data,
        base.response,
        terms,
        exclude_nonfinite=exclude_nonfinite,
        # keep a noise bound (replicates, MOF); a bound from the base's own residual is not one
        sigma_max2=(
            base.info.get("sigma_max2")
            if base.info.get("sigma_max2_source") not in (None, "residual")
            else None
        ),
        method="least squares (base + additions)",
        replicate_factors=base.info.get("replicate_factors"),
    )
    label = base.info.get("label") or base.info.get("method", "base")
    model.history = [*base.history, history_entry(base, str(label))]
    model.info["added_terms"] = [str(t) for t in additions]
    return model


def run_fit(args: argparse.Namespace) -> int:
    from ..cli import emit
    from ..data import load
    from . import fit

    data = load(args.data)
    options: dict[str, Any] = {"exclude_nonfinite": args.drop_nonfinite}
    if args.factors:
        factors = _split(args.factors, "--factors")
        if args.max_order < 1:
            raise BadInput(f"--max-order {args.max_order}: must be at least 1")
        splines = _knots(args.knots, args.spline_order)
        if args.method == "stepwise":
            from ..terms import polynomial_terms
            from .stepwise import fit_stepwise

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
                **options,
            )
    else:
        model = fit(data, args.response, terms=args.terms, sigma_max2=args.sigma_max2, **options)
    if args.add:
        if args.drop_nonfinite:  # the rows the base model used, for diagnosis and the refit
            from ..data import from_frame, to_frame
            from .linear import finite_rows

            used = [model.response, *model.variables]
            data = from_frame(to_frame(data).loc[finite_rows(data, used, exclude_nonfinite=True)])
        additions = resolve_additions(data, model, args.add)
        model = fit_with_additions(data, model, additions, **options)
    n_out = int(model.info.get("n_excluded") or 0)
    if n_out:
        sys.stderr.write(f"tunnelsid fit: excluded {n_out} rows with NaN or inf\n")
    if args.output:
        model.save(args.output)
    payload = model.to_json()
    text = model.summary()
    if args.output:
        text += f"\nmodel written to {args.output}"
    emit(args, payload, text)
    return 0
