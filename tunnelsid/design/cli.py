"""``tunnelsid design SPEC.toml [-o MATRIX.csv|.nc] [--json]``: a test matrix and its figures."""

from __future__ import annotations

import argparse


def register(subparsers) -> None:
    from ..cli import add_command

    p = add_command(
        subparsers,
        "design",
        run_design,
        help="build a test matrix and its figures of merit from a design spec",
        description="Build a test matrix (one row per run, in run order) from a design spec "
        "(CONVENTIONS 'Design spec') and report D- and G-efficiency, the I criterion, VIFs, "
        "degrees of freedom and, when asked, power.",
    )
    p.add_argument("spec", metavar="SPEC.toml", help="the design spec (TOML)")
    p.add_argument("-o", "--output", metavar="MATRIX", help="write the matrix (.csv or .nc)")
    p.add_argument(
        "--assess",
        metavar="MATRIX",
        help="instead of building a matrix, report the figures of an existing one (.csv/.nc) "
        "for the spec's factors, model and region",
    )


def run_design(args: argparse.Namespace) -> int:
    from pathlib import Path

    from ..cli import emit
    from ..errors import BadInput
    from . import design

    if args.output and Path(args.output).suffix.lower() not in (".csv", ".nc"):
        raise BadInput(f"-o {args.output}: expected a .csv or .nc file name")
    spec = Path(args.spec)
    if not spec.exists():
        raise BadInput(f"SPEC: no such file {spec}")
    if args.assess:
        from . import assess, load_spec

        spec_dict = load_spec(spec)
        figs = assess(args.assess, spec_dict, power=(spec_dict.get("design") or {}).get("power"))
        lines = [
            f"{args.assess}: {figs['n_runs']} runs ({figs['n_outside_region']} outside the region)"
        ]
        for key in (
            "d_efficiency",
            "g_efficiency",
            "i_criterion",
            "a_criterion",
            "max_vif",
            "condition_number",
            "df_pure_error",
            "df_lack_of_fit",
        ):
            lines.append(
                f"  {key} {figs[key]:.4g}"
                if isinstance(figs[key], float)
                else f"  {key} {figs[key]}"
            )
        emit(args, figs, "\n".join(lines))
        return 0
    d = design(spec)
    if args.output:
        d.save(args.output)
    text = d.summary()
    if args.output:
        text += f"\n  matrix written to {args.output}"
    else:
        text += "\n" + d.matrix.to_string(index=False)
    emit(args, d.to_json(), text)
    return 0
