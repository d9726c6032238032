"""The coupled-alternative-path (StochasticAD) estimator and the flip / logit-shift entries of the random rule."""
import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from calibrate.estimators.coupled import compiled_estimator, coupled_runs, coupled_gradient
from calibrate.estimators.score import stochastic_rule_for
from calibrate.judge import small_scene
from jaxca import Friction
from jaxca.engine import State, ensemble_keys, make_step, resolve_params
from jaxca.metrics import crest_mm

SCENE = small_scene()
RULE = stochastic_rule_for(SCENE)
STEPS = 60
NAMES = ("mu_grain", "tau")  # mu_floor: see the unbiasedness test
POINT = {"mu_floor": 0.25, "tau": 0.1}  # mu_grain 0.9: the crest moves with mu_grain and tau here
SEEDS = 256


def _split(params):
    """A flat ``{mu_..., tau}`` point as the estimator's arguments: ``(Friction, tau)``."""
    return Friction(**{k: v for k, v in params.items() if k != "tau"}), params["tau"]


def _theta(params):
    friction, tau = _split(params)
    return jax.tree.map(lambda v: v[0], resolve_params(SCENE, RULE, {"friction": friction, "tau": tau}, 1))


@functools.cache
def _runner():
    """Jitted: final occupancies and per-step log-probabilities of the plain random rule over keys."""
    step = make_step(SCENE, RULE, with_aux=True)

    def one(key, theta, extra):
        def body(s, _):
            new, aux = step(s, key, {**theta, **extra})
            return new, aux[-1]

        final, lp = jax.lax.scan(body, State(jnp.asarray(SCENE.init), jnp.int32(0)), None, length=STEPS)
        return final.occ, lp

    return jax.jit(jax.vmap(one, in_axes=(0, None, None)))


def _run(theta, keys, extra=None):
    return _runner()(keys, theta, extra or {})


@pytest.fixture(scope="module")
def estimate():
    return coupled_gradient(SCENE, *_split(POINT), seeds=SEEDS, steps=STEPS, names=NAMES)


@pytest.mark.slow  # the estimator fixture compiles for about 40 s (the default tier's budget)
def test_without_a_flip_the_rule_is_the_stochastic_rule_bit_for_bit(estimate):
    theta, keys = _theta(POINT), ensemble_keys(0, SEEDS)
    slots = (2,) + SCENE.shape
    occ, lp = _run(theta, keys)
    zero = {"flip": jnp.zeros(slots, bool), "z_shift": jnp.zeros(slots, jnp.float32)}
    occ0, lp0 = _run(theta, keys, zero)
    np.testing.assert_array_equal(occ, occ0)
    np.testing.assert_array_equal(lp, lp0)
    # The estimator's primal runs (stepped under jax.linearize) are these runs: the same crest per member.
    np.testing.assert_array_equal(np.stack(crest_mm(occ, 2), -1).astype(np.float32), estimate["member_crest"])
    assert min(estimate["weight"].values()) > 0  # decisions with alternatives were live


@pytest.mark.slow  # 33 s (the default tier's budget)
def test_a_flip_inverts_exactly_one_decision():
    theta, keys = _theta(POINT), ensemble_keys(0, SEEDS)
    runs = coupled_runs(SCENE, STEPS, NAMES)
    occ, _ = _run(theta, keys)
    state = State(jnp.asarray(occ[0]), jnp.int32(STEPS))  # a settling pile still has pushed chains
    hw = jax.jit(runs.head_weights)
    _, g, w = hw(state, keys[0], theta, jnp.zeros(runs.slots, bool))
    g = np.asarray(g)
    heads = np.flatnonzero(g)
    assert heads.size >= 2, "no chain heads to flip"
    for c in heads[[0, -1]]:
        mask = np.zeros(g.size, bool)
        mask[c] = True
        _, g2, _ = hw(state, keys[0], theta, jnp.asarray(mask.reshape(g.shape)))
        d = (np.asarray(g2) - g).reshape(-1)
        want = np.zeros_like(d)
        want[c] = -1.0 if g.reshape(-1)[c] > 0 else 1.0  # g = fire - p: an inverted draw moves it by -+1
        np.testing.assert_allclose(d, want, atol=1e-6)
    assert np.all(np.asarray(w) >= 0) and np.all(np.asarray(w)[:, g == 0] == 0)


def _crn_difference(name, h, seeds=SEEDS, seed=1):
    """Central difference of the random model's ensemble-mean width, common random numbers: (mean, sem)."""
    keys = ensemble_keys(seed, seeds)
    base = {"mu_grain": 0.9, **POINT}
    width = lambda v: np.asarray(crest_mm(_run(_theta({**base, name: v}), keys)[0], 2)[0], float)
    d = (width(base[name] + h) - width(base[name] - h)) / (2 * h)
    return d.mean(), d.std(ddof=1) / np.sqrt(seeds)


@pytest.mark.slow  # uses the 40-second estimator fixture
@pytest.mark.parametrize("name, h", [("mu_grain", 0.04), ("tau", 0.02)])
def test_unbiased_against_common_random_number_differences(estimate, name, h):
    """dE[width]/dtheta of the coupled estimator against CRN central differences of the same random model.

    tau enters only through the sampled decisions, so it checks the estimator alone; mu_grain also moves
    unsampled thresholds (chain membership, body extents), which are small at this point.  (mu_floor is
    not checked: there the unsampled thresholds dominate, see :mod:`calibrate.estimators.coupled`.)
    """
    fd, fd_sem = _crn_difference(name, h)
    cp, cp_sem = estimate["dcrest"]["width_mm"][name], estimate["dcrest_sem"]["width_mm"][name]
    print(f"{name}: coupled {cp:.2f} +- {cp_sem:.2f}, CRN difference {fd:.2f} +- {fd_sem:.2f}")
    assert abs(fd) > 3 * fd_sem, (fd, fd_sem)  # the crest clearly moves
    assert np.sign(cp) == np.sign(fd), (cp, cp_sem, fd, fd_sem)
    assert abs(cp - fd) < 3 * np.hypot(cp_sem, fd_sem), (cp, cp_sem, fd, fd_sem)


@pytest.mark.slow  # uses the 40-second estimator fixture
def test_finite_and_no_recompile_when_mu_changes(estimate):
    other = coupled_gradient(SCENE, Friction(mu_grain=0.7, mu_floor=0.35), tau=0.15, seeds=SEEDS, steps=STEPS,
                             names=NAMES, seed=5)
    assert compiled_estimator(SCENE, STEPS, NAMES)._cache_size() == 1
    for r in (estimate, other):
        vals = [r["width_mm"], r["height_mm"], r["loss"]]
        for key in ("grad", "grad_sem", "weight"):
            vals += list(r[key].values())
        for key in ("dcrest", "dcrest_sem"):
            vals += [v for d in r[key].values() for v in d.values()]
        assert np.isfinite(vals).all()
        assert set(r["grad"]) == set(NAMES) and set(r["dcrest"]) == {"width_mm", "height_mm"}
    assert other["dcrest"]["width_mm"] != estimate["dcrest"]["width_mm"]
    with pytest.raises(ValueError, match="seeds"):
        coupled_gradient(SCENE, *_split(POINT), seeds=1)
    with pytest.raises(ValueError, match="names"):
        coupled_gradient(SCENE, *_split(POINT), names=("lift",))
