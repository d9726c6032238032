"""The two gradient estimates the Adam solver (:mod:`calibrate.fit.adam`) runs on: relaxed and score.

* :func:`relaxed_solver` -- the Jacobian d(width, height)/d(mu) of the
  relaxed crest from ``jax.vjp`` through one deterministic relaxed run
  (:mod:`calibrate.estimators.relaxed`).  With ``residual="exact"`` the
  loss and its residual come from the exact CA (``check_seeds`` members,
  the same keys every iteration) at the current mu, so the relaxed model's
  bias in the crest never enters the fit, only its sensitivities: ``grad =
  J_relaxed^T dL/dcrest(exact crest)``; the fit is then the iterate of
  lowest exact loss with no grain at the domain edge.  ``residual="relaxed"``
  fits the relaxed crest itself (no exact run inside the loop; the fit is
  the last iterate).
* :func:`score_solver` -- the score-function gradient
  (:mod:`calibrate.estimators.score`): the exact lattice with random
  friction decisions at temperature tau, ``seeds`` stochastic members over
  a fixed horizon of ``steps``, fresh keys every iteration.
"""
from __future__ import annotations

from calibrate.estimators.relaxed import relaxed_gradient
from calibrate.estimators.score import score_gradient
from calibrate.fit.adam import AdamSolver
from calibrate.fit.config import RelaxedConfig, ScoreConfig

__all__ = ["relaxed_solver", "score_solver"]


def _static_only(problem, method):
    """``ValueError`` unless the problem fits and holds static friction only (the twin has no dynamic friction)."""
    if any(n.endswith("_dynamic") for n in (*problem.names, *problem.held)):
        raise ValueError(f"the {method} method's twin has static friction only; fit the dynamic coefficients with"
                         " newton, grid or cma (the exact CA), or give --fit static")


def relaxed_solver(problem, config: RelaxedConfig) -> AdamSolver:
    """Adam on the relaxed model's Jacobian; the 2D pipe-lift cylinder only (``ValueError`` otherwise)."""
    _static_only(problem, "relaxed")
    scene, target, steps = problem.scene, problem.target, config.steps
    if scene.ndim != 2:
        raise ValueError("the relaxed method is 2D only (the mean-field relaxation has no 3D form yet); fit a 3D"
                         " scene with --method score (the stochastic 3D rule's gradient), grid or cma")
    if scene.name != "cylinder":
        raise ValueError(f"the relaxed method's twin is built for the pipe-lift cylinder (2D), not the {scene.name}"
                         " scene; fit other scenes with the exact CA (newton, grid or cma)")
    exact = config.residual == "exact"

    def estimate(x, tau_k, k):
        friction = problem.params(x)
        if not exact:
            return relaxed_gradient(scene, friction, tau=tau_k, target=target, steps=steps)
        ev = problem.evaluate([x], config.check_seeds, seed=problem.seed + 2, stop_at_edge=False)
        ext = (float(ev["width_mm"][0]), float(ev["height_mm"][0]))
        r = relaxed_gradient(scene, friction, tau=tau_k, target=target, steps=steps, exact_crest=ext)
        # progress and the trajectory show the exact crest the loss was taken on
        return dict(r, width_mm=ext[0], height_mm=ext[1], edge_hit=float(ev["edge_hit"][0]))

    def extra(p):
        ids = p.ids()
        return {"target": ids["target"], "residual": config.residual, "check_seeds": config.check_seeds,
                "steps": steps, "seed": p.seed, "scene": ids["scene"]}

    return AdamSolver("relaxed", config, estimate, "exact" if exact else "relaxed",
                      (2, config.check_seeds) if exact else (1, 0), extra, exact)


def score_solver(problem, config: ScoreConfig) -> AdamSolver:
    """Adam on the score-function gradient, 2D or 3D."""
    _static_only(problem, "score")

    def estimate(x, tau_k, k):
        return score_gradient(problem.scene, problem.params(x), tau=tau_k, target=problem.target,
                              seeds=config.seeds, seed=problem.seed + 7919 * k, steps=config.steps)

    def extra(p):
        ids = p.ids()
        return {"target": ids["target"], "seeds": config.seeds, "steps": config.steps, "seed": p.seed,
                "scene": ids["scene"]}

    return AdamSolver("score", config, estimate, "stochastic", (1, config.seeds), extra, False)
