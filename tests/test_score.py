"""The score-function estimator and its stochastic friction rules (2D and 3D)."""
from unittest.mock import patch

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from calibrate.judge import crest_at, default_scene, small_scene
from calibrate.estimators.score import score_gradient
from calibrate.targets import Target
from jaxca import Friction, metrics, simulate
from jaxca.engine import State, ensemble_keys, make_step, resolve_params
from jaxca.lattice import CELL_MM
from jaxca.metrics import crest_cells
from jaxca.rules import FRICTION, FRICTION3D, MOORE3D
from jaxca.rules.friction import STOCHASTIC_FRICTION
from jaxca.rules.friction import STOCHASTIC_FRICTION3D

SCENE = default_scene()


@pytest.mark.slow  # 27 s (the default tier's budget)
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


@pytest.mark.slow
def test_score_gradient_sign_matches_exact_finite_differences():
    """Width-only loss above the target: raising mu_floor narrows the crest, so dL/dmu_floor < 0."""
    target = Target(155.0, 30.0, 1.0, 0.0)
    r = score_gradient(SCENE, Friction(mu_floor=0.2), tau=0.05, target=target, seeds=64, steps=150)
    e = crest_at(Friction(mu_floor=[0.18, 0.22]), seeds=64)
    fd = ((e["width_mm"][1] - 155) ** 2 - (e["width_mm"][0] - 155) ** 2) / 155**2 / 0.04
    assert fd < 0 and r["grad"]["mu_floor"] < 0
    assert np.isfinite(list(r["grad"].values())).all()
    assert r["grad"]["mu_wall"] == 0.0  # the cylinder has no walls
    with pytest.raises(ValueError, match="seeds"):
        score_gradient(SCENE, Friction(), tau=0.05, seeds=1)


# ------------------------------------------------------------------ 3D: the stochastic 3D rule and its estimator
SMALL3 = small_scene(3)


@pytest.mark.slow
def test_cold_stochastic_3d_rule_is_the_exact_3d_rule():
    """At the measured mu and at a low mu where trains and carried stacks occur (friction moves grains there)."""
    keys = ensemble_keys(4, 8)
    for mu in (Friction(), Friction(mu_grain=0.4, mu_floor=0.3)):
        a = simulate(SMALL3, FRICTION3D, keys=keys, params={"friction": mu})
        b = simulate(SMALL3, STOCHASTIC_FRICTION3D, keys=keys, params={"friction": mu, "tau": 1e-6})
        np.testing.assert_array_equal(a.occ, b.occ)
        assert b.mass_conserved
    assert not np.array_equal(a.occ, simulate(SMALL3, MOORE3D, keys=keys).occ)  # the slides were live


@pytest.mark.slow  # two 3D ensembles to rest: about 20 s (the default tier's budget)
def test_hot_stochastic_3d_rule_keeps_mass_and_spreads_more():
    keys = ensemble_keys(4, 8)
    cold = simulate(SMALL3, FRICTION3D, keys=keys)
    hot = simulate(SMALL3, STOCHASTIC_FRICTION3D, keys=keys, params={"tau": 0.1}, max_steps=200)
    assert hot.mass_conserved
    d = [metrics.crest3d(r.occ)["diameter_mm"]["mean"] for r in (cold, hot)]
    assert d[1] > d[0] + 1.0, d  # 45.7 and 49.2 mm (sem 0.1) when written


def test_stochastic_3d_decisions_along_x_and_y_use_independent_bits():
    """x decisions read the low 16 bits of the extra plane, y the high 16, each at its own cell in every line view."""
    from jaxca.rules.base import Context
    from jaxca.lattice import line_view

    seen = []

    def fake(excess, pushed, vacant_next, load, uniform, tau, **_):
        seen.append(np.asarray(uniform))
        return jnp.zeros(pushed.shape, jnp.int32), pushed, jnp.zeros(())

    shape = (2, 3, 4)
    low = np.arange(24, dtype=np.uint32).reshape(shape)
    extra = jnp.asarray(((low + 100) << 16) | low)
    ctx = Context(jnp.zeros(shape, bool), None, None, None, {"tau": jnp.float32(0.1)}, None, extra)
    cases = [(axis, flipped) for axis in (1, 2) for flipped in (False, True)]
    with patch("jaxca.rules.friction._random_bodies", fake):
        for axis, flipped in cases:
            pushed = line_view(jnp.zeros(shape, bool), axis, flat=True)
            STOCHASTIC_FRICTION3D._bodies(ctx, None, pushed, None, None, axis, flipped)
    for (axis, flipped), u in zip(cases, seen):
        half = low if axis == 1 else low + 100
        want = np.asarray(line_view(jnp.asarray((half + 0.5) / 65536, jnp.float32), axis, flat=True))
        np.testing.assert_array_equal(u, want[..., ::-1] if flipped else want)


@pytest.mark.slow
def test_stochastic_3d_log_probability_has_zero_mean_score():
    """E[d log pi / d mu] = 0 over one step's random bits: log pi is the log-probability of the decisions drawn."""
    rule = STOCHASTIC_FRICTION3D
    step = make_step(SMALL3, rule, with_aux=True)
    occ = jnp.asarray(simulate(SMALL3, FRICTION3D, keys=ensemble_keys(4, 8), max_steps=3).occ[0])  # collapsing
    base = jax.tree.map(lambda v: v[0], resolve_params(SMALL3, rule, {"friction": Friction(mu_floor=0.3), "tau": 0.5},
                                                       1))

    def logp(mu, key):
        return step(State(occ, jnp.int32(3)), key, {**base, "friction": base["friction"].replace(mu_grain=mu)})[1][-1]

    g = np.asarray(jax.jit(jax.vmap(jax.grad(logp), in_axes=(None, 0)))(jnp.float32(0.5), ensemble_keys(9, 1024)))
    assert np.isfinite(g).all() and g.std() > 0
    assert abs(g.mean()) < 4 * g.std() / np.sqrt(g.size), (g.mean(), g.std())


def test_score_crest_in_3d_is_crest3d():
    rng = np.random.default_rng(0)
    lattices = [rng.random((5, 9, 7)) < p for p in (0.1, 0.3, 0.6)] + [np.zeros((5, 9, 7), bool)]
    lattices[-1][0, 4, 3] = True  # one grain
    for occ in lattices:
        w, h = crest_cells(jnp.asarray(occ))
        c = metrics.crest3d(occ)
        assert abs(float(w) * CELL_MM - c["diameter_mm"]["mean"]) < 1e-4
        assert float(h) * CELL_MM == c["height_mm"]["mean"]


@pytest.mark.slow
def test_score_gradient_3d_sign_matches_exact_finite_differences():
    """Width-only loss below the target (the small 3D pile is 46-52 mm, the target 60): dL/dmu_grain > 0."""
    target = Target(60.0, 14.0, 1.0, 0.0)
    r = score_gradient(SMALL3, Friction(mu_grain=0.5), tau=0.05, target=target, seeds=32, steps=40)
    e = crest_at(Friction(mu_grain=[0.45, 0.55]), seeds=64, scene=SMALL3)
    fd = ((e["width_mm"][1] - 60) ** 2 - (e["width_mm"][0] - 60) ** 2) / 60**2 / 0.1
    assert fd > 0 and r["grad"]["mu_grain"] > 0, (fd, r)  # 0.25 and 0.10 when written (0.10, 0.19 other seeds)
    assert np.isfinite(list(r["grad"].values())).all()
    assert r["grad"]["mu_wall"] == 0.0
    assert 40 < r["width_mm"] < 60 and 0 < r["height_mm"] <= 5 * 3.5
