"""Fitting friction coefficients to a measured crest.

Loss (relative errors, paper Table 3 target by default)::

    L(mu) = w_W ((W(mu) - W*) / W*)^2 + w_H ((H(mu) - H*) / H*)^2

with W, H the crest width and height in mm.

Methods:

* ``score`` -- optax Adam on the score-function gradient of
  :mod:`calibrate.score` (the exact lattice with random friction decisions
  at temperature tau, annealed), coefficients bounded by a sigmoid, the
  gradient clipped, the state checkpointed for ``--resume``;
* ``grid`` -- the gradient-free baseline: evaluate the exact CA on a grid of
  the fitted coefficients (all points in one compiled ensemble, common random
  numbers), then refine a finer grid around the best point, ``rounds``
  times.  Every evaluation is an exact-CA ensemble, so the loss surface it
  draws is the true one.

Every fit ends with the exact CA at the fitted mu on a fresh ensemble
(``validate_seeds``, 256 by default, other seeds than the fit used); that
crest, with its standard error, is the reported result.
"""
from __future__ import annotations

import itertools
import sys
import time
from dataclasses import dataclass

import numpy as np

from calibrate.exact import crest_at
from calibrate.targets import EXPERIMENT, Target
from jaxca.rules.friction import MEASURED_MU, check_mu

BOUNDS = {"mu_grain": (0.1, 1.5), "mu_floor": (0.1, 1.5), "mu_wall": (0.1, 1.5)}
"""Box the fit searches, per coefficient (the range of the paper's Table 4
and of granular friction in general; below 0.1 the pile runs away)."""


def loss(width_mm, height_mm, target: Target = EXPERIMENT):
    """Weighted squared relative errors (see module docstring); works on arrays."""
    ew = (np.asarray(width_mm) - target.width_mm) / target.width_mm
    eh = (np.asarray(height_mm) - target.height_mm) / target.height_mm
    return target.width_weight * ew**2 + target.height_weight * eh**2


@dataclass
class FitResult:
    method: str
    mu: dict
    exact: dict
    loss: float
    loss_history: list
    iterations: int
    simulator_calls: int
    members: int
    wall_s: float
    grid: dict

    def to_json(self) -> dict:
        return {
            "method": self.method, "mu": self.mu, "exact": self.exact, "loss": self.loss,
            "loss_history": self.loss_history, "iterations": self.iterations,
            "simulator_calls": self.simulator_calls, "ensemble_members": self.members, "wall_s": self.wall_s,
            "grid": self.grid,
        }


def _check_names(names):
    if not names:
        raise ValueError("nothing to fit: give at least one of mu_grain, mu_floor, mu_wall")
    for n in names:
        if n not in BOUNDS:
            raise ValueError(f"cannot fit {n!r}; choose from {sorted(BOUNDS)}")
    if len(set(names)) != len(names):
        raise ValueError(f"repeated coefficient in {names}")
    if "mu_wall" in names:
        raise ValueError("mu_wall has no effect on the cylinder once the pipe is lifted (no walls)")


def grid_fit(target: Target = EXPERIMENT, names=("mu_grain", "mu_floor"), *, start=None, points=7, rounds=3,
             seeds=32, validate_seeds=256, seed=0, scene=None, progress=True) -> FitResult:
    """Gradient-free fit on the exact CA: coarse grid, then ``rounds`` of refinement.

    Args:
      target: the crest to match.
      names: coefficients to fit; the others stay at ``start`` (default: the
        paper's measured values).
      points: grid points per coefficient per round.
      seeds: ensemble size per grid point during the search.
      validate_seeds: ensemble size of the final exact check (fresh seeds).
      scene: the cylinder scene (default :func:`calibrate.exact.default_scene`).
    """
    names = tuple(names)
    _check_names(names)
    for n, v in {"points": points, "rounds": rounds, "seeds": seeds, "validate_seeds": validate_seeds}.items():
        if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < (2 if n == "points" else 1):
            raise ValueError(f"{n} must be an integer >= {2 if n == 'points' else 1}, got {v!r}")
    base = dict(MEASURED_MU, **(start or {}))
    for k, v in base.items():
        check_mu(k, v)
    t0 = time.perf_counter()
    lo = {n: BOUNDS[n][0] for n in names}
    hi = {n: BOUNDS[n][1] for n in names}
    history, calls, members, best, grid_record = [], 0, 0, None, None
    for r in range(rounds):
        axes = [np.linspace(lo[n], hi[n], points) for n in names]
        cands = [dict(base, **dict(zip(names, pt))) for pt in itertools.product(*axes)]
        ev = crest_at(cands, seeds=seeds, seed=seed, scene=scene)
        calls += 1
        members += ev["members"]
        l = loss(ev["width_mm"], ev["height_mm"], target)
        l = np.where(ev["edge_hit"] > 0, np.inf, l)  # a crest that ran off the domain is no fit
        i = int(np.argmin(l))
        if best is None or l[i] <= best[0]:
            best = (float(l[i]), cands[i], ev["width_mm"][i], ev["height_mm"][i])
        history.append(best[0])
        if r == 0:
            grid_record = {"names": list(names), "axes": [a.tolist() for a in axes],
                           "loss": l.reshape([points] * len(names)).tolist(),
                           "width_mm": ev["width_mm"].reshape([points] * len(names)).tolist(),
                           "height_mm": ev["height_mm"].reshape([points] * len(names)).tolist()}
        if progress:
            mu_txt = ", ".join(f"{n}={best[1][n]:.4f}" for n in names)
            print(f"round {r + 1}/{rounds}: {len(cands)} points x {seeds} seeds, best loss {best[0]:.5f}"
                  f" at {mu_txt} ({best[2]:.1f} x {best[3]:.1f} mm), {time.perf_counter() - t0:.1f} s",
                  file=sys.stderr)
        for j, n in enumerate(names):  # shrink the box around the best point
            step = (hi[n] - lo[n]) / (points - 1)
            c = best[1][n]
            lo[n], hi[n] = max(BOUNDS[n][0], c - step), min(BOUNDS[n][1], c + step)
    mu = {n: float(best[1][n]) for n in ("mu_grain", "mu_floor", "mu_wall")}
    exact, final_loss = validate(mu, target, validate_seeds, seed, scene)
    return FitResult("grid", mu, exact, final_loss, history, rounds, calls + 1, members + validate_seeds,
                     time.perf_counter() - t0, grid_record)


def validate(mu, target, validate_seeds, seed, scene):
    """The reported result of every fit: the exact CA at ``mu`` on fresh seeds.

    Returns ``(exact, loss)`` where ``exact`` holds ``width_mm`` and
    ``height_mm`` (``mean``, ``sem``), ``seeds``, ``edge_hit_fraction``,
    ``settled_fraction`` and ``error_mm`` against the target.
    """
    check = crest_at([mu], seeds=validate_seeds, seed=seed + 1, scene=scene)
    exact = {
        "width_mm": {"mean": float(check["width_mm"][0]), "sem": float(check["width_sem"][0])},
        "height_mm": {"mean": float(check["height_mm"][0]), "sem": float(check["height_sem"][0])},
        "seeds": validate_seeds,
        "edge_hit_fraction": float(check["edge_hit"][0]),
        "settled_fraction": float(check["settled"][0]),
        "error_mm": {"width": float(check["width_mm"][0] - target.width_mm),
                     "height": float(check["height_mm"][0] - target.height_mm)},
    }
    return exact, float(loss(check["width_mm"][0], check["height_mm"][0], target))


def plot_fit(result: FitResult, target: Target, path):
    """Loss landscape of the first round (2 coefficients) and the fitted crest beside the target."""
    from jaxca.plotting import plt

    g = result.grid
    two = len(g["names"]) == 2 and len(g["axes"]) == 2
    fig, axes = plt.subplots(1, 2 if two else 1, figsize=(11 if two else 5.5, 4.2), constrained_layout=True,
                             squeeze=False)
    ax = axes[0, 0]
    if two:
        x, y = g["axes"]
        im = ax.pcolormesh(x, y, np.log10(np.asarray(g["loss"]).T + 1e-6), shading="nearest", cmap="viridis")
        fig.colorbar(im, ax=ax, label="log10 loss (exact CA)")
        ax.plot(result.mu[g["names"][0]], result.mu[g["names"][1]], "r*", ms=14, label="fit")
        ax.plot(MEASURED_MU[g["names"][0]], MEASURED_MU[g["names"][1]], "wo", ms=7, label="measured (Table 4)")
        ax.set_xlabel(g["names"][0])
        ax.set_ylabel(g["names"][1])
        ax.legend(fontsize=8)
        ax.set_title("loss landscape, first grid")
        ax = axes[0, 1]
    else:
        fig.clf()
        axes = fig.subplots(1, 2, squeeze=False)
        axes[0, 0].semilogy(np.arange(1, len(result.loss_history) + 1), result.loss_history, "o-")
        axes[0, 0].set_xlabel("iteration")
        axes[0, 0].set_ylabel("loss")
        axes[0, 0].set_title(f"{result.method} fit")
        axes[0, 0].grid(alpha=0.3)
        ax = axes[0, 1]
    w, h = result.exact["width_mm"], result.exact["height_mm"]
    ax.errorbar([w["mean"]], [h["mean"]], xerr=[2 * w["sem"]], yerr=[2 * h["sem"]], fmt="s", color="C1",
                label=f"exact CA at fit ({result.exact['seeds']} seeds, +-2 sem)")
    ax.plot([target.width_mm], [target.height_mm], "k*", ms=14, label="target")
    ax.set_xlabel("crest width (mm)")
    ax.set_ylabel("crest height (mm)")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    ax.set_title("fitted crest against the target")
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def _to_mu(theta, names):
    """Bounded coefficients: mu = lo + (hi - lo) sigmoid(theta)."""
    return {n: BOUNDS[n][0] + (BOUNDS[n][1] - BOUNDS[n][0]) / (1 + np.exp(-float(theta[i])))
            for i, n in enumerate(names)}


def _dmu_dtheta(theta, names):
    s = 1 / (1 + np.exp(-np.asarray(theta, float)))
    return np.array([(BOUNDS[n][1] - BOUNDS[n][0]) for n in names]) * s * (1 - s)


def _from_mu(mu, names):
    out = []
    for n in names:
        lo, hi = BOUNDS[n]
        f = np.clip((mu[n] - lo) / (hi - lo), 1e-4, 1 - 1e-4)
        out.append(np.log(f / (1 - f)))
    return np.array(out)


def score_fit(target: Target = EXPERIMENT, names=("mu_grain", "mu_floor"), *, start=None, iters=10, seeds=64,
              lr=0.1, tau=(0.05, 0.01), steps=150, validate_seeds=256, seed=0, scene=None, checkpoint=None,
              resume=False, progress=True) -> FitResult:
    """Gradient fit with the score-function estimator (:mod:`calibrate.score`) and optax Adam.

    The coefficients are bounded by :data:`BOUNDS` through a sigmoid, the
    gradient is clipped to norm 1, and tau is annealed geometrically from
    ``tau[0]`` to ``tau[1]`` over the iterations.  ``checkpoint`` (a file
    path) is written after every iteration; with ``resume`` an interrupted
    fit carries on from it.
    """
    import optax

    from calibrate.exact import default_scene
    from calibrate.score import score_gradient

    names = tuple(names)
    _check_names(names)
    for n, v in {"iters": iters, "seeds": seeds, "validate_seeds": validate_seeds, "steps": steps}.items():
        if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < (2 if n == "seeds" else 1):
            raise ValueError(f"{n} must be an integer >= {2 if n == 'seeds' else 1}, got {v!r}")
    if not (np.all(np.isfinite(tau)) and min(tau) > 0):
        raise ValueError(f"tau must be two positive numbers, got {tau}")
    if not (np.isfinite(lr) and lr > 0):
        raise ValueError(f"lr must be finite and > 0, got {lr}")
    scene = scene or default_scene()
    base = dict(MEASURED_MU, **(start or {}))
    for k, v in base.items():
        check_mu(k, v)
    opt = optax.chain(optax.clip_by_global_norm(1.0), optax.adam(lr))
    theta = _from_mu(base, names).astype(np.float32)
    state = opt.init(theta)
    history, first = [], 0
    if resume and checkpoint is not None:
        import os

        if os.path.exists(checkpoint):
            with np.load(checkpoint) as ck:
                theta = ck["theta"]
                leaves, treedef = __import__("jax").tree_util.tree_flatten(state)
                state = treedef.unflatten([ck[f"s{i}"] for i in range(len(leaves))])
                history, first = ck["history"].tolist(), int(ck["iteration"])
    t0 = time.perf_counter()
    taus = np.geomspace(tau[0], tau[1], iters)
    for k in range(first, iters):
        mu = dict(base, **_to_mu(theta, names))
        r = score_gradient(scene, {**mu, "tau": float(taus[k])}, target=target, seeds=seeds, seed=seed + 7919 * k,
                           steps=steps)
        g = np.array([r["grad"][n] for n in names]) * _dmu_dtheta(theta, names)
        g = np.where(np.isfinite(g), g, 0.0).astype(np.float32)
        updates, state = opt.update(g, state, theta)
        theta = np.asarray(optax.apply_updates(theta, updates))
        history.append(float(r["loss"]))
        if progress:
            mu_txt = ", ".join(f"{n}={mu[n]:.4f}" for n in names)
            print(f"iter {k + 1}/{iters}: loss {r['loss']:.5f} (stochastic crest {r['width_mm']:.1f} x"
                  f" {r['height_mm']:.1f} mm) at {mu_txt}, tau {taus[k]:.3g}, {time.perf_counter() - t0:.1f} s",
                  file=sys.stderr)
        if checkpoint is not None:
            leaves = __import__("jax").tree_util.tree_leaves(state)
            np.savez(checkpoint, theta=theta, history=np.asarray(history), iteration=k + 1,
                     **{f"s{i}": np.asarray(leaf) for i, leaf in enumerate(leaves)})
    mu = {n: float(v) for n, v in dict(base, **_to_mu(theta, names)).items()}
    exact, final_loss = validate(mu, target, validate_seeds, seed, scene)
    return FitResult("score", mu, exact, final_loss, history, iters, iters - first + 1,
                     (iters - first) * seeds + validate_seeds, time.perf_counter() - t0,
                     {"names": list(names), "axes": [], "loss": []})
