"""The command lines' persistent compilation cache: a compiled runner is compiled once per machine.

Every compiled chunk runner of the 3D friction rule takes about 7 s to
compile on this project's 2-core CPU, one per ensemble size, scene and
rule; the main job (``python -m calibrate fit``) compiles three, about
20 s of its run.  JAX's own persistent compilation cache
(``jax_compilation_cache_dir``) keeps every compiled executable that took
at least ``MIN_COMPILE_S`` to compile on disk, keyed by its program, the
jaxlib version, the device and the XLA flags, and a later process loads it
instead of compiling again (about 1.5 s instead of 7 s for a 3D runner).
A loaded executable is the one that was compiled: results are the same
bit for bit.

Only the command lines (:func:`jaxca.cli.run_main`) turn it on; a library
user calls :func:`enable` or sets ``jax_compilation_cache_dir`` themselves.

Where: the environment variable ``JAXCA_CACHE_DIR`` if set (``off``, ``0``
or empty: no cache), else ``$XDG_CACHE_HOME/jaxca/xla``, else
``~/.cache/jaxca/xla``.  The folder is capped at ``MAX_BYTES`` (JAX drops
the least recently used entries).  A folder that cannot be created or
written costs one line on stderr and the run goes on without the cache:
a cache never stops a job.
"""
from __future__ import annotations

import os
import pathlib
import sys
import tempfile

import jax

ENV = "JAXCA_CACHE_DIR"
"""The environment variable that names the cache folder, or turns the cache off."""

OFF = ("", "0", "off", "none", "false", "no")
"""Values of :data:`ENV` that turn the cache off (case-insensitive)."""

MIN_COMPILE_S = 1.0
"""Executables that compiled faster than this are not stored (JAX's default)."""

MAX_BYTES = 1 << 30
"""Most bytes the cache folder may hold."""


def cache_dir(environ=None) -> pathlib.Path | None:
    """The cache folder the environment asks for (module docstring), or ``None`` when it is turned off."""
    env = os.environ if environ is None else environ
    value = env.get(ENV)
    if value is not None:
        return None if value.strip().lower() in OFF else pathlib.Path(value).expanduser()
    base = env.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return pathlib.Path(base) / "jaxca" / "xla"


def _writable(path: pathlib.Path) -> str | None:
    """``None`` if ``path`` is (or can be made) a writable folder, else why not, in a few words."""
    try:
        path.mkdir(parents=True, exist_ok=True)
        with tempfile.NamedTemporaryFile(dir=path, prefix=".probe-"):
            pass
    except OSError as e:
        return e.strerror or type(e).__name__
    return None


def enable(path=None, environ=None) -> pathlib.Path | None:
    """Turn JAX's persistent compilation cache on at ``path`` (default :func:`cache_dir`); returns the folder used.

    Returns ``None``, and changes nothing, when the cache is turned off or
    the folder cannot be written (then one line on stderr says so).  Call it
    before the first compilation of the process.
    """
    path = cache_dir(environ) if path is None else pathlib.Path(path).expanduser()
    if path is None:
        return None
    why = _writable(path)
    if why is not None:
        print(f"note: no compilation cache ({path}: {why}; set {ENV}=off to silence this)", file=sys.stderr)
        return None
    jax.config.update("jax_compilation_cache_dir", str(path))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", MIN_COMPILE_S)
    jax.config.update("jax_compilation_cache_max_size", MAX_BYTES)
    return path
