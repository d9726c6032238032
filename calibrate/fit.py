"""Fitting friction coefficients to a measured crest.

Loss (relative errors, paper Table 3 target by default)::

    L(mu) = w_W ((W(mu) - W*) / W*)^2 + w_H ((H(mu) - H*) / H*)^2

with W, H the crest width and height in mm.

Methods:

* ``relaxed`` (default) -- optax Adam on the relaxed model's Jacobian applied
  to the exact CA's residual (:func:`relaxed_fit`, :mod:`calibrate.relaxed`);
* ``score`` -- optax Adam on the score-function gradient of
  :mod:`calibrate.score` (the exact lattice with random friction decisions
  at temperature tau, annealed), coefficients bounded by a sigmoid, the
  gradient clipped, the state checkpointed for ``--resume``;
* ``grid`` -- the gradient-free baseline: evaluate the exact CA on a grid of
  the fitted coefficients (all points in one compiled ensemble, common random
  numbers), then refine a finer grid around the best point, ``rounds``
  times.  Every evaluation is an exact-CA ensemble, so the loss surface it
  draws is the true one;
* ``cma`` -- CMA-ES (the optional ``cma`` package) on the exact-CA loss.

Every fit ends with the exact CA at the fitted mu on a fresh ensemble
(``validate_seeds``, 256 by default, other seeds than the fit used); that
crest, with its standard error, is the reported result.
"""
from __future__ import annotations

import itertools
import json
import sys
import time
from dataclasses import dataclass

import numpy as np

from calibrate.exact import crest_at
from calibrate.targets import EXPERIMENT, Target
from jaxca.paper import MEASURED_MU
from jaxca.rules.friction import check_mu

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
    trajectory: list = None
    checks: list = None
    iteration_wall_s: list = None  # cumulative wall time at the end of each iteration

    def to_json(self) -> dict:
        return {
            "method": self.method, "mu": self.mu, "exact": self.exact, "loss": self.loss,
            "loss_history": self.loss_history, "iterations": self.iterations,
            "simulator_calls": self.simulator_calls, "ensemble_members": self.members, "wall_s": self.wall_s,
            "grid": self.grid, "trajectory": self.trajectory, "exact_checks": self.checks,
            "iteration_wall_s": self.iteration_wall_s,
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


def reachability_warning(target: Target, scene) -> str | None:
    """A warning when no model can reach ``target`` on ``scene`` (grains only fall, floors only spread).

    The crest can be no higher than the initial column and no narrower than
    the initial footprint.  Returns ``None`` when neither bound is broken.
    """
    from jaxca.lattice import CELL_MM

    init = np.asarray(scene.init, bool)
    top = (init.any(axis=tuple(range(1, init.ndim))).nonzero()[0].max() + 1) * CELL_MM if init.any() else 0.0
    foot = init[0].nonzero()[0]
    width = (foot.max() - foot.min() + 1) * CELL_MM if foot.size else 0.0
    msgs = []
    if target.height_mm > top:
        msgs.append(f"the target crest ({target.height_mm:g} mm) is higher than the column ({top:g} mm)")
    if target.width_mm < width:
        msgs.append(f"the target crest ({target.width_mm:g} mm) is narrower than the initial footprint ({width:g} mm)")
    if not msgs:
        return None
    return "no model can reach the target: " + "; ".join(msgs) + ". The fit reports the best attainable crest."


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
    history, calls, members, best, grid_record, times, traj = [], 0, 0, None, None, [], []
    for r in range(rounds):
        axes = [np.linspace(lo[n], hi[n], points) for n in names]
        cands = [dict(base, **dict(zip(names, pt))) for pt in itertools.product(*axes)]
        ev = crest_at(cands, seeds=seeds, seed=seed, scene=scene, stop_at_edge=True)
        calls += 1
        members += ev["members"]
        l = loss(ev["width_mm"], ev["height_mm"], target)
        l = np.where(ev["edge_hit"] > 0, np.inf, l)  # a crest that ran off the domain is no fit
        i = int(np.argmin(l))
        if best is None or l[i] <= best[0]:
            best = (float(l[i]), cands[i], ev["width_mm"][i], ev["height_mm"][i])
        history.append(best[0])
        times.append(time.perf_counter() - t0)
        traj.append([float(best[1][n]) for n in names] + [0.0, float(best[2]), float(best[3])])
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
                     time.perf_counter() - t0, grid_record, traj, iteration_wall_s=times)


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
    """Loss and mu against iteration, the fitted crest beside the target, and (grid) the loss landscape."""
    from jaxca.plotting import plt

    g = result.grid
    land = len(g["names"]) == 2 and len(g["axes"]) == 2
    ncol = 3 + land
    fig, axes = plt.subplots(1, ncol, figsize=(4.6 * ncol, 4.0), constrained_layout=True)
    it = np.arange(1, len(result.loss_history) + 1)
    ax = axes[0]
    ax.semilogy(it, np.maximum(result.loss_history, 1e-8), "o-", ms=3, label=f"{result.method} (search loss)")
    if result.checks:
        ax.semilogy(np.arange(1, len(result.checks) + 1),
                    [np.nan if c["loss"] is None else max(c["loss"], 1e-8) for c in result.checks], "s",
                    ms=3, label="exact CA at each iterate")
    ax.axhline(max(result.loss, 1e-8), color="C3", lw=1, ls="--", label="exact CA at the fit (validation)")
    ax.set_xlabel("iteration")
    ax.set_ylabel("loss")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)
    ax.set_title(f"{result.method} fit: loss")
    ax = axes[1]
    names = g["names"]
    if result.trajectory:
        traj = np.asarray(result.trajectory)
        for j, n in enumerate(names):
            ax.plot(np.arange(1, len(traj) + 1), traj[:, j], "o-", ms=3, label=n)
    for j, n in enumerate(names):
        ax.axhline(MEASURED_MU[n], color=f"C{j}", lw=1, ls=":", label=f"{n} measured (Table 4)")
    ax.set_xlabel("iteration")
    ax.set_ylabel("mu")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)
    ax.set_title("coefficients")
    ax = axes[2]
    w, h = result.exact["width_mm"], result.exact["height_mm"]
    ax.errorbar([w["mean"]], [h["mean"]], xerr=[2 * w["sem"]], yerr=[2 * h["sem"]], fmt="s", color="C1",
                label=f"exact CA at fit ({result.exact['seeds']} seeds, +-2 sem)")
    ax.plot([target.width_mm], [target.height_mm], "k*", ms=14, label="target")
    ax.add_patch(plt.Rectangle((target.width_mm - 3.5, target.height_mm - 3.5), 7, 7, fill=False, ls="--",
                               color="k", lw=0.8, label="+-1 cell (3.5 mm)"))
    ax.set_xlabel("crest width (mm)")
    ax.set_ylabel("crest height (mm)")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)
    ax.set_title("fitted crest against the target")
    if land:
        plot_landscape(axes[3], g, result.mu, fig=fig)
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def plot_landscape(ax, grid, fit_mu=None, truth=None, fig=None, fit_label="fit"):
    """Exact-CA loss over a grid of two coefficients (log colour), measured mu, fit and truth marked."""
    x, y = grid["axes"]
    im = ax.pcolormesh(x, y, np.log10(np.asarray(grid["loss"]).T + 1e-6), shading="nearest", cmap="viridis")
    (fig or ax.figure).colorbar(im, ax=ax, label="log10 loss (exact CA)")
    n0, n1 = grid["names"]
    ax.plot(MEASURED_MU[n0], MEASURED_MU[n1], "wo", ms=7, label="measured (Table 4)")
    if fit_mu is not None:
        ax.plot(fit_mu[n0], fit_mu[n1], "r*", ms=14, label=fit_label)
    if truth is not None:
        ax.plot(truth[n0], truth[n1], "c+", ms=14, mew=2, label="truth")
    ax.set_xlabel(n0)
    ax.set_ylabel(n1)
    ax.legend(fontsize=7)
    if np.isinf(np.asarray(grid["loss"])).any():
        ax.text(0.01, 0.01, "white: grains reached the domain edge", transform=ax.transAxes, fontsize=7)
    ax.set_title("exact-CA loss landscape")


def cma_fit(target: Target = EXPERIMENT, names=("mu_grain", "mu_floor"), *, start=None, iters=8, popsize=8,
            sigma=1.0, seeds=32, validate_seeds=256, seed=0, scene=None, progress=True) -> FitResult:
    """Gradient-free baseline: CMA-ES (the ``cma`` package) on the exact-CA loss.

    The search runs on the sigmoid-bounded coordinates of :func:`_to_mu`
    (step size ``sigma`` there, about a quarter of the useful range of
    theta, -4 to 4: the loss has plateaus, and with sigma = 0.3 a first
    run never left the measured mu's plateau); each generation's ``popsize`` candidates
    are one compiled exact ensemble of ``popsize x seeds`` members with
    common random numbers.  ``iters`` generations, then the best candidate
    is validated like every fit.
    """
    try:
        import cma
    except ImportError as e:  # an optional extra
        raise ValueError("the CMA-ES baseline needs the 'cma' package: pip install 'jaxca[baseline]'") from e
    names, base = _start(names, start)
    _check_adam(iters, 1.0, (1.0, 1.0), popsize=popsize, seeds=seeds, validate_seeds=validate_seeds)
    if not (np.isfinite(sigma) and sigma > 0):
        raise ValueError(f"sigma must be finite and > 0, got {sigma}")
    t0 = time.perf_counter()
    x0 = _from_mu(base, names).tolist()
    if len(x0) == 1:
        x0 = x0 * 2  # CMA-ES needs two dimensions; the second one is ignored
    es = cma.CMAEvolutionStrategy(x0, sigma, {"popsize": popsize, "seed": seed + 1, "verbose": -9})
    history, trajectory, best, calls, members, times = [], [], None, 0, 0, []
    for k in range(iters):
        xs = es.ask()
        cands = [dict(base, **_to_mu(np.asarray(x)[: len(names)], names)) for x in xs]
        ev = crest_at(cands, seeds=seeds, seed=seed, scene=scene, stop_at_edge=True)
        calls += 1
        members += ev["members"]
        ls = np.where(ev["edge_hit"] > 0, np.inf, loss(ev["width_mm"], ev["height_mm"], target))
        es.tell(xs, [float(v) if np.isfinite(v) else 1e6 for v in ls])
        i = int(np.argmin(ls))
        if best is None or ls[i] <= best[0]:
            best = (float(ls[i]), cands[i], float(ev["width_mm"][i]), float(ev["height_mm"][i]))
        history.append(best[0])
        trajectory.append([float(best[1][n]) for n in names] + [0.0, best[2], best[3]])
        times.append(time.perf_counter() - t0)
        if progress:
            mu_txt = ", ".join(f"{n}={best[1][n]:.4f}" for n in names)
            print(f"generation {k + 1}/{iters}: {len(cands)} x {seeds} seeds, best loss {best[0]:.5f} at {mu_txt}"
                  f" ({best[2]:.1f} x {best[3]:.1f} mm), {time.perf_counter() - t0:.1f} s", file=sys.stderr)
    mu = {n: float(best[1][n]) for n in ("mu_grain", "mu_floor", "mu_wall")}
    exact, final_loss = validate(mu, target, validate_seeds, seed, scene)
    return FitResult("cma", mu, exact, final_loss, history, iters, calls + 1, members + validate_seeds,
                     time.perf_counter() - t0, {"names": list(names), "axes": [], "loss": []}, trajectory,
                     iteration_wall_s=times)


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


def _check_adam(iters, lr, tau, **ints):
    for n, v in dict(iters=iters, **ints).items():
        lo = 2 if n == "seeds" else 1
        if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < lo:
            raise ValueError(f"{n} must be an integer >= {lo}, got {v!r}")
    if len(tau) != 2 or not (np.all(np.isfinite(tau)) and min(tau) > 0):
        raise ValueError(f"tau must be two positive numbers, got {tau}")
    if not (np.isfinite(lr) and lr > 0):
        raise ValueError(f"lr must be finite and > 0, got {lr}")


def _save_checkpoint(path, **arrays):
    """Write atomically (a temporary file, then a rename): a killed run never leaves half a checkpoint."""
    import os

    tmp = f"{path}.tmp.npz"
    np.savez(tmp, **arrays)
    os.replace(tmp, path)


def _load_checkpoint(path, settings, state):
    """Read a checkpoint written by :func:`_adam_fit` with the same ``settings``; clear errors otherwise."""
    import zipfile

    import jax

    try:
        with np.load(path) as ck:
            d = {k: ck[k] for k in ("settings", "theta", "history", "iteration", "trajectory", "times", "edge")}
            leaves, treedef = jax.tree_util.tree_flatten(state)
            slots = [ck[f"s{i}"] for i in range(len(leaves))]
    except (KeyError, zipfile.BadZipFile, EOFError, ValueError, OSError) as e:
        raise ValueError(f"checkpoint {path} is unreadable or from an older version ({e}); rerun without --resume")
    saved = json.loads(str(d["settings"]))
    if saved != settings:
        diff = sorted(k for k in set(saved) | set(settings) if saved.get(k) != settings.get(k))
        raise ValueError(f"checkpoint {path} was written by a different fit (differs in {', '.join(diff)});"
                         " rerun without --resume or with the same settings")
    return (d["theta"], treedef.unflatten(slots), d["history"].tolist(), int(d["iteration"]),
            d["trajectory"].tolist(), d["times"].tolist(), d["edge"].tolist())


def _adam_fit(method, estimate, names, base, *, iters, lr, tau, checkpoint, resume, progress, label, settings=None):
    """The optax loop shared by the gradient methods.

    ``estimate(mu, tau, k)`` returns ``{"grad": {name: dL/dmu}, "loss",
    "width_mm", "height_mm"}`` (and optionally ``edge_hit``) at iteration
    ``k``.  The coefficients are bounded by :data:`BOUNDS` through a
    sigmoid, the gradient is clipped to norm 1 (a non-finite one counts as 0
    and is reported), tau is annealed geometrically from ``tau[0]`` to
    ``tau[1]``, and the state is saved atomically to ``checkpoint`` after
    every iteration.  ``resume`` carries on from it, only if it was written
    with the same settings (method, coefficients, start, lr, tau and the
    caller's ``settings``) and the new ``iters`` keeps the tau schedule of
    the iterations already done (any ``iters`` when tau is constant).

    Returns ``(mu, history, trajectory, first, times, edge)``: ``times`` the
    cumulative wall time after each iteration (a resumed run continues the
    saved clock), ``edge`` the edge-hit fraction reported per iteration.
    """
    import os

    import jax
    import optax

    opt = optax.chain(optax.clip_by_global_norm(1.0), optax.adam(lr))
    theta = _from_mu(base, names).astype(np.float32)
    state = opt.init(theta)
    history, trajectory, first, times, edge = [], [], 0, [], []
    settings = {"method": method, "names": list(names), "start": {k: float(v) for k, v in base.items()},
                "lr": float(lr), "tau": [float(t) for t in tau], **(settings or {})}
    taus = np.geomspace(tau[0], tau[1], iters)
    if resume and checkpoint is not None:
        if os.path.exists(checkpoint):
            theta, state, history, first, trajectory, times, edge = _load_checkpoint(checkpoint, settings, state)
            done = np.asarray([row[len(names)] for row in trajectory])
            if not np.allclose(done, taus[:first].astype(np.float64), rtol=1e-6):
                raise ValueError(f"resuming with {iters} iterations changes the tau schedule of the {first} done;"
                                 " keep --iters, or use a constant tau")
        elif progress:
            print(f"note: no checkpoint at {checkpoint}; starting a new fit", file=sys.stderr)
    t0 = time.perf_counter() - (times[-1] if times else 0.0)
    bad = 0
    for k in range(first, iters):
        mu = dict(base, **_to_mu(theta, names))
        r = estimate(mu, float(taus[k]), k)
        g = np.array([r["grad"][n] for n in names]) * _dmu_dtheta(theta, names)
        if not np.all(np.isfinite(g)):
            bad += 1
        g = np.where(np.isfinite(g), g, 0.0).astype(np.float32)
        updates, state = opt.update(g, state, theta)
        theta = np.asarray(optax.apply_updates(theta, updates))
        history.append(float(r["loss"]))
        trajectory.append([float(mu[n]) for n in names] + [float(taus[k]), r["width_mm"], r["height_mm"]])
        times.append(time.perf_counter() - t0)
        edge.append(float(r.get("edge_hit", 0.0)))
        if progress:
            mu_txt = ", ".join(f"{n}={mu[n]:.4f}" for n in names)
            print(f"iter {k + 1}/{iters}: loss {r['loss']:.5f} ({label} crest {r['width_mm']:.1f} x"
                  f" {r['height_mm']:.1f} mm) at {mu_txt}, tau {taus[k]:.3g}, {time.perf_counter() - t0:.1f} s",
                  file=sys.stderr)
        if checkpoint is not None:
            leaves = jax.tree_util.tree_leaves(state)
            _save_checkpoint(checkpoint, theta=theta, history=np.asarray(history), iteration=k + 1,
                             settings=json.dumps(settings), trajectory=np.asarray(trajectory), times=np.asarray(times),
                             edge=np.asarray(edge), **{f"s{i}": np.asarray(leaf) for i, leaf in enumerate(leaves)})
    if bad:
        print(f"warning: {bad} of {iters - first} gradients were not finite and were taken as 0", file=sys.stderr)
    mu = {n: float(v) for n, v in dict(base, **_to_mu(theta, names)).items()}
    return mu, history, trajectory, first, times, edge


def _check_relaxed_2d(scene):
    if scene.ndim != 2:
        raise ValueError("the relaxed method is 2D only (the mean-field relaxation has no 3D form yet); fit a 3D"
                         " scene with --method score (the stochastic 3D rule's gradient), grid or cma")


def _scene_id(scene):
    """What a checkpoint records of its scene, so a fit never resumes on another one (e.g. 2D against 3D)."""
    return [scene.name, list(scene.shape), int(scene.n_grains)]


def _start(names, start):
    names = tuple(names)
    _check_names(names)
    base = dict(MEASURED_MU, **(start or {}))
    for k, v in base.items():
        check_mu(k, v)
    for n in names:
        lo, hi = BOUNDS[n]
        if not lo <= base[n] <= hi:
            raise ValueError(f"the start {n} = {base[n]:g} lies outside the fit's bounds [{lo:g}, {hi:g}]")
    return names, base


def _resume_iters(iters, checkpoint, resume):
    """An iteration count below a checkpoint's saved one cannot be resumed (clear error, not negative counts)."""
    import os

    if resume and checkpoint is not None and os.path.exists(checkpoint):
        try:
            with np.load(checkpoint) as ck:
                done = int(ck["iteration"])
        except Exception:  # unreadable: _load_checkpoint reports it
            return
        if iters < done:
            raise ValueError(f"checkpoint {checkpoint} already has {done} iterations; ask for --iters >= {done}")


def score_fit(target: Target = EXPERIMENT, names=("mu_grain", "mu_floor"), *, start=None, iters=10, seeds=64,
              lr=0.1, tau=(0.05, 0.01), steps=150, validate_seeds=256, seed=0, scene=None, checkpoint=None,
              resume=False, progress=True) -> FitResult:
    """Gradient fit with the score-function estimator (:mod:`calibrate.score`) and optax Adam.

    See :func:`_adam_fit` for the loop (bounds, clipping, tau annealing,
    checkpoint and ``resume``).  Each iteration is one stochastic ensemble
    of ``seeds`` members over a fixed horizon of ``steps``.
    """
    from calibrate.exact import default_scene
    from calibrate.score import score_gradient

    names, base = _start(names, start)
    _check_adam(iters, lr, tau, seeds=seeds, validate_seeds=validate_seeds, steps=steps)
    _resume_iters(iters, checkpoint, resume)
    scene = scene or default_scene()

    def estimate(mu, tau_k, k):
        return score_gradient(scene, {**mu, "tau": tau_k}, target=target, seeds=seeds, seed=seed + 7919 * k,
                              steps=steps)

    settings = {"target": [target.width_mm, target.height_mm, target.width_weight, target.height_weight],
                "seeds": seeds, "steps": steps, "seed": seed, "scene": _scene_id(scene)}
    mu, history, trajectory, first, times, _ = _adam_fit(
        "score", estimate, names, base, iters=iters, lr=lr, tau=tau, checkpoint=checkpoint, resume=resume,
        progress=progress, label="stochastic", settings=settings)
    t1 = time.perf_counter()
    exact, final_loss = validate(mu, target, validate_seeds, seed, scene)
    wall = (times[-1] if times else 0.0) + time.perf_counter() - t1
    return FitResult("score", mu, exact, final_loss, history, iters, iters - first + 1,
                     (iters - first) * seeds + validate_seeds, wall,
                     {"names": list(names), "axes": [], "loss": []}, trajectory, iteration_wall_s=times)


def relaxed_fit(target: Target = EXPERIMENT, names=("mu_grain", "mu_floor"), *, start=None, iters=20, lr=0.1,
                tau=(0.5, 0.5), steps=150, residual="exact", check_seeds=32, validate_seeds=256, seed=0,
                scene=None, checkpoint=None, resume=False, progress=True) -> FitResult:
    """Gradient fit through the relaxed model (:mod:`calibrate.relaxed`) with optax Adam.

    Each iteration (loop: :func:`_adam_fit`, with bounds, clipping, tau
    annealing, checkpoint and ``resume``) takes the Jacobian
    d(width, height)/d(mu) of the relaxed crest from ``jax.vjp`` through one
    deterministic relaxed run.  With ``residual="exact"`` (default) the
    loss and its residual come from the exact CA (``check_seeds`` seeds,
    the same keys every iteration) at the current mu, so the relaxed
    model's bias in the crest never enters the fit, only its sensitivities:
    ``grad = J_relaxed^T dL/dcrest(exact crest)``.  ``residual="relaxed"``
    fits the relaxed crest itself (no exact run inside the loop).

    With the exact residual, the iterate with the lowest exact loss (and no
    grain at the domain edge) is kept; otherwise the last one.  It is then
    judged on the exact CA with ``validate_seeds`` fresh seeds: the reported
    result.
    """
    from calibrate.exact import crest_at, default_scene
    from calibrate.relaxed import relaxed_gradient

    names, base = _start(names, start)
    _check_adam(iters, lr, tau, validate_seeds=validate_seeds, steps=steps, check_seeds=check_seeds)
    if residual not in ("exact", "relaxed"):
        raise ValueError(f"residual must be 'exact' or 'relaxed', got {residual!r}")
    _resume_iters(iters, checkpoint, resume)
    scene = scene or default_scene()
    _check_relaxed_2d(scene)

    def estimate(mu, tau_k, k):
        ext, edge = None, 0.0
        if residual == "exact":
            ev = crest_at([mu], seeds=check_seeds, seed=seed + 2, scene=scene)
            ext, edge = (float(ev["width_mm"][0]), float(ev["height_mm"][0])), float(ev["edge_hit"][0])
        r = relaxed_gradient(scene, {**mu, "tau": tau_k}, target=target, steps=steps, exact_crest=ext)
        if ext is not None:  # progress and the trajectory show the exact crest the loss was taken on
            r = dict(r, width_mm=ext[0], height_mm=ext[1], edge_hit=edge)
        return r

    settings = {"target": [target.width_mm, target.height_mm, target.width_weight, target.height_weight],
                "residual": residual, "check_seeds": check_seeds, "steps": steps, "seed": seed,
                "scene": _scene_id(scene)}
    mu, history, trajectory, first, times, edge = _adam_fit(
        "relaxed", estimate, names, base, iters=iters, tau=tau, lr=lr, checkpoint=checkpoint, resume=resume,
        progress=progress, label="exact" if residual == "exact" else "relaxed", settings=settings)
    checks = []
    if residual == "exact":  # rows: mu..., tau, exact width, exact height (resumed ones too)
        checks = [{"mu": dict(zip(names, r[: len(names)])), "width_mm": r[-2], "height_mm": r[-1],
                   "loss": float(loss(r[-2], r[-1], target)) if e == 0 else None, "edge_hit": e}
                  for r, e in zip(trajectory, edge)]  # loss None: grains reached the domain edge
        valid = [c for c in checks if c["loss"] is not None]
        if valid:
            mu = dict(base, **min(valid, key=lambda c: c["loss"])["mu"])
    t1 = time.perf_counter()
    exact, final_loss = validate(mu, target, validate_seeds, seed, scene)
    wall = (times[-1] if times else 0.0) + time.perf_counter() - t1
    runs = iters - first
    res = FitResult("relaxed", {n: float(mu[n]) for n in ("mu_grain", "mu_floor", "mu_wall")}, exact, final_loss,
                    history, iters, runs * (2 if checks else 1) + 1, runs * check_seeds * bool(checks) + validate_seeds,
                    wall, {"names": list(names), "axes": [], "loss": []}, trajectory)
    res.checks = checks or None
    res.iteration_wall_s = times
    return res
