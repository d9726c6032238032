"""The twin of the disordered rule and the pathwise estimator: probabilities, limits, finiteness, the exact forward."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from calibrate.estimators.pathwise import compiled_estimator as pathwise_estimator
from calibrate.estimators.pathwise import pathwise_gradient
from calibrate.judge import crest_at, small_scene
from jaxca import Friction
from jaxca.twin.friction import exceed_prob, gate_prob, relaxed_friction_run, relaxed_friction_step

SMALL = small_scene()


def _mc_exceed(c, push, sigma, rng, n=400_000):
    """P(sum f_i c_i < push) by sampling the exact rule's mean-1 log-normal factors."""
    xi = rng.standard_normal((n, len(c)))
    f = np.exp(sigma * xi - sigma**2 / 2)
    return float(np.mean(f @ np.asarray(c) < push))


@pytest.mark.parametrize("sigma", [0.1, 0.3, 1.0])
def test_one_grain_probability_is_exact(rng, sigma):
    for c, push in ((1.0, 0.9), (2.0, 2.3), (0.5, 0.2)):
        want = _mc_exceed([c], push, sigma, rng)
        got = float(exceed_prob(jnp.float32(push - c), jnp.float32(c), jnp.float32(c * c), sigma))
        assert abs(got - want) < 3e-3, (c, push, got, want)


@pytest.mark.parametrize("sigma", [0.2, 0.5])
def test_body_sum_is_fenton_wilkinson_close(rng, sigma):
    """Several grains: the log-normal sum approximation within 0.02 of sampled sums (bodies of 2-6 grains)."""
    for _ in range(6):
        c = rng.uniform(0.3, 3.0, rng.integers(2, 7))
        m, q = c.sum(), (c * c).sum()
        for ratio in (0.85, 1.0, 1.15):
            want = _mc_exceed(c, ratio * m, sigma, rng, 200_000)
            got = float(exceed_prob(jnp.float32((ratio - 1) * m), jnp.float32(m), jnp.float32(q), sigma))
            assert abs(got - want) < 0.02, (c, ratio, got, want)


def test_limits_and_edges():
    e = jnp.array([-1.0, -1e-3, 1e-3, 1.0])
    # sigma 0: the hard test; no friction: the hard test; a push below the tolerance never slides.
    np.testing.assert_array_equal(exceed_prob(e, jnp.full(4, 2.0), jnp.full(4, 4.0), 0.0), [0, 0, 1, 1])
    np.testing.assert_array_equal(exceed_prob(e, jnp.zeros(4), jnp.zeros(4), 0.3), [0, 0, 1, 1])
    assert float(exceed_prob(jnp.float32(-2.5), jnp.float32(2.0), jnp.float32(4.0), 0.3)) == 0.0
    # The probability rises with the excess and falls as friction rises at a fixed push.
    p = np.asarray(exceed_prob(jnp.linspace(-1.5, 3.0, 50), jnp.full(50, 2.0), jnp.full(50, 4.0), 0.3))
    assert np.all(np.diff(p) >= 0) and p[0] < 0.01 and p[-1] > 0.99
    # The gate: 1/2 on equal coefficients, the hard gate at sigma 0, monotone in mu_g.
    assert float(gate_prob(jnp.float32(0.7), jnp.float32(0.7), 0.2)) == pytest.approx(0.5)
    assert float(gate_prob(jnp.float32(0.7), jnp.float32(0.7), 0.0)) == 1.0
    assert float(gate_prob(jnp.float32(0.3), jnp.float32(0.7), 0.0)) == 0.0
    g = np.asarray(gate_prob(jnp.linspace(0.1, 2.0, 20), jnp.float32(0.5), 0.3))
    assert np.all(np.diff(g) > 0)


def test_gradients_finite_under_debug_nans_at_extreme_sigma_and_mu():
    f = jax.jit(jax.grad(lambda th: relaxed_friction_run(SMALL, th, 40, disordered=True)[0].sum()))
    with jax.debug_nans(True):
        for sigma in (0.0, 1e-4, 0.2, 1.0, 3.0):
            for mu in (0.0, 1e-6, 0.5, 1e6):
                th = jax.tree.map(jnp.float32, Friction(mu, mu, mu, sigma))
                g = f(th)
                assert all(np.isfinite(float(v)) for v in g.as_dict().values()), (sigma, mu, g)
        # The exceed probability itself, at every corner (zero resist, exact ties, huge ratios).
        grad = jax.grad(lambda e, m, q, s: exceed_prob(e, m, q, s), argnums=(0, 1, 2, 3))
        for args in [(0.0, 0.0, 0.0, 0.0), (1e-30, 1e-30, 1e-60, 0.2), (-1.0, 1.0, 1.0, 0.2), (5.0, 1e-7, 1e-14, 3.0),
                     (1e3, 1.0, 1.0, 1e-4)]:
            assert all(np.isfinite(float(v)) for v in grad(*[jnp.float32(a) for a in args]))


# the extremes, about 10 s each, in the slow tier (the default tier's budget)
@pytest.mark.parametrize("sigma", [pytest.param(1e-4, marks=pytest.mark.slow), 0.2,
                                   pytest.param(3.0, marks=pytest.mark.slow)])
def test_disordered_twin_keeps_mass_and_bounds(rng, sigma):
    step = jax.jit(lambda p, th: relaxed_friction_step(p, th, None, disordered=True))
    th = Friction(0.6, 0.3, 0.3, sigma)
    for _ in range(5):
        p = jnp.asarray(rng.random((8, 16)) * (rng.random((8, 16)) < 0.7), jnp.float32)
        m0 = float(p.sum())
        for _ in range(5):
            p = step(p, th)
        assert abs(float(p.sum()) - m0) < 1e-4 * m0
        assert float(p.min()) >= -1e-6 and float(p.max()) <= 1 + 1e-6


@pytest.mark.slow  # 16 s (the default tier's budget)
def test_sigma_zero_twin_is_the_cold_twin_on_binary_piles(rng):
    """At sigma 0 every disordered test is the hard one: the cold (tau -> 0) twin on binary piles."""
    cold = jax.jit(lambda p, th: relaxed_friction_step(p, th, None, tau=1e-7))
    dis = jax.jit(lambda p, th: relaxed_friction_step(p, th, None, disordered=True))
    mu = Friction(0.9, 0.2, 0.43)
    differ = 0
    for _ in range(40):
        occ = np.zeros((8, 16), np.float32)
        c = rng.integers(3, 13)
        for x in range(16):
            occ[: max(0, int(rng.integers(2, 8)) - abs(x - c)), x] = 1.0
        a = np.asarray(cold(jnp.asarray(occ), mu))
        b = np.asarray(dis(jnp.asarray(occ), mu.replace(sigma=0.0)))
        differ += not np.allclose(a, b, atol=1e-5)
    assert differ == 0


@pytest.mark.slow
def test_pathwise_forward_is_the_exact_ca_and_changing_mu_does_not_recompile():
    """The straight-through estimate's crest is the exact disordered ensemble's (same keys), bit for bit."""
    pt = Friction(0.9, 0.2, 0.2, 0.2)
    r = pathwise_gradient(SMALL, pt, seeds=8, seed=3, steps=120)
    ev = crest_at(pt, seeds=8, seed=3, scene=SMALL)
    assert r["unsettled"] == 0 and ev["settled"][0] == 1.0
    assert r["width_mm"] == pytest.approx(float(ev["width_mm"][0]), abs=1e-4)
    assert r["height_mm"] == pytest.approx(float(ev["height_mm"][0]), abs=1e-4)
    for n in ("mu_grain", "mu_floor"):
        assert np.isfinite(r["dcrest"][n]).all() and np.isfinite(r["grad"][n])
    fn = pathwise_estimator(SMALL, 120)
    before = fn._cache_size()
    pathwise_gradient(SMALL, pt.replace(mu_floor=0.35, sigma=0.3), seeds=8, seed=3, steps=120)
    assert fn._cache_size() == before
    with pytest.raises(ValueError, match="sigma > 0"):
        pathwise_gradient(SMALL, pt.replace(sigma=0.0), seeds=8, steps=120)


@pytest.mark.slow
def test_3d_twin_jacobian_and_pathwise_forward_on_the_small_3d_scene():
    """On the cubic lattice: the disordered twin's Jacobian is finite and the straight-through forward pass is the
    exact disordered ensemble (same keys), as in 2D.  At (0.4, 0.43) the twin's height rises with mu_grain, as the
    exact crest's does (+6.4 +- 0.6 mm per unit, docs/gradcheck/gradcheck_3d.md): its centre column's top grain
    slides off a symmetric peak at low grain friction (docs/relaxation.md section 11, "The height")."""
    from calibrate.estimators.relaxed import relaxed_gradient

    sc = small_scene(3)
    pt = Friction(0.48, 0.43, 0.43, 0.2)
    r = relaxed_gradient(sc, pt, steps=40)
    assert all(np.isfinite(r["dcrest"][n]).all() for n in ("mu_grain", "mu_floor"))
    assert abs(r["mass"] - sc.init.sum()) < 1e-2
    low = relaxed_gradient(sc, pt.replace(mu_grain=0.4), steps=40)["dcrest"]["mu_grain"]
    assert np.isfinite(low).all() and low[0] < 0.0 and low[1] > 1.0, low
    pw = pathwise_gradient(sc, pt, seeds=4, seed=2, steps=40)
    ev = crest_at(pt, seeds=4, seed=2, scene=sc)
    assert pw["unsettled"] == 0 and ev["settled"][0] == 1.0
    assert pw["width_mm"] == pytest.approx(float(ev["width_mm"][0]), abs=1e-3)
    assert pw["height_mm"] == pytest.approx(float(ev["height_mm"][0]), abs=1e-3)


@pytest.mark.slow
def test_one_disordered_twin_step_is_nearer_the_exact_disordered_expectation_than_the_hard_twin(rng):
    """One step from a binary pile: quenched and annealed disorder coincide, so the exact rule's mean over
    1024 fields is the target.  The disordered twin (sigma 0.3) must be nearer it than the same twin at
    sigma 0 (hard thresholds), summed over 30 random piles: a check of the excess, M and Q wiring."""
    from jaxca import scenes
    from jaxca.engine import State, make_step
    from jaxca.rules.friction import FRICTION_DISORDER

    nz, nx = 8, 16
    scene = scenes.Scene("r", np.zeros((nz, nx), bool), np.zeros((nz, nx), bool))
    exact = jax.jit(jax.vmap(make_step(scene, FRICTION_DISORDER), in_axes=(None, 0, None)))
    twin = jax.jit(lambda p, th: relaxed_friction_step(p, th, None, disordered=True))
    keys = jax.random.split(jax.random.key(3), 1024)
    soft = hard = 0.0
    for _ in range(30):
        occ = np.zeros((nz, nx), bool)
        c = rng.integers(3, 13)
        for x in range(nx):
            occ[: max(0, int(rng.integers(2, nz)) - abs(x - c)), x] = True
        mu = Friction(float(rng.choice([0.3, 0.6, 0.9])), float(rng.choice([0.1, 0.2, 0.43])), 0.43)
        want = np.asarray(exact(State(jnp.asarray(occ), jnp.int32(0)), keys,
                                {"friction": mu.replace(sigma=0.3)}).occ).mean(0)
        p = jnp.asarray(occ, jnp.float32)
        soft += np.abs(np.asarray(twin(p, mu.replace(sigma=0.3))) - want).sum()
        hard += np.abs(np.asarray(twin(p, mu.replace(sigma=0.0))) - want).sum()
    assert soft < hard, (soft, hard)
