"""A fit's checkpoint: one ``.npz`` written atomically after every iteration, read back only by the same fit.

Fields: ``theta`` (the solver's point, float32 ``(n,)``), ``s0``, ``s1``, ...
(the leaves of its optax state), ``iteration`` (rows done), ``history``
(their losses), ``trajectory`` (``TraceRow.flat()`` per row), ``edge``
(edge-hit fractions), ``times`` (cumulative wall time) and ``settings``
(JSON: what the fit was run with; a resume must match it).
"""
from __future__ import annotations

import json
import os
import zipfile

import jax
import numpy as np

from calibrate.fit.result import TraceRow

__all__ = ["load_checkpoint", "save_checkpoint", "saved_iterations"]


def save_checkpoint(path, theta, state, rows, times, settings):
    """Write atomically (a temporary file, then a rename): a killed run never leaves half a checkpoint."""
    leaves = jax.tree_util.tree_leaves(state)
    tmp = f"{path}.tmp.npz"
    np.savez(tmp, theta=theta, history=np.asarray([r.loss for r in rows]), iteration=len(rows),
             settings=json.dumps(settings), trajectory=np.asarray([r.flat() for r in rows]),
             times=np.asarray(times), edge=np.asarray([r.edge_hit for r in rows]),
             **{f"s{i}": np.asarray(leaf) for i, leaf in enumerate(leaves)})
    os.replace(tmp, path)


def load_checkpoint(path, settings, state, names):
    """Read a checkpoint written by :func:`save_checkpoint` with the same ``settings``; clear errors otherwise.

    ``state``: a fresh optimizer state, the template of the saved one.
    Returns ``(theta, optimizer state, rows, iteration, times)``.
    """
    try:
        with np.load(path) as ck:
            d = {k: ck[k] for k in ("settings", "theta", "history", "iteration", "trajectory", "times", "edge")}
            leaves, treedef = jax.tree_util.tree_flatten(state)
            slots = [ck[f"s{i}"] for i in range(len(leaves))]
    except (KeyError, zipfile.BadZipFile, EOFError, ValueError, OSError) as e:
        raise ValueError(f"checkpoint {path} is unreadable or from an older version ({e}); rerun without --resume")
    try:
        saved = json.loads(str(d["settings"]))
    except json.JSONDecodeError:
        raise ValueError(f"checkpoint {path}: its settings are not valid JSON (the file was edited or damaged);"
                         " rerun without --resume") from None
    _check_fields(path, d, leaves, slots, len(names))
    if saved != settings:
        diff = sorted(k for k in set(saved) | set(settings) if saved.get(k) != settings.get(k))
        raise ValueError(f"checkpoint {path} was written by a different fit (differs in {', '.join(diff)});"
                         " rerun without --resume or with the same settings")
    rows = [TraceRow.from_flat(row, names, h, e) for row, h, e in
            zip(d["trajectory"].tolist(), d["history"].tolist(), d["edge"].tolist())]
    return d["theta"], treedef.unflatten(slots), rows, int(d["iteration"]), d["times"].tolist()


def _check_fields(path, d, leaves, slots, n_names):
    """Every field of a checkpoint has the shape and dtype :func:`save_checkpoint` writes; ``ValueError`` else."""
    def bad(what):
        return ValueError(f"checkpoint {path}: {what} (the file was edited or damaged); rerun without --resume")

    it = d["iteration"]
    if it.shape != () or not np.issubdtype(it.dtype, np.integer) or int(it) < 0:
        raise bad(f"iteration must be an integer >= 0, got {it!r}")
    k = int(it)
    want = {"theta": (n_names,), "history": (k,), "edge": (k,), "times": (k,), "trajectory": (k, n_names + 3)}
    for name, shape in want.items():
        a = d[name]
        if name == "trajectory" and k == 0 and a.size == 0:
            continue  # an empty list of rows saves as shape (0,)
        if a.shape != shape or not np.issubdtype(a.dtype, np.floating if name != "edge" else np.number):
            raise bad(f"{name} has shape {a.shape} and dtype {a.dtype}, expected {shape} of numbers")
    if not np.all(np.isfinite(d["theta"])):
        raise bad("theta is not finite")
    for i, (leaf, slot) in enumerate(zip(leaves, slots)):
        ref = np.asarray(leaf)
        if slot.shape != ref.shape or slot.dtype != ref.dtype:
            raise bad(f"optimizer slot s{i} has shape {slot.shape} and dtype {slot.dtype}, expected {ref.shape}"
                      f" of {ref.dtype}")


def saved_iterations(checkpoint) -> int | None:
    """The iteration count a checkpoint holds (``None`` if there is none or it cannot be read)."""
    if checkpoint is None or not os.path.exists(checkpoint):
        return None
    try:
        with np.load(checkpoint) as ck:
            return int(ck["iteration"])
    except Exception:  # unreadable: load_checkpoint reports it
        return None
