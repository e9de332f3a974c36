"""GO's solve time with numpy/scipy's BLAS on 1 thread and on every core, in one process.

    python benchmarks/go_threads.py [--steps 1200] [--repeats 3]

Solves the first ``--steps`` steps of a simulated two-tag sequence (the default GO config,
multilateration start) alternately with ``threadpool_limits(1)`` and with the BLAS library's
default thread count, and prints each repeat's time, the medians, and the largest difference
between the two solutions. GO's solver (scipy's least_squares with the lsmr trust-region solver)
works on sparse matrices and short vectors, so extra BLAS threads mostly spin: this measures
what they buy, which is what ``uloc`` assumes when it caps them to a job's thread budget.
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import time

import numpy as np
import threadpoolctl

from uloc.baselines.geometry import multilaterate
from uloc.baselines.go import GOConfig, graph_optimize
from uloc.data.sim import SimConfig, sim_anchors, sim_sequence


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--steps", type=int, default=1200)
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args()
    cfg = SimConfig(nlos_prob=0.1)
    rng = np.random.default_rng(0)
    anchors = sim_anchors(cfg, rng)
    truth, _ = sim_sequence(cfg, anchors, args.steps, rng)
    t = truth[:, 0]
    ranges = truth[:, 7:].reshape(-1, 2, cfg.n_anchors, 3)[..., 0]
    init = np.stack([multilaterate(ranges[:, k], anchors)[0] for k in range(2)], 1)
    default = max(p["num_threads"] for p in threadpoolctl.threadpool_info() if p["user_api"] == "blas")
    print(f"{platform.processor() or platform.machine()}, {os.cpu_count()} cores; BLAS default {default} threads; "
          f"{args.steps} steps")
    times: dict[int, list[float]] = {1: [], default: []}
    out = {}
    for r in range(args.repeats):
        for n in (1, default):
            with threadpoolctl.threadpool_limits(n, user_api="blas"):
                c0, t0 = time.process_time(), time.perf_counter()
                out[n] = graph_optimize(t, ranges, anchors, init, cfg=GOConfig())
                wall, cpu = time.perf_counter() - t0, time.process_time() - c0
            times[n].append(wall)
            print(f"repeat {r}: {n} BLAS thread(s) {wall:.2f} s wall, {cpu:.2f} s CPU")
    for n, ts in times.items():
        print(f"median, {n} BLAS thread(s): {statistics.median(ts):.2f} s")
    print(f"largest difference between the solutions: {np.abs(out[1] - out[default]).max():.2e} m")


if __name__ == "__main__":
    main()
