"""Benchmarks of the design stage (issue 3 targets), printed as ratios in one run.

1. D-optimal designs for the full quadratic in 2..5 factors (default settings) against the
   best of a long multi-start search (target: within 0.5 %), both reported against the
   continuous D-optimum (modeling.md: 0.4746, 0.4745, 0.4886, 0.5069).
2. The 15-run I-optimal design for a quadratic in 3 factors against the face-centred CCD
   with one centre point (target: I_ccd / I_opt >= 1).
3. Wall time of a 30-run quadratic D-optimal design in 5 factors, figures included
   (target: < 2 s).

Run: python benchmarks/bench_design.py [--long-starts N]
"""

from __future__ import annotations

import argparse
import os
import time

import numpy as np

from tunnelsid.design import design
from tunnelsid.design.coded import compile_terms
from tunnelsid.design.core import _default_starts
from tunnelsid.design.merit import d_optimum
from tunnelsid.design.optimal import coordinate_exchange
from tunnelsid.design.space import space_from_spec
from tunnelsid.terms import model_terms

CERTIFIED = {2: 0.4746, 3: 0.4745, 4: 0.4886, 5: 0.5069}
RUNS = {2: 9, 3: 15, 4: 20, 5: 30}


def spec(k: int, kind: str, **keys) -> dict:
    names = [f"x{i + 1}" for i in range(k)]
    return {
        "factors": {n: {"range": [-1.0, 1.0]} for n in names},
        "design": {"kind": kind, "model": "quadratic", "seed": 1, **keys},
    }


def d_value(U: np.ndarray, model) -> float:
    F = model(U)
    sign, ld = np.linalg.slogdet(F.T @ F / len(F))
    return float(np.exp(ld / model.p)) if sign > 0 else 0.0


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--long-starts", type=int, default=60, help="starts of the long search")
    args = ap.parse_args()

    print("1. D-optimal quadratic designs: default run vs long multi-start search")
    print(
        f"{'k':>2} {'N':>3} {'p':>3} {'D default':>10} {'D long':>10} {'ratio':>7} "
        f"{'D-eff':>7} {'D*':>7} {'D* cert.':>8} {'time s':>7}"
    )
    for k in range(2, 6):
        s = spec(k, "d-optimal", runs=RUNS[k])
        t0 = time.perf_counter()
        d = design(s)
        elapsed = time.perf_counter() - t0
        names = d.factors.names
        model = compile_terms(model_terms(names, "quadratic"), d.factors)
        mine = d_value(d.coded, model)
        long = coordinate_exchange(
            model,
            d.factors,
            RUNS[k],
            "d",
            rng=np.random.default_rng(12345),
            starts=max(args.long_starts, 4 * _default_starts(RUNS[k], k)),
        )
        best = max(d_value(long.U, model), mine)
        opt = d_optimum(model, space_from_spec(s["factors"]))
        print(
            f"{k:>2} {RUNS[k]:>3} {model.p:>3} {mine:>10.5f} {best:>10.5f} "
            f"{mine / best:>7.4f} {d.figures['d_efficiency']:>7.4f} "
            f"{np.exp(opt.logdet / model.p):>7.4f} {CERTIFIED[k]:>8.4f} {elapsed:>7.2f}"
        )

    print("\n2. I-optimal 15 runs, quadratic in 3 factors, vs face-centred CCD + 1 centre")
    fcd = design(spec(3, "ccd", ccd_type="face-centred", center_points=1))
    iopt = design(spec(3, "i-optimal", runs=15))
    ratio = fcd.figures["i_criterion"] / iopt.figures["i_criterion"]
    print(
        f"   I(FCD) = {fcd.figures['i_criterion']:.5f}, I(I-optimal) = "
        f"{iopt.figures['i_criterion']:.5f}, ratio I_fcd / I_opt = {ratio:.4f} (target >= 1)"
    )

    print("\n3. Time of a 30-run quadratic D-optimal design in 5 factors (with figures)")
    times, cpu = [], []
    for seed in (1, 2, 3):
        s = spec(5, "d-optimal", runs=30)
        s["design"]["seed"] = seed
        t0, c0 = time.perf_counter(), time.process_time()
        design(s)
        times.append(time.perf_counter() - t0)
        cpu.append(time.process_time() - c0)
    med, med_cpu = float(np.median(times)), float(np.median(cpu))
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    print(
        f"   median of 3: {med:.2f} s wall ({med_cpu:.2f} s CPU, load average {load:.1f} on "
        f"{os.cpu_count()} cores)"
    )
    print(
        f"   ratio to the 2 s target = {med / 2.0:.2f} wall, {med_cpu / 2.0:.2f} CPU (target < 1)"
    )


if __name__ == "__main__":
    main()
