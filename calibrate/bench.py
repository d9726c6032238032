"""The main job timed end to end: ``python -m calibrate bench [--json] [--quick] [--out DIR]``.

The main job is ``python -m calibrate fit`` with its defaults (the 3D
Gauss-Newton fit of the rice pipe).  It runs in a fresh process, so the
time includes the interpreter's start-up and the imports, twice: first on
an empty compilation cache (a machine's first run: every runner compiled),
then on the cache the first run filled (:mod:`jaxca.compile_cache`, every
later run).  Both runs must find the same mu (a cached executable is the
compiled one).  From the fit's own ``fit.json`` the wall time is split into
start-up and imports, the first iteration (compilation included), all
iterations and the final validation.

``--quick`` times a small fit instead (:data:`QUICK_FIT`, seconds), so a
test can run the harness.  The CA's own figures (cells per second against
NumPy) are ``python -m jaxca bench`` (:mod:`jaxca.bench`).
"""
from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
import time

from jaxca.timing import machine, machine_text

MAIN_JOB = ("fit",)
"""The main job's arguments to ``python -m calibrate``: every default."""
QUICK_FIT = ("fit", "--small", "--dim", "2", "--iters", "1", "--seeds", "4", "--validate-seeds", "8")
"""``--quick``: one Gauss-Newton iteration on the small 2D cylinder."""


def main_job_once(cache, args=MAIN_JOB) -> dict:
    """One ``python -m calibrate <args>`` in a fresh process with the compilation cache at ``cache``: its figures.

    ``wall_s`` end to end and, from its fit.json, ``fit_wall_s``,
    ``startup_and_import_s`` (the difference), ``first_iteration_s``,
    ``iterations_s`` (all of them), ``validation_s``, ``iterations`` and
    the fitted ``mu``; seconds.
    """
    with tempfile.TemporaryDirectory() as d:
        t = time.perf_counter()
        proc = subprocess.run([sys.executable, "-m", "calibrate", *args, "--out", d, "--quiet"],
                              capture_output=True, text=True, env=dict(os.environ, JAXCA_CACHE_DIR=cache))
        wall = time.perf_counter() - t
        if proc.returncode != 0:
            raise RuntimeError(f"the main job failed: {proc.stderr.strip()[-500:]}")
        with open(os.path.join(d, "fit.json")) as fh:
            fit = json.load(fh)
    its = fit.get("iteration_wall_s") or []
    return {"wall_s": wall, "fit_wall_s": fit["wall_s"], "startup_and_import_s": wall - fit["wall_s"],
            "first_iteration_s": its[0] if its else None, "iterations_s": its[-1] if its else None,
            "validation_s": fit["wall_s"] - its[-1] if its else None, "iterations": fit.get("iterations"),
            "mu": fit.get("mu")}


def main_job_case(args=MAIN_JOB, say=print) -> dict:
    """The main job on an empty, then on a warm compilation cache (module docstring).

    The top-level figures are the first run's (:func:`main_job_once`);
    ``warm`` holds the second's.
    """
    with tempfile.TemporaryDirectory() as cache:
        cold = main_job_once(cache, args)
        warm = main_job_once(cache, args)
    if warm["mu"] != cold["mu"]:
        raise RuntimeError(f"the main job found {warm['mu']} on a warm cache but {cold['mu']} on an empty one")
    out = {"name": "main-job", "command": " ".join(("python -m calibrate", *args)), **cold, "warm": warm}
    say(f"  main job: {cold['wall_s']:.1f} s end to end (fit {cold['fit_wall_s']:.1f} s; first iteration, with "
        f"compilation, {cold['first_iteration_s']:.1f} s; validation {cold['validation_s']:.1f} s); "
        f"{warm['wall_s']:.1f} s on a warm compilation cache")
    return out


def run_bench(quick=False, progress=True) -> dict:
    """The main job (``quick``: :data:`QUICK_FIT`) twice; the JSON-ready dict: ``machine``, ``main_job``, ``wall_s``."""
    say = (lambda s: print(s, file=sys.stderr, flush=True)) if progress else (lambda s: None)
    t0 = time.perf_counter()
    args = QUICK_FIT if quick else MAIN_JOB
    say(f"main job (python -m calibrate {' '.join(args)}, fresh processes, an empty then a warm compilation cache):")
    rep = {"machine": machine(), "quick": quick, "main_job": main_job_case(args, say)}
    rep["wall_s"] = time.perf_counter() - t0
    return rep


def markdown(rep) -> str:
    """The bench as Markdown: the machine and the main job's times."""
    j = rep["main_job"]
    lines = [machine_text(rep["machine"]) + (" Quick run." if rep["quick"] else ""), "",
             f"Main job (`{j['command']}`): {j['wall_s']:.1f} s end to end: start-up and imports "
             f"{j['startup_and_import_s']:.1f} s, first iteration (compilation included) "
             f"{j['first_iteration_s']:.1f} s, all {j['iterations']} iterations {j['iterations_s']:.1f} s, "
             f"validation {j['validation_s']:.1f} s (compiling every runner: an empty compilation cache)."
             f" Again with the compilation cache the first run filled: {j['warm']['wall_s']:.1f} s (first "
             f"iteration {j['warm']['first_iteration_s']:.1f} s, validation {j['warm']['validation_s']:.1f} s),"
             " the same mu.",
             f"\nBench wall time {rep['wall_s']:.0f} s."]
    return "\n".join(lines) + "\n"
