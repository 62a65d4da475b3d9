import contextlib
import os

# Numba's cache must be writable and numerics single-threaded (docs/design.md section 6).
os.environ.setdefault("NUMBA_CACHE_DIR", os.path.join(os.path.dirname(os.path.dirname(__file__)), ".numba_cache"))
for _var in ("NUMBA_NUM_THREADS", "OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import pytest


@pytest.fixture(scope="session")
def sample_cache(request):
    """Directory of cached prepared samples (pytest's cache, survives between runs)."""
    return request.config.cache.mkdir("rvefarm-samples")


@pytest.fixture(scope="session")
def prepared(sample_cache):
    """prepared(n, seed=1, **params) -> a prepared RVE state, computed once per parameter set."""
    from worker.io import cached_prepare
    from worker.params import DemParams

    memo = {}

    def get(n, seed=1, **kw):
        key = (n, seed, tuple(sorted(kw.items())))
        if key not in memo:
            memo[key] = cached_prepare(DemParams(n=n, seed=seed, **kw), sample_cache)[0]
        return memo[key].copy()

    return get


@pytest.fixture
def compressed(prepared):
    """compressed(mu, integrator=None) -> (a prepared 100-disc state with that friction and
    integrator, F of a 0.1 % axial compression): the relaxation tests' case."""
    import numpy as np

    def get(mu, integrator=None):
        st = prepared(100)
        st.params = st.params.replace(mu=mu, **({"integrator": integrator} if integrator else {}))
        F = np.eye(2)
        F[1, 1] = 1.0 - 1e-3
        return st, F

    return get


@contextlib.contextmanager
def _inproc_dask(n_workers: int):
    from distributed import Client, LocalCluster

    cluster = LocalCluster(n_workers=n_workers, threads_per_worker=1, processes=False, dashboard_address=None)
    client = Client(cluster)
    try:
        yield client
    finally:
        client.close()
        cluster.close()


@pytest.fixture(scope="session")
def inproc_dask():
    """inproc_dask(n) -> context manager of a client on an in-process LocalCluster of n
    single-threaded workers: the scheduler and the workers talk through inproc://, no network."""
    return _inproc_dask


def pytest_collection_modifyitems(config, items):
    """A test that starts a dask cluster is slow too: the fast tier (``-m "not slow"``, docs/testing.md)
    leaves out every test marked ``slow`` or ``distributed``."""
    for item in items:
        if item.get_closest_marker("distributed") is not None:
            item.add_marker(pytest.mark.slow)
