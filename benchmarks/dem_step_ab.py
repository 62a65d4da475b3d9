"""A/B timing of the DEM kernels between two checkouts (same bits, same speed?).

One 400-disc sample prepared (Verlet + FIRE, the defaults), driven by 1e-3 and relaxed
(FIRE), then 20000 Verlet drive steps: inner seconds and the final state's hash. Run it
alternately from two checkouts, each with its own numba cache, after one untimed run each
(the compile), with OLD the path of the other checkout::

    for i in 1 2 3 4 5; do for d in "$OLD" .; do
        NUMBA_CACHE_DIR=$d/.numba_cache PYTHONPATH=$d python3 benchmarks/dem_step_ab.py
    done; done

Equal hashes say the two give the same bits; the pair-by-pair ratios of the timings say the
speed (docs/benchmarks.md, "Kernel arguments").
"""

import time

import numpy as np

from worker import rve
from worker.params import DemParams

p = DemParams(n=400, seed=3)
t0 = time.perf_counter()
st, _ = rve.prepare(p)
t1 = time.perf_counter()
F = np.array([[1.0, 1e-3], [0.0, 0.999]])
r = rve.drive(st, F, relax_fire=True)
t2 = time.perf_counter()
st2, info = rve.advance(r.state, {"xx": 1.0, "yy": 0.99, "xy": 2e-3, "yx": 0.0}, 20000)
t3 = time.perf_counter()
print(f"prep {t1 - t0:.3f} drive+relax {t2 - t1:.3f} advance20k {t3 - t2:.3f} hash {st2.content_hash()[:16]}")
