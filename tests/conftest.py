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
