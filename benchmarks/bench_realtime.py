"""Benchmark: real-time frequency-domain estimation, 200 Hz, 50 frequencies (target: the
update under 1 ms per sample, memory not growing with the record length).

    python benchmarks/bench_realtime.py [--frequencies 50] [--rate 200] [--seconds 100]

Data: a Schroeder sweep of 50 harmonics of 0.1 Hz (0.1-5 Hz, +-3 deg about 8 deg) on a linear
indicial truth (a 0.015 1/deg, b 8 1/s, C_alpha 0.08 1/deg, C_q 0.09 1/deg, l/V 0.025 s),
white noise 0.004, simulated by tunnelsid's exact discretisation. The estimator
(``LagEstimator``: recursive transforms of 1, alpha, alpha_dot, q and C at the 50 frequencies
and the mean, a frequency-domain fit after every 10 s cycle) is fed one sample at a time.
Prints the per-sample update time, the time of one per-cycle fit and the amortised cost per
sample (both against the 1 ms target and the 5 ms between samples at 200 Hz), the memory
held by the estimator after 10 % and after 100 % of the record (tracemalloc), and the final
estimates against the truth in standard errors.
"""

from __future__ import annotations

import argparse
import time
import tracemalloc

import numpy as np

from tunnelsid.model.indicial import IndicialModel, Part, simulate
from tunnelsid.model.indicial_frequency import LagEstimator
from tunnelsid.terms import parse_terms

TARGET_MS = 1.0
TRUTH = {"a": 0.015, "b": 8.0, "C_alpha": 0.08, "C_q": 0.09}
LV = 0.025


def sweep(n_freq: int, rate: float, seconds: float) -> tuple[np.ndarray, ...]:
    f0 = 5.0 / n_freq
    h = np.arange(1, n_freq + 1)
    phi = -np.pi * h**2 / n_freq
    fine = 8  # simulated 8x finer, then sampled: the data's own discretisation error << noise
    t = np.arange(int(round(seconds * rate)) * fine) / (rate * fine)
    arg = 2 * np.pi * f0 * np.outer(t, h) + phi
    u, du = np.cos(arg).sum(axis=1), -(2 * np.pi * f0 * h * np.sin(arg)).sum(axis=1)
    c = 3.0 / np.max(np.abs(u))
    alpha, alpha_dot = 8.0 + c * u, c * du
    parts = {
        "static": Part(parse_terms(["1", "alpha"]), np.array([0.1, TRUTH["C_alpha"]])),
        "q": Part(parse_terms(["1"]), np.array([TRUTH["C_q"]])),
        "a": Part(parse_terms(["1"]), np.array([TRUTH["a"]])),
        "b": Part(parse_terms(["1"]), np.array([TRUTH["b"]])),
    }
    model = IndicialModel("CL", 0.25, 10.0, **parts)
    C = simulate(model, alpha, alpha_dot, alpha_dot, t)[::fine]
    t, alpha, alpha_dot = t[::fine], alpha[::fine], alpha_dot[::fine]
    C = C + 0.004 * np.random.default_rng(0).standard_normal(t.size)
    return t, alpha, alpha_dot, C, 2 * np.pi * f0 * h


def feed(est: LagEstimator, data, memory: bool):
    """Feed every sample; per-sample times, which samples ended a cycle, the last estimate and
    (with ``memory``) the traced memory after 10 % and 100 % of the record."""
    t, alpha, alpha_dot, C, _ = data
    n = t.size
    times = np.zeros(n)  # preallocated: the loop itself keeps nothing per sample
    fitted = np.zeros(n, dtype=bool)
    held, final = {}, None
    for k in range(n):
        t0 = time.perf_counter()
        out = est.update(alpha[k], alpha_dot[k], alpha_dot[k], C[k])
        times[k] = time.perf_counter() - t0
        if out is not None:  # the consumer takes each estimate: the estimator keeps none
            fitted[k], final = True, out
            est.estimates.clear()
        if memory and k + 1 in (n // 10, n):
            held[k + 1] = tracemalloc.get_traced_memory()[0]
    return times, fitted, final, held


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--frequencies", type=int, default=50)
    ap.add_argument("--rate", type=float, default=200.0)
    ap.add_argument("--seconds", type=float, default=100.0)
    args = ap.parse_args()
    data = sweep(args.frequencies, args.rate, args.seconds)
    w = data[-1]
    n = data[0].size
    cycle = 2 * np.pi / w.min()
    times, fitted, final, _ = feed(LagEstimator(w, 1.0 / args.rate, LV), data, memory=False)
    tracemalloc.start()  # a second pass for memory (tracing slows every allocation)
    _, _, _, held = feed(LagEstimator(w, 1.0 / args.rate, LV), data, memory=True)
    tracemalloc.stop()
    update_times, fit_times = times[~fitted], times[fitted]
    per_sample = 1e3 * float(np.median(update_times))
    per_fit = 1e3 * float(np.median(fit_times)) if fit_times.size else float("nan")
    amortised = 1e3 * float(times.sum()) / n
    print(f"{args.frequencies} frequencies, {args.rate:g} Hz, {n} samples, cycle {cycle:g} s")
    print(
        f"update per sample: median {per_sample:.4f} ms (target {TARGET_MS} ms:"
        f" {per_sample / TARGET_MS:.2f}x), worst {1e3 * max(update_times):.3f} ms"
    )
    print(f"fit after each cycle: median {per_fit:.2f} ms ({len(fit_times)} cycles)")
    print(
        f"amortised: {amortised:.4f} ms per sample ({amortised / TARGET_MS:.2f}x target,"
        f" {amortised / (1e3 / args.rate):.3f} of the sample interval)"
    )
    first, last = held[n // 10], held[n]
    print(
        f"memory traced: {first / 1024:.1f} KiB after {n // 10} samples, {last / 1024:.1f} KiB"
        f" after {n} (growth {last - first:+d} B for 10x the record)"
    )
    z = {k: (final["parameters"][k] - v) / final["std_errors"][k] for k, v in TRUTH.items()}
    print(
        "final estimate - truth, in s.e. (one noise draw; the bounds' honesty over seeds is"
        " tested in tests/test_indicial_frequency.py): "
        + ", ".join(f"{k} {v:+.2f}" for k, v in z.items())
    )


if __name__ == "__main__":
    main()
