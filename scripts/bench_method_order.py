"""Per-frame cost of two evaluation methods on the same rendered frames, in both stepping orders.

``evaluate``'s ``run_job`` steps every method on each rendered frame in a fixed order, the full method
first. This prints each method's median ``step(frame)`` time in process CPU time (``time.process_time``:
all threads, no preemption by other jobs) with the pair stepped in one order and then the other, so the
cost of a method and the cost of being stepped first on a frame can be told apart.

    python scripts/bench_method_order.py --case undersized --seed 0 --frames 150 full no_crosscheck
"""

from __future__ import annotations

import argparse
import time


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("methods", nargs=2, help="two method names of evland3d.evaluation.suite.METHODS")
    ap.add_argument("--case", default="undersized")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--frames", type=int, default=150)
    args = ap.parse_args()

    time.perf_counter = time.process_time  # run_job times each step with perf_counter: count CPU time instead
    from evland3d.evaluation.suite import make_jobs, run_job

    spec = make_jobs([args.case], [args.seed], n_frames=args.frames, sensitivity_seeds=0)[0]
    by_name = {m["name"]: m for m in spec["methods"]}
    for order in (args.methods, args.methods[::-1]):
        spec["methods"] = [by_name[n] for n in order]
        rows = {r["method"]: r for r in run_job(spec)}
        cells = [f"{n} {rows[n]['step_ms_median']:.2f} ms ({rows[n]['frames']} frames)" for n in order]
        print(f"{args.case} seed {args.seed}, stepped first -> second: " + "  |  ".join(cells))


if __name__ == "__main__":
    main()
