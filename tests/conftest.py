import os

# Tests run on the CPU with float32 defaults; keep XLA to the machine's cores.
os.environ.setdefault("JAX_PLATFORMS", "cpu")
# No persistent compilation cache in tests (jaxca.compile_cache): every run compiles, as CI's clean clone does,
# and the tests' command lines (in this process and in subprocesses) write nothing outside their folders.
os.environ["JAXCA_CACHE_DIR"] = "off"

import numpy as np  # noqa: E402
import pytest  # noqa: E402


@pytest.fixture
def rng():
    return np.random.default_rng(12345)


@pytest.fixture
def compiles_once():
    """``check(scene, rule, frictions, **simulate_kwargs)``: every coefficient set runs on one compilation.

    The scene must be one no other test runs, so that its runner starts with no compilation; the check
    fails if any set (other values, other shapes of a field) compiles the runner again.
    """
    from jaxca import engine, simulate

    def check(scene, rule, frictions, **kw):
        run = engine.dense_runner(scene, rule)
        for friction in frictions:
            simulate(scene, rule, seeds=2, params={"friction": friction}, **kw)
        assert run._cache_size() == 1

    return check
