"""The command lines' persistent compilation cache: a compiled runner is compiled once per machine.

Every compiled chunk runner of the 3D friction rule takes seconds to
compile, one per ensemble size, scene, rule and crop height; the main job
(``python -m calibrate fit``) compiles several (each ensemble size at full
height and cropped).  JAX's own persistent compilation cache
(``jax_compilation_cache_dir``) keeps every executable that took at least
``MIN_COMPILE_S`` to compile on disk, keyed by its program, the jaxlib
version, the device and the XLA flags, and a later process loads it
instead of compiling again, in a fraction of the time
(``docs/performance.md`` has the measurements).  A loaded executable is
the one that was compiled: results are the same bit for bit.

Only the command lines (:func:`jaxca.cli.run_main`) turn it on; a library
user calls :func:`enable` or sets ``jax_compilation_cache_dir`` themselves.

Where: the environment variable ``JAXCA_CACHE_DIR`` if set (``off``, ``0``
or empty: no cache), else a cache folder already given to JAX
(``JAX_COMPILATION_CACHE_DIR``), else ``$XDG_CACHE_HOME/jaxca/xla``, else
``~/.cache/jaxca/xla``.  The folder is capped at ``MAX_BYTES`` (JAX drops
the least recently used entries; that needs ``filelock``).  Nothing is
written until the first compilation, so a refused command writes nothing.
A folder that cannot be created or written is no error: the run goes on
without the cache, and the command line says so in one line after it has
finished (:data:`problem`).
"""
from __future__ import annotations

import os
import pathlib

import jax

ENV = "JAXCA_CACHE_DIR"
"""The environment variable that names the cache folder, or turns the cache off."""

OFF = ("", "0", "off", "none", "false", "no")
"""Values of :data:`ENV` that turn the cache off (case-insensitive)."""

MIN_COMPILE_S = 1.0
"""Executables that compiled faster than this are not stored (JAX's default)."""

MAX_BYTES = 1 << 30
"""Most bytes the cache folder may hold."""

problem: str | None = None
"""Why the last :func:`enable` left the cache off although it was asked for, in a few words, or ``None``."""


def cache_dir(environ=None) -> pathlib.Path | None:
    """The cache folder the environment asks for (module docstring), or ``None`` when it is turned off.

    ``ValueError`` for a path whose ``~user`` cannot be expanded.
    """
    env = os.environ if environ is None else environ
    value = env.get(ENV)
    if value is not None:
        if value.strip().lower() in OFF:
            return None
    elif jax.config.jax_compilation_cache_dir:
        value = jax.config.jax_compilation_cache_dir
    else:
        base = env.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
        return pathlib.Path(base) / "jaxca" / "xla"
    try:
        return pathlib.Path(value).expanduser()
    except RuntimeError as e:  # "~nosuchuser/x"
        raise ValueError(str(e)) from None


def _unwritable(path: pathlib.Path) -> str | None:
    """Why ``path`` cannot become a writable folder, or ``None``; looks without writing anything."""
    probe = path
    while not probe.exists():
        if probe.parent == probe:
            return "no existing parent folder"
        probe = probe.parent
    if not probe.is_dir():
        return f"{probe} is not a folder"
    if not os.access(probe, os.W_OK | os.X_OK):
        return f"{probe} is not writable"
    return None


def enable(path=None, environ=None) -> pathlib.Path | None:
    """Turn JAX's persistent compilation cache on at ``path`` (default :func:`cache_dir`); returns the folder.

    Returns ``None``, and changes nothing, when the cache is turned off, or
    when the folder could not be created or written (then :data:`problem`
    says why).  Never raises and writes nothing itself: JAX creates the
    folder at the first compilation.  Call it before the first compilation
    of the process.
    """
    global problem
    problem = None
    try:
        path = cache_dir(environ) if path is None else pathlib.Path(path).expanduser()
    except (ValueError, RuntimeError) as e:
        problem = str(e)
        return None
    if path is None:
        return None
    why = _unwritable(path)
    if why is not None:
        problem = f"{path}: {why}"
        return None
    jax.config.update("jax_compilation_cache_dir", str(path))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", MIN_COMPILE_S)
    jax.config.update("jax_compilation_cache_max_size", MAX_BYTES)
    return path
