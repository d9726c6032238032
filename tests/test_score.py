"""The score-function estimator and its stochastic friction rule."""
import numpy as np
import pytest

from calibrate.exact import crest_at, default_scene
from calibrate.score import score_gradient
from calibrate.targets import Target
from jaxca import metrics, simulate
from jaxca.engine import ensemble_keys
from jaxca.rules import FRICTION
from jaxca.rules.friction import STOCHASTIC_FRICTION

SCENE = default_scene()


def test_cold_stochastic_rule_is_the_exact_rule():
    keys = ensemble_keys(4, 16)
    a = simulate(SCENE, FRICTION, keys=keys)
    b = simulate(SCENE, STOCHASTIC_FRICTION, keys=keys, params={"tau": 1e-6})
    np.testing.assert_array_equal(a.occ, b.occ)
    assert b.mass_conserved


def test_hot_stochastic_rule_keeps_mass_and_spreads_more():
    r = simulate(SCENE, STOCHASTIC_FRICTION, seeds=16, params={"tau": 0.05}, max_steps=150)
    assert r.mass_conserved
    assert metrics.crest(r.occ)["width_mm"]["mean"] >= 164.5 - 1e-6


@pytest.mark.parametrize("bad", [0.0, -1.0, float("nan")])
def test_bad_tau(bad):
    with pytest.raises(ValueError, match="tau"):
        simulate(SCENE, STOCHASTIC_FRICTION, seeds=1, params={"tau": bad})


def test_score_gradient_sign_matches_exact_finite_differences():
    """Width-only loss above the target: raising mu_floor narrows the crest, so dL/dmu_floor < 0."""
    target = Target(155.0, 30.0, 1.0, 0.0)
    r = score_gradient(SCENE, {"mu_floor": 0.2, "tau": 0.05}, target=target, seeds=64, steps=150)
    e = crest_at([{"mu_floor": 0.18}, {"mu_floor": 0.22}], seeds=64)
    fd = ((e["width_mm"][1] - 155) ** 2 - (e["width_mm"][0] - 155) ** 2) / 155**2 / 0.04
    assert fd < 0 and r["grad"]["mu_floor"] < 0
    assert np.isfinite(list(r["grad"].values())).all()
    assert r["grad"]["mu_wall"] == 0.0  # the cylinder has no walls
    with pytest.raises(ValueError, match="seeds"):
        score_gradient(SCENE, {"tau": 0.05}, seeds=1)
