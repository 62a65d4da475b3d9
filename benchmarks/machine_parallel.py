"""The machine's own parallel ceiling: the same DEM work in one process, then in W at once.

    python3 benchmarks/machine_parallel.py [--n 400] [--steps 20000] [--workers 2] [--reps 3]

Every process drives its own copy of one prepared sample for the same number of steps (no dask,
no store, no communication); the ratio of the per-process times, alone and W at once, is the
slow-down the machine itself puts on W concurrent DEM runs (shared caches, memory bandwidth, the
hypervisor). A farm's parallel efficiency on this machine cannot exceed 1 / that ratio.
Runs are interleaved (alone, together, alone, ...) and medians are printed.
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import statistics
import time


def _work(args):
    n, steps, barrier = args
    from worker import rve
    from worker.params import DemParams

    st, _ = rve.prepare(DemParams(n=n, seed=1)) if not hasattr(_work, "st") else (_work.st, None)
    F = st.F.copy()
    F[1, 1] *= 0.999
    rve.drive(st, F, nsteps=200)  # compile / warm
    if barrier is not None:
        barrier.wait()
    t0 = time.perf_counter()
    rve.drive(st, F, nsteps=steps, max_relax_steps=1)
    return time.perf_counter() - t0


def run(n: int, steps: int, workers: int) -> list[float]:
    ctx = mp.get_context("spawn")
    with ctx.Manager() as m:
        barrier = m.Barrier(workers) if workers > 1 else None
        with ctx.Pool(workers) as pool:
            return pool.map(_work, [(n, steps, barrier)] * workers)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--n", type=int, default=400)
    ap.add_argument("--steps", type=int, default=20000)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--reps", type=int, default=3)
    args = ap.parse_args()
    alone, together = [], []
    for _ in range(args.reps):
        alone += run(args.n, args.steps, 1)
        together += run(args.n, args.steps, args.workers)
        print(json.dumps({"alone_s": alone[-1], "together_s": together[-args.workers :]}), flush=True)
    a, t = statistics.median(alone), statistics.median(together)
    print(
        f"\nN = {args.n}, {args.steps} steps: alone {a:.2f} s, {args.workers} at once {t:.2f} s each: "
        f"slow-down {t / a:.2f}, efficiency ceiling {a / t:.2f}"
    )


if __name__ == "__main__":
    main()
