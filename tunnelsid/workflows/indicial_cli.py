"""``tunnelsid indicial DATA --response R [-o MODEL.json] [--json]``: identify an indicial
(unsteady) model from forced-oscillation or ramp runs (CONVENTIONS, "Indicial model JSON")."""

from __future__ import annotations

import argparse
from pathlib import Path


def register(sub: argparse._SubParsersAction) -> None:
    from ..cli import add_command

    p = add_command(
        sub,
        "indicial",
        run_indicial,
        help="identify an indicial-function unsteady model from dynamic runs",
        description=(
            "Identify C = C_static(alpha) + (l/V) C_q(alpha) q - x, x_dot = -b(alpha) x + "
            "a(alpha) alpha_dot (a 1/deg, b 1/s, C_q 1/deg, q and alpha_dot deg/s) from a "
            "(run, time) netCDF file, a CSV with a run column or a campaign folder: "
            "equation-error stepwise selection, then output-error maximum likelihood with "
            "coloured-residual error bounds."
        ),
    )
    p.add_argument(
        "data", metavar="DATA", help="dynamic runs: .nc (run, time), .csv with run, or folder"
    )
    p.add_argument(
        "--response", "-r", required=True, help="the coefficient to model, e.g. CL or Cm"
    )
    p.add_argument("-o", "--output", metavar="MODEL.json", help="write the model JSON here")
    p.add_argument(
        "--static",
        metavar="MODEL.json|TERMS",
        help="static part: a static model file (kept fixed) or terms to identify"
        " (default: selected)",
    )
    p.add_argument("--a-terms", metavar="TERMS", help="terms of a(alpha) (default: selected)")
    p.add_argument("--b-terms", metavar="TERMS", help="terms of b(alpha) (default: selected)")
    p.add_argument("--q-terms", metavar="TERMS", help="terms of C_q(alpha) (default: selected)")
    p.add_argument(
        "--quasi-steady", action="store_true", help="no lag state: C_static + (l/V) C_q q only"
    )
    p.add_argument("--max-order", type=int, default=2, help="candidate order for a, b, C_q (2)")
    p.add_argument("--static-order", type=int, default=3, help="candidate order of C_static (3)")
    p.add_argument("--l", type=float, help="characteristic length l (m) if DATA lacks it")
    p.add_argument("--V", type=float, help="airspeed V (m/s) if DATA lacks it")
    p.add_argument("--validate", metavar="HELD_OUT", help="dynamic runs not used in the fit: rms")
    p.add_argument(
        "--components",
        action="store_true",
        help="also report in-phase/out-of-phase components of the oscillation runs",
    )
    p.add_argument(
        "--frequency-domain",
        action="store_true",
        help="cross-check: refit the model by output error in the frequency domain (the runs'"
        " excited frequencies, high-accuracy Fourier transforms) and compare parameter by"
        " parameter",
    )
    p.add_argument(
        "--figure",
        metavar="LOOPS.html",
        help="write the measured and predicted hysteresis loops (held-out runs if given)",
    )


def run_indicial(args: argparse.Namespace) -> int:
    from ..cli import emit
    from ..errors import BadInput
    from ..model.indicial import validate
    from ..model.indicial_frequency import oscillation_components
    from ..model.indicial_identify import identify, quasi_steady
    from ..model.linear import Model

    for name in ("max_order", "static_order"):
        if getattr(args, name) < 0:
            raise BadInput(f"--{name.replace('_', '-')} {getattr(args, name)}: must be >= 0")
    static = None
    if args.static:
        looks_like_file = args.static.endswith(".json") or Path(args.static).exists()
        static = Model.from_json(args.static) if looks_like_file else args.static
    options = {
        "static": static,
        "cq_terms": args.q_terms,
        "max_order": args.max_order,
        "static_order": args.static_order,
        "l": args.l,
        "V": args.V,
    }
    if args.quasi_steady:
        if args.a_terms or args.b_terms:
            raise BadInput("--quasi-steady has no lag: do not give --a-terms or --b-terms")
        model = quasi_steady(args.data, args.response, **options)
    else:
        model = identify(
            args.data, args.response, a_terms=args.a_terms, b_terms=args.b_terms, **options
        )
    payload = model.to_json()
    text = [model.summary()]
    if args.validate:
        val = validate(model, args.validate)
        payload["validation"] = val
        ratio = val.get("rms_over_noise")
        text.append(
            f"held-out runs ({args.validate}): rms {val['rms']:.4g}"
            + ("" if ratio is None else f" = {ratio:.2f} x the fit's noise sigma")
        )
    if args.frequency_domain:
        from ..model.indicial_identify import compare_models, frequency_domain_output_error

        fd = frequency_domain_output_error(model, args.data)
        rows = compare_models(model, fd)
        payload["frequency_domain"] = {**fd.to_json(), "comparison": rows}
        worst = max((abs(r["z"]) for r in rows if r["z"] is not None), default=0.0)
        text.append(
            f"frequency-domain output error ({fd.info['n_equations']} equations): the largest"
            f" difference from the time-domain estimate is {worst:.2f} of its standard errors"
        )
        text += [
            f"  {r['parameter']:<18}{r['time_domain']:>14.6g}{r['frequency_domain']:>14.6g}"
            f" +- {r['frequency_domain_std']:.3g}"
            for r in rows
        ]
    if args.components:
        comp = oscillation_components(args.data, args.response, l=args.l, V=args.V)
        payload["components"] = comp.to_dict(orient="records")
        text.append("oscillation components (per deg):")
        text.append(comp.to_string(index=False) if not comp.empty else "  (no oscillation runs)")
    if args.figure:
        from ..data import write_text
        from ..report.indicial import loops_figure

        reference = None if args.quasi_steady else quasi_steady(args.data, args.response, **options)
        fig = loops_figure(model, args.validate or args.data, reference=reference)
        write_text(args.figure, fig.to_html(include_plotlyjs=True, full_html=True))
        text.append(f"loops figure written to {args.figure}")
    if args.output:
        model.save(args.output)
        text.append(f"model written to {args.output}")
    emit(args, payload, "\n".join(text))
    return 0
