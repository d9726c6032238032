"""Timing of compiled calls, and the description of the machine they ran on.

:func:`timed` is the one timer of the benchmarks, the report and the
gradient check: an optional warm-up call (compilation), then the best of
``repeat`` calls, each blocked with ``jax.block_until_ready``, so a time is
the work done, not its dispatch.  :func:`machine` says where a figure was
measured; :func:`machine_text` is its one-line Markdown form.
"""
from __future__ import annotations

import os
import platform
import time

import jax
import numpy as np


def timed(fn, repeat=1, warmup=True):
    """``(result, best seconds)`` of ``fn()`` over ``repeat`` calls, each blocked on its result.

    ``warmup``: ``True`` calls ``fn()`` once first and waits for it (the
    compilation is not timed); ``False`` times from the first call (NumPy,
    or a function already compiled); a callable is called instead, for a
    cheaper call that compiles the same thing.  The result is the last
    timed call's.
    """
    if warmup is True:
        jax.block_until_ready(fn())
    elif warmup:
        jax.block_until_ready(warmup())
    best, out = np.inf, None
    for _ in range(max(repeat, 1)):
        t = time.perf_counter()
        out = jax.block_until_ready(fn())
        best = min(best, time.perf_counter() - t)
    return out, best


def machine() -> dict:
    """This machine: ``platform``, ``processor``, ``cpus``, ``python``, ``jax``, ``numpy``, ``devices``,
    ``device_kind`` and ``summary`` (one short line, e.g. for a plot's title)."""
    devices = jax.devices()
    return {"platform": platform.platform(), "processor": platform.processor() or platform.machine(),
            "cpus": os.cpu_count(), "python": platform.python_version(), "jax": jax.__version__,
            "numpy": np.__version__, "devices": [str(d) for d in devices], "device_kind": devices[0].device_kind,
            "summary": f"{os.cpu_count()} CPU cores, JAX {jax.__version__}, {devices[0].platform}"}


def machine_text(m) -> str:
    """``machine()`` as one Markdown sentence: processor, CPUs, platform, devices and versions."""
    return (f"Machine: {m['processor']}, {m['cpus']} CPUs, {m['platform']}; devices {', '.join(m['devices'])}; "
            f"JAX {m['jax']}, NumPy {m['numpy']}, Python {m['python']}.")
