"""Parameter sweeps: crest width and height against one traced parameter.

A sweep is one ensemble: ``len(values) x seeds`` members, each value with the
same ``seeds`` keys (common random numbers), all in one compiled run, since
the swept parameter is traced.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from jaxca import metrics
from jaxca.coefficients import FIELDS, Friction
from jaxca.engine import ensemble_keys, simulate
from jaxca.paper import CREST_MM, SIM_I_MM, SIM_II_MM


def ensemble_crests(scene, rule, params, k, *, seeds=64, seed=0, max_steps=3000, progress=False,
                    stop_at_edge=False) -> dict:
    """Crest statistics of ``k`` parameter sets in one compiled ensemble.

    Args:
      params: ``{name: (k,) values or a scalar}`` (the friction rule's
        ``friction`` a :class:`jaxca.Friction` whose fields are ``(k,)`` or
        scalars); every set runs on the same ``seeds`` keys (common random
        numbers).

    Returns:
      numpy arrays over the k sets: ``width_mm``, ``height_mm`` (means of
      :func:`jaxca.metrics.crest_mm`; on a 3D scene the width is the mean
      deposit diameter),
      ``width_sem``, ``height_sem``, ``edge_hit`` and ``settled`` (fractions);
      ``width_all``, ``height_all`` ``(k, seeds)`` per member; plus
      ``steps``, ``wall_s``, ``members``.  ``stop_at_edge``: see
      :func:`jaxca.engine.simulate` (the crest of a member at the edge is
      then taken when the run ends, and flagged by ``edge_hit``).
    """
    if k < 1:
        raise ValueError("no parameter sets to evaluate")
    keys = jnp.tile(ensemble_keys(seed, seeds), k)
    per_member = jax.tree.map(lambda v: np.repeat(np.broadcast_to(np.asarray(v, np.float32), (k,)), seeds), params)
    res = simulate(scene, rule, keys=keys, params=per_member, max_steps=max_steps, progress=progress,
                   stop_at_edge=stop_at_edge)
    occ = res.occ if scene.ndim == 3 else metrics.crop(res.occ, scene.region)
    w, h = (v.reshape(k, seeds) for v in metrics.crest_mm(occ, scene.ndim))
    sem = (lambda a: a.std(axis=1, ddof=1) / np.sqrt(seeds)) if seeds > 1 else (lambda a: np.zeros(k))
    return {
        "width_mm": w.mean(axis=1), "height_mm": h.mean(axis=1),
        "width_sem": sem(w), "height_sem": sem(h),
        "edge_hit": res.edge_hit.reshape(k, seeds).mean(axis=1),
        "settled": res.settled.reshape(k, seeds).mean(axis=1),
        "width_all": w, "height_all": h,
        "steps": res.steps, "wall_s": res.wall_s, "members": k * seeds,
    }


def sweep(scene, rule, name, values, *, seeds=64, seed=0, friction=None, fixed=None, max_steps=3000,
          progress=False) -> dict:
    """Run ``rule`` on ``scene`` for every value of parameter ``name``.

    ``name`` is a field of :class:`jaxca.Friction` (``mu_grain``,
    ``mu_floor``, ``mu_wall``, ``sigma``: the others stay at ``friction``,
    default Table 4) or another traced parameter of the scene or rule (the
    others at ``fixed``).  Returns a dict with ``param``, ``values`` and, per
    value, ``width_mm`` and ``height_mm`` (``mean``, ``sem`` lists),
    ``edge_hit_fraction``, ``settled_fraction``; plus ``steps`` and ``wall_s``.
    """
    values = np.asarray(values, np.float32).ravel()
    if values.size == 0:
        raise ValueError("a sweep needs at least one value")
    params = dict(fixed or {})
    if name in FIELDS:
        params["friction"] = (friction or Friction()).replace(**{name: values})
    else:
        params[name] = values
        if friction is not None:
            params["friction"] = friction
    ev = ensemble_crests(scene, rule, params, values.size, seeds=seeds, seed=seed, max_steps=max_steps,
                         progress=progress)
    return {
        "param": name,
        "values": values.tolist(),
        "seeds": seeds,
        "width_mm": {"mean": ev["width_mm"].tolist(), "sem": ev["width_sem"].tolist()},
        "height_mm": {"mean": ev["height_mm"].tolist(), "sem": ev["height_sem"].tolist()},
        "edge_hit_fraction": ev["edge_hit"].tolist(),
        "settled_fraction": ev["settled"].tolist(),
        "steps": ev["steps"],
        "wall_s": ev["wall_s"],
    }


def monotone_violations(means, sems, increasing: bool, z: float = 3.0) -> list:
    """Indices i where consecutive means break monotonicity by more than z combined sem."""
    m = np.asarray(means, float)
    s = np.asarray(sems, float)
    d = np.diff(m) if increasing else -np.diff(m)
    tol = z * np.sqrt(s[1:] ** 2 + s[:-1] ** 2) + 1e-9
    return [int(i) for i in np.nonzero(d < -tol)[0]]


PAPER_MARKS = (
    ("experiment (Table 3)", *CREST_MM, {"color": "k", "ls": "--"}),
    ("paper Sim I (gravity)", *SIM_I_MM, {"color": "C7", "ls": ":"}),
    ("paper Sim II (friction)", *SIM_II_MM, {"color": "C3", "ls": "-."}),
)
"""Horizontal reference lines: label, width mm, height mm, line style."""


def plot_sweeps(results, path, marks=PAPER_MARKS, measured=None):
    """Width and height against each swept parameter (one column per sweep).

    ``marks``: ``(label, width_mm, height_mm, style)`` horizontal lines;
    ``measured``: optional ``{param: value}`` drawn as vertical lines.
    """
    from jaxca.plotting import plt

    fig, axes = plt.subplots(2, len(results), figsize=(4.8 * len(results), 6), squeeze=False,
                             constrained_layout=True, sharey="row")
    for j, r in enumerate(results):
        x = np.asarray(r["values"])
        for i, key in enumerate(("width_mm", "height_mm")):
            ax = axes[i, j]
            m, s = np.asarray(r[key]["mean"]), np.asarray(r[key]["sem"])
            ax.errorbar(x, m, yerr=2 * s, fmt="o-", ms=4, capsize=2, label=f"CA, {r['seeds']} seeds (+-2 sem)")
            edge = np.asarray(r["edge_hit_fraction"]) > 0
            if edge.any():
                ax.plot(x[edge], m[edge], "rx", ms=9, label="grains reached the domain edge")
            for label, w, h, style in marks:
                ax.axhline((w, h)[i], lw=1, label=label, **style)
            if measured and r["param"] in measured:
                ax.axvline(measured[r["param"]], color="C2", lw=1, ls=":", label="measured (Table 4)")
            ax.set_xlabel(r["param"])
            ax.set_ylabel(f"crest {key.split('_')[0]} (mm)")
            ax.grid(alpha=0.3)
        axes[0, j].set_title(f"sweep of {r['param']}")
    axes[0, 0].legend(fontsize=8)
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path
