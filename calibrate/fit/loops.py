"""The two fitting loops: one optax loop for the gradient methods, one ask/tell loop for the gradient-free ones.

* :func:`adam_loop` (``relaxed``, ``score``): optax Adam on unbounded
  coordinates ``theta``, the coefficients being ``mu = lo + (hi - lo)
  sigmoid(theta)`` (:func:`to_mu`, differentiated by ``jax.vjp``); the
  gradient clipped to norm 1; tau annealed by an optax schedule; the state
  checkpointed after every iteration and resumable bit for bit.
* :func:`ask_tell_loop` (``grid``, ``cma``): each round asks for candidates,
  judges them all in one compiled exact-CA ensemble (common random numbers;
  a crest at the domain edge is no fit), tells the losses back, and keeps the
  best point so far.

Both record one :class:`TraceRow` per iteration; :mod:`calibrate.fit` turns
them into a :class:`calibrate.fit.result.FitResult`.
"""
from __future__ import annotations

import json
import os
import sys
import time
import zipfile
from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax

from calibrate.judge import crest_at
from calibrate.loss import loss
from jaxca.coefficients import Friction

BOUNDS = {"mu_grain": (0.1, 1.5), "mu_floor": (0.1, 1.5), "mu_wall": (0.1, 1.5)}
"""Box the fit searches, per coefficient (the range of the paper's Table 4
and of granular friction in general; below 0.1 the pile runs away)."""


class TraceRow(NamedTuple):
    """One iteration of a fit: the point, the temperature and the crest its loss was taken on."""

    mu: dict  # the fitted coefficients, in the fit's order
    tau: float  # 0.0 for the gradient-free methods
    width_mm: float
    height_mm: float
    loss: float  # the loss the search saw (best so far for grid and cma)
    edge_hit: float = 0.0  # fraction of the exact check's members at the domain edge

    def flat(self) -> list:
        """The row as the JSON and the checkpoint keep it: ``[mu..., tau, width_mm, height_mm]``."""
        return [*self.mu.values(), self.tau, self.width_mm, self.height_mm]

    @classmethod
    def from_flat(cls, row, names, loss, edge_hit):
        n = len(names)
        return cls(dict(zip(names, row[:n])), row[n], row[n + 1], row[n + 2], loss, edge_hit)


def as_friction(mus) -> Friction:
    """A list of coefficient dicts (``disorder`` the width sigma) as one batched :class:`jaxca.Friction`."""
    return Friction.stack([Friction(**{("sigma" if k == "disorder" else k): v for k, v in m.items()}) for m in mus])


def to_mu(theta, names) -> dict:
    """Bounded coefficients ``mu = lo + (hi - lo) sigmoid(theta)``: jnp on jax arrays (differentiable), else numpy."""
    xp = jnp if isinstance(theta, jax.Array) else np
    return {n: BOUNDS[n][0] + (BOUNDS[n][1] - BOUNDS[n][0]) / (1 + xp.exp(-theta[i])) for i, n in enumerate(names)}


def from_mu(mu, names) -> np.ndarray:
    """The inverse of :func:`to_mu` (clipped a little inside the box)."""
    out = []
    for n in names:
        lo, hi = BOUNDS[n]
        f = np.clip((mu[n] - lo) / (hi - lo), 1e-4, 1 - 1e-4)
        out.append(np.log(f / (1 - f)))
    return np.array(out)


def _say(progress, text):
    if progress:
        print(text, file=sys.stderr)


def _mu_text(mu, names):
    return ", ".join(f"{n}={mu[n]:.4f}" for n in names)


# ------------------------------------------------------------------ gradient methods

class AdamRun(NamedTuple):
    mu: dict  # all coefficients at the last iterate (the fitted ones bounded)
    rows: list  # TraceRow per iteration, resumed ones included
    first: int  # the iteration this run started at (> 0 when resumed)
    times: list  # cumulative wall time after each iteration (a resumed run continues the saved clock)


def tau_schedule(tau, iters):
    """Geometric annealing from ``tau[0]`` to ``tau[1]`` over ``iters`` iterations, as an optax schedule."""
    return optax.exponential_decay(float(tau[0]), transition_steps=max(iters - 1, 1),
                                   decay_rate=float(tau[1]) / float(tau[0]))


def adam_loop(method, estimate: Callable, names, base, *, iters, lr, tau, checkpoint, resume, progress, label,
              settings=None) -> AdamRun:
    """The optax loop of the gradient methods.

    ``estimate(mu, tau, k)`` returns ``{"grad": {name: dL/dmu}, "loss",
    "width_mm", "height_mm"}`` (and optionally ``edge_hit``) at iteration
    ``k``.  The coefficients are bounded by :data:`BOUNDS` through
    :func:`to_mu`, whose ``jax.vjp`` carries the gradient to ``theta``; the
    gradient is clipped to norm 1 (a non-finite one counts as 0 and is
    reported), tau follows :func:`tau_schedule`, and the state is saved
    atomically to ``checkpoint`` after every iteration.  ``resume`` carries
    on from it, only if it was written with the same settings (method,
    coefficients, start, lr, tau and the caller's ``settings``) and the new
    ``iters`` keeps the tau schedule of the iterations already done (any
    ``iters`` when tau is constant).
    """
    opt = optax.chain(optax.clip_by_global_norm(1.0), optax.adam(lr))
    theta = from_mu(base, names).astype(np.float32)
    state = opt.init(theta)
    rows, first, times = [], 0, []
    settings = {"method": method, "names": list(names), "start": {k: float(v) for k, v in base.items()},
                "lr": float(lr), "tau": [float(t) for t in tau], **(settings or {})}
    schedule = tau_schedule(tau, iters)
    if resume and checkpoint is not None:
        if os.path.exists(checkpoint):
            theta, state, rows, first, times = _load_checkpoint(checkpoint, settings, state, names)
            planned = [float(schedule(k)) for k in range(first)]
            if not np.allclose([r.tau for r in rows], planned, rtol=1e-6):
                raise ValueError(f"resuming with {iters} iterations changes the tau schedule of the {first} done;"
                                 " keep --iters, or use a constant tau")
        else:
            _say(progress, f"note: no checkpoint at {checkpoint}; starting a new fit")
    t0 = time.perf_counter() - (times[-1] if times else 0.0)
    bad = 0
    for k in range(first, iters):
        tau_k = float(schedule(k))
        fitted, pullback = jax.vjp(lambda th: to_mu(th, names), jnp.asarray(theta))
        mu = dict(base, **{n: float(v) for n, v in fitted.items()})
        r = estimate(mu, tau_k, k)
        (g,) = pullback({n: jnp.float32(r["grad"][n]) for n in names})
        g = np.asarray(g)
        if not np.all(np.isfinite(g)):
            bad += 1
        g = np.where(np.isfinite(g), g, 0.0).astype(np.float32)
        updates, state = opt.update(g, state, theta)
        theta = np.asarray(optax.apply_updates(theta, updates))
        rows.append(TraceRow({n: mu[n] for n in names}, tau_k, r["width_mm"], r["height_mm"], float(r["loss"]),
                             float(r.get("edge_hit", 0.0))))
        times.append(time.perf_counter() - t0)
        _say(progress, f"iter {k + 1}/{iters}: loss {r['loss']:.5f} ({label} crest {r['width_mm']:.1f} x"
                       f" {r['height_mm']:.1f} mm) at {_mu_text(mu, names)}, tau {tau_k:.3g},"
                       f" {time.perf_counter() - t0:.1f} s")
        if checkpoint is not None:
            _save_checkpoint(checkpoint, theta, state, rows, times, settings)
    if bad:
        print(f"warning: {bad} of {iters - first} gradients were not finite and were taken as 0", file=sys.stderr)
    mu = dict(base, **{n: float(v) for n, v in to_mu(jnp.asarray(theta), names).items()})
    return AdamRun(mu, rows, first, times)


def _save_checkpoint(path, theta, state, rows, times, settings):
    """Write atomically (a temporary file, then a rename): a killed run never leaves half a checkpoint."""
    leaves = jax.tree_util.tree_leaves(state)
    tmp = f"{path}.tmp.npz"
    np.savez(tmp, theta=theta, history=np.asarray([r.loss for r in rows]), iteration=len(rows),
             settings=json.dumps(settings), trajectory=np.asarray([r.flat() for r in rows]),
             times=np.asarray(times), edge=np.asarray([r.edge_hit for r in rows]),
             **{f"s{i}": np.asarray(leaf) for i, leaf in enumerate(leaves)})
    os.replace(tmp, path)


def _load_checkpoint(path, settings, state, names):
    """Read a checkpoint written by :func:`adam_loop` with the same ``settings``; clear errors otherwise.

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
    """Every field of a checkpoint has the shape and dtype :func:`_save_checkpoint` writes; ``ValueError`` else."""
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
    except Exception:  # unreadable: _load_checkpoint reports it
        return None


# ------------------------------------------------------------------ gradient-free methods

class Search(NamedTuple):
    best: TraceRow  # the best point of all rounds (mu: every coefficient)
    rows: list  # TraceRow per round: the best point so far
    times: list  # cumulative wall time after each round
    calls: int  # compiled ensemble runs
    members: int  # ensemble members run
    cum_members: list  # members run by the end of each round


def ask_tell_loop(ask: Callable, tell: Callable, rounds, names, *, target, seeds, seed, scene, progress,
                  label) -> Search:
    """The loop of the gradient-free methods, on the exact CA.

    ``ask(r) -> (candidates, x)``: the round's coefficient dicts (every
    coefficient) and whatever ``tell`` needs back; ``tell(r, x, losses, ev,
    best)`` with the candidates' losses (inf at the domain edge), the exact
    ensemble's crests ``ev`` (:func:`calibrate.judge.crest_at`) and the best
    :class:`TraceRow` so far.  A tie keeps the later point.
    """
    t0 = time.perf_counter()
    best, rows, times, members, cum = None, [], [], 0, []
    for r in range(rounds):
        cands, x = ask(r)
        ev = crest_at(as_friction(cands), seeds=seeds, seed=seed, scene=scene, stop_at_edge=True)
        members += ev["members"]
        cum.append(members)
        ls = np.where(ev["edge_hit"] > 0, np.inf, loss(ev["width_mm"], ev["height_mm"], target))
        i = int(np.argmin(ls))
        if best is None or ls[i] <= best.loss:
            best = TraceRow(cands[i], 0.0, float(ev["width_mm"][i]), float(ev["height_mm"][i]), float(ls[i]))
        tell(r, x, ls, ev, best)
        rows.append(best._replace(mu={n: float(best.mu[n]) for n in names}))
        times.append(time.perf_counter() - t0)
        _say(progress, f"{label} {r + 1}/{rounds}: {len(cands)} x {seeds} seeds, best loss {best.loss:.5f} at"
                       f" {_mu_text(best.mu, names)} ({best.width_mm:.1f} x {best.height_mm:.1f} mm),"
                       f" {time.perf_counter() - t0:.1f} s")
    return Search(best, rows, times, rounds, members, cum)
