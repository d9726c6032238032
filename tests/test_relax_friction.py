"""The relaxed friction rule: binary equivalence, mass, bounds, gradients, no recompiles."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from calibrate.judge import default_scene
from calibrate.estimators.relaxed import compiled_estimator, relaxed_gradient
from calibrate.estimators.score import score_gradient
from jaxca import Friction, scenes
from jaxca.twin import gravity as relax
from jaxca.engine import State, make_step
from jaxca.twin.friction import relaxed_friction_run, relaxed_friction_step
from jaxca.rules import FRICTION, MOORE

NZ, NX = 8, 16
WALLS = np.zeros((NZ, NX), bool)
WALLS[:6, 2] = WALLS[:5, 13] = WALLS[0, 7] = True
KEYS = jax.random.split(jax.random.key(1), 32)


def _pile(rng, solid):
    occ = np.zeros((NZ, NX), bool)
    c = rng.integers(3, 13)
    for x in range(NX):
        occ[: max(0, int(rng.integers(2, NZ)) - abs(x - c)), x] = True
    return occ & ~solid & (rng.random((NZ, NX)) > 0.05)


# walls: 19 s, in the slow tier (the default tier's budget)
@pytest.mark.parametrize("solid", [None, pytest.param(WALLS, marks=pytest.mark.slow)], ids=["open", "walls"])
def test_binary_cold_relaxed_step_is_the_exact_step(rng, solid):
    """tau -> 0 on binary states: the relaxed step reproduces every deterministic exact step.

    A configuration counts as free of random ties when 32 different keys give
    the same exact step; many of those involve slides (the Moore step differs).
    """
    sol = np.zeros((NZ, NX), bool) if solid is None else solid
    scene = scenes.Scene("r", np.zeros((NZ, NX), bool), sol)
    exact = jax.jit(jax.vmap(make_step(scene, FRICTION), in_axes=(None, 0, None)))
    moore = jax.jit(make_step(scene, MOORE))
    relaxed = jax.jit(lambda p, fr, tau: relaxed_friction_step(p, fr, solid, tau=tau))
    checked = friction_moves = 0
    for trial in range(700):
        occ = _pile(rng, sol)
        mu = Friction(float(rng.choice([0.2, 0.5, 0.9, 1.3])), float(rng.choice([0.05, 0.2, 0.43])),
                      float(rng.choice([0.0, 0.43, 2.0])))
        state = State(jnp.asarray(occ), jnp.int32(0))
        outs = np.asarray(exact(state, KEYS, {"friction": mu}).occ)
        if not (outs == outs[0]).all():
            continue
        checked += 1
        friction_moves += bool((np.asarray(moore(state, KEYS[0], {}).occ) != outs[0]).any())
        p = np.asarray(relaxed(jnp.asarray(occ, jnp.float32), mu, 1e-7))
        np.testing.assert_allclose(p, outs[0], atol=1e-5, err_msg=f"trial {trial}, mu {mu}")
    assert checked >= 100 and friction_moves >= 40, (checked, friction_moves)


# the middle two temperatures in the slow tier (the default tier's budget)
@pytest.mark.parametrize("tau", [1e-4, pytest.param(1e-2, marks=pytest.mark.slow),
                                 pytest.param(1.0, marks=pytest.mark.slow), 10.0])
def test_fractional_states_keep_mass_and_bounds(rng, tau):
    step = jax.jit(lambda p, fr, tau: relaxed_friction_step(p, fr, WALLS, tau=tau))
    for _ in range(10):
        p = jnp.asarray(rng.random((NZ, NX)) * (rng.random((NZ, NX)) < 0.7) * ~WALLS, jnp.float32)
        mu = Friction(0.3, 0.05, 0.4)
        m0 = float(p.sum())
        for _ in range(5):
            p = step(p, mu, tau)
        assert abs(float(p.sum()) - m0) < 1e-4 * m0
        assert float(p.min()) >= -1e-6 and float(p.max()) <= 1 + 1e-6
        assert float(jnp.abs(jnp.where(WALLS, p, 0.0)).max()) < 1e-6


def test_huge_friction_is_the_relaxed_moore_rule(rng):
    p = jnp.asarray(rng.random((NZ, NX)), jnp.float32)
    np.testing.assert_allclose(relaxed_friction_step(p, Friction(1e6, 1e6, 1e6), tau=0.1), relax.moore_step(p),
                               atol=1e-6)


SCENE = default_scene()


def test_relaxed_cylinder_run_conserves_mass_and_narrows_with_mu_floor():
    run = jax.jit(lambda fr: relaxed_friction_run(SCENE, fr, 150, tau=0.5))
    widths = []
    for mf in (0.2, 0.43, 0.7):
        p = run(Friction(0.9, mf, 0.43))
        assert abs(float(p.sum()) - SCENE.init.sum()) < 1e-3
        widths.append(float(relax.soft_width_cells(p)))
    assert widths[0] > widths[1] > widths[2]


@pytest.mark.slow  # 16 gradients of each estimator under debug_nans: about 30 s (the default tier's budget)
def test_gradients_finite_under_debug_nans_and_no_recompile():
    """No NaN or inf in either estimator at tau in {1, 0.1, 0.01, 0.001}; mu and tau never recompile."""
    from calibrate.estimators.score import compiled_estimator as score_estimator

    fn = compiled_estimator(SCENE, 60, False, False)
    sfn = score_estimator(SCENE, 60)
    before, sbefore = fn._cache_size(), sfn._cache_size()
    with jax.debug_nans(True):
        for tau in (1.0, 0.1, 0.01, 0.001):
            for mf in (0.2, 0.6):
                r = relaxed_gradient(SCENE, Friction(mu_floor=mf), tau=tau, steps=60)
                assert np.isfinite(list(r["grad"].values())).all() and np.isfinite(r["loss"])
                x = relaxed_gradient(SCENE, Friction(mu_floor=mf), tau=tau, steps=60, exact_crest=(170.0, 40.0))
                assert np.isfinite(list(x["grad"].values())).all()
                s = score_gradient(SCENE, Friction(mu_floor=mf), tau=tau, seeds=4, steps=60)
                assert np.isfinite(list(s["grad"].values())).all()
    # One compilation each for every mu and tau (two for the relaxed one: its exact-residual flag is a Python bool).
    assert fn._cache_size() - before <= 2 and sfn._cache_size() - sbefore <= 1


def test_float64_agrees_with_float32():
    mu = Friction(0.9, 0.3, 0.43)
    p32 = relaxed_friction_run(SCENE, jax.tree.map(jnp.float32, mu), 100, tau=jnp.float32(0.5))
    with jax.enable_x64(True):
        p64 = relaxed_friction_run(SCENE, jax.tree.map(jnp.float64, mu), 100, tau=jnp.float64(0.5))
        assert p64.dtype == jnp.float64
        w64 = float(relax.soft_width_cells(p64))
    assert abs(float(relax.soft_width_cells(p32)) - w64) < 1e-3 * w64


@pytest.mark.slow  # 31 s (the default tier's budget)
def test_exact_residual_is_the_relaxed_jacobian_applied_to_the_given_crest():
    """grad(exact_crest = c) = J^T dL/dcrest(c): c = the relaxed crest gives the relaxed gradient; c = target gives 0."""
    a = relaxed_gradient(SCENE, Friction(), tau=0.5, steps=60)
    b = relaxed_gradient(SCENE, Friction(), tau=0.5, steps=60, exact_crest=(a["width_mm"], a["height_mm"]))
    assert b["loss"] == pytest.approx(a["loss"], rel=1e-6)
    for k in a["grad"]:
        assert b["grad"][k] == pytest.approx(a["grad"][k], rel=1e-4, abs=1e-7)
    z = relaxed_gradient(SCENE, Friction(), tau=0.5, steps=60, exact_crest=(155.0, 30.0))
    assert z["loss"] == pytest.approx(0.0, abs=1e-9) and all(v == 0.0 for v in z["grad"].values())
    # A wider-than-target crest pushes mu_floor up (the relaxed dW/dmu_floor is negative).
    w = relaxed_gradient(SCENE, Friction(), tau=0.5, steps=60, exact_crest=(200.0, 30.0))
    assert w["grad"]["mu_floor"] < 0 and w["width_mm"] == a["width_mm"]


@pytest.mark.slow  # 28 s (the default tier's budget)
def test_detached_gradient_is_finite_and_differs():
    full = relaxed_gradient(SCENE, Friction(mu_floor=0.25), tau=0.05, steps=60)
    det = relaxed_gradient(SCENE, Friction(mu_floor=0.25), tau=0.05, steps=60, detach_forces=True)
    assert np.isfinite(list(det["grad"].values())).all() and det["loss"] == full["loss"]
    assert det["grad"]["mu_floor"] != full["grad"]["mu_floor"]


@pytest.mark.slow  # 16 s (the default tier's budget)
def test_hand_written_scan_gradients_equal_autodiff():
    """The custom reverse-mode rules of the row recursions give autodiff's gradients (ties of max included)."""
    from jaxca.twin import friction as rf

    rng = np.random.default_rng(4)
    for shape in [(9,), (4, 11)]:
        a = jnp.asarray(rng.normal(size=shape), jnp.float32).at[..., 3].set(0.0)
        beta = jnp.asarray(rng.random(shape), jnp.float32)
        m = jnp.asarray((rng.random(shape) < 0.7) * rng.random(shape), jnp.float32)
        weights = jnp.asarray(rng.normal(size=shape), jnp.float32)
        cases = [(lambda x, y, r=r: rf.affine_walk(x, y, r), lambda x, y, r=r: rf.affine_walk_scan(x, y, r), a, beta)
                 for r in (False, True)]
        cases += [(rf.lindley_walk, rf.lindley_walk_scan, x, m) for x in (a, jnp.zeros(shape))]
        for custom, plain, x, y in cases:
            def loss(f):
                return lambda x, y: jnp.sum(weights * jnp.sin(f(x, y)))
            np.testing.assert_array_equal(custom(x, y), plain(x, y))
            for g1, g2 in zip(jax.grad(loss(custom), (0, 1))(x, y), jax.grad(loss(plain), (0, 1))(x, y)):
                np.testing.assert_allclose(g1, g2, rtol=1e-5, atol=1e-6)
