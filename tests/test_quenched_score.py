"""The score-function estimator of the quenched disordered CA (calibrate.estimators.quenched_score)."""
import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxca.engine.step as step_module
from calibrate.estimators.quenched_score import compiled_members, quenched_score_gradient
from calibrate.judge import crest_at
from jaxca import Friction, scenes
from jaxca.engine import State, ensemble_keys, make_step, resolve_params
from jaxca.rules import MOORE, threshold_rule

TINY = scenes.cylinder(5, 4, margin=8)  # 20 grains, settles in under 10 steps
WALLED = scenes.cylinder(5, 4, margin=8, lift_speed=0.25)  # the pipe's walls stand for 16 steps
TINY3 = scenes.cylinder3d(diameter=3, height=3, margin=2)
DYN = dict(mu_grain_dynamic=0.4, mu_floor_dynamic=0.2)
REAL_SITE_BITS = step_module.site_bits
STEPS = 30


def _params(scene, rule, fr):
    return jax.tree.map(lambda v: v[0], resolve_params(scene, rule, {"friction": fr}, 1))


@functools.lru_cache(maxsize=None)
def _runner(scene, rule, with_reads, steps):
    """One member's trajectory (occ per step) and its reads, jitted once: ``run(key, bits, params)``, ``bits``
    the member's quenched site words (the engine's are ``site_bits(key, shape)``; these replace them)."""
    real_step_bits = step_module.step_bits
    step_module.step_bits = lambda k, t, shape, planes: real_step_bits(k[0], t, shape, planes)
    step_module.site_bits = lambda k, shape: k[1]
    try:
        step = make_step(scene, rule, with_reads=with_reads)
        occ0 = jnp.asarray(scene.init)

        def run(key, bits, params):
            def body(st, _):
                out = step(st, (key, bits), params)
                new, reads = out if with_reads else (out, {})
                return new, (new.occ, reads)

            st = State(occ0, jnp.int32(0), jnp.zeros_like(occ0) if rule.tracks_motion else None)
            return jax.lax.scan(body, st, None, length=steps)[1]

        compiled = jax.jit(run).lower(ensemble_keys(0, 1)[0], jnp.zeros(scene.shape, jnp.uint32),
                                      _params(scene, rule, Friction(sigma=0.1, **(DYN if rule.dynamic else {}))))
        compiled = compiled.compile()
    finally:
        step_module.step_bits, step_module.site_bits = real_step_bits, REAL_SITE_BITS
    return compiled


def _run(scene, rule, fr, key, steps, with_reads, bits=None):
    """One member's trajectory (occ per step) and its reads; ``bits`` replaces the member's quenched site words."""
    bits = REAL_SITE_BITS(key, scene.shape) if bits is None else bits
    frames, reads = _runner(scene, rule, with_reads, steps)(key, bits, _params(scene, rule, fr))
    return np.asarray(frames), {k: np.asarray(v) for k, v in reads.items()}


CASES = [
    (WALLED, False, Friction(0.5, 0.3, 0.4, sigma=0.3)),
    (WALLED, True, Friction(0.5, 0.3, 0.4, sigma=0.3, **DYN)),
    pytest.param(TINY3, False, Friction(0.5, 0.3, sigma=0.3), marks=pytest.mark.slow),  # 3D: its compile is long
]


@pytest.mark.parametrize("scene,dynamic,fr", CASES)
def test_recording_reads_leaves_the_rule_unchanged_bit_for_bit(scene, dynamic, fr):
    rule = threshold_rule(scene.ndim, True, dynamic)
    key = ensemble_keys(4, 1)[0]
    plain, _ = _run(scene, rule, fr, key, STEPS, False)
    rec, reads = _run(scene, rule, fr, key, STEPS, True)
    np.testing.assert_array_equal(plain, rec)
    assert not np.array_equal(plain[0], plain[-1])  # something moved
    assert set(reads) == ({"mu_grain", "mu_floor"} | ({"mu_grain_dynamic", "mu_floor_dynamic"} if dynamic else set()))
    assert any(r.any() for r in reads.values())


@pytest.mark.parametrize("scene,dynamic,fr", CASES)
def test_sites_never_read_do_not_change_the_run(scene, dynamic, fr):
    """The definition of "read": new quenched words on every site the run never read give the same run."""
    rule = threshold_rule(scene.ndim, True, dynamic)
    for i in range(3):
        key = ensemble_keys(9, 3)[i]
        bits = REAL_SITE_BITS(key, scene.shape)
        frames, reads = _run(scene, rule, fr, key, STEPS, True, bits=bits)
        read = np.any([r.any(axis=0) for r in reads.values()], axis=0)
        assert read.any() and not read.all()
        other = jax.random.bits(jax.random.key(100 + i), scene.shape, jnp.uint32)
        changed = jnp.where(jnp.asarray(read), bits, other)
        frames2, reads2 = _run(scene, rule, fr, key, STEPS, True, bits=changed)
        np.testing.assert_array_equal(frames, frames2)
        for k in reads:
            np.testing.assert_array_equal(reads[k], reads2[k])
        # ... while new words on the read sites change the 2D runs (the check is not vacuous there)
        if scene.ndim == 2 and i == 0:
            frames3, _ = _run(scene, rule, fr, key, STEPS, True, bits=jnp.where(jnp.asarray(read), other, bits))
            assert not np.array_equal(frames, frames3)


def test_the_estimate_agrees_with_a_many_member_finite_difference():
    """d E[crest] / d mu_grain on the tiny scene: the score against a CRN central difference (half step 0.02,
    8192 members), within 4 combined standard errors.  (mu_floor's derivatives there are too small for a
    sem under a quarter of them at this size; docs/gradcheck/quenched_score/run.py bias checks them.)"""
    fr = Friction(mu_grain=0.6, mu_floor=0.3, sigma=0.2)
    est = quenched_score_gradient(TINY, fr, seeds=8192, seed=11, steps=20)
    assert est["settled_fraction"] == 1.0 and all(est["exact"].values())
    h, n = 0.02, 8192
    for name in ("mu_grain",):
        ev = crest_at(Friction.stack([fr.replace(**{name: getattr(fr, name) + s * h}) for s in (-1, 1)]),
                      seeds=n, seed=12, scene=TINY)
        for qi, q in enumerate(("width", "height")):
            d = (ev[f"{q}_all"][1].astype(np.float64) - ev[f"{q}_all"][0]) / (2 * h)
            fd, fd_sem = d.mean(), d.std(ddof=1) / np.sqrt(n)
            v, s = est["dcrest"][name][qi], est["dcrest_sem"][name][qi]
            assert abs(v - fd) < 4 * np.hypot(s, fd_sem), (name, q, v, s, fd, fd_sem)
            assert s < 0.25 * abs(fd)  # a measurement, not noise around anything


def test_changing_mu_and_sigma_does_not_recompile():
    scene = scenes.cylinder(4, 3, margin=6)  # a scene no other test runs
    for fr in (Friction(0.6, 0.3, sigma=0.2), Friction(0.9, 0.43, 0.5, sigma=0.3), Friction(1.2, 0.2, sigma=0.1)):
        quenched_score_gradient(scene, fr, seeds=4, steps=12)
    assert compiled_members(scene, 12, False)._cache_size() == 1


@pytest.mark.parametrize("scene,fr", [
    (TINY3, Friction(0.6, 0.3, sigma=0.2)),
    (TINY, Friction(0.6, 0.3, sigma=0.2, **DYN)),
    (TINY, Friction(1e4, 1e4, sigma=0.2)),  # nothing slides: the Moore rule, whose crest no xi moves
])
def test_no_nan_and_the_directions(scene, fr):
    est = quenched_score_gradient(scene, fr, seeds=16, steps=20)
    vals = [v for d in ("dcrest", "dcrest_sem") for vs in est[d].values() for v in vs]
    vals += list(est["grad"].values()) + list(est["grad_sem"].values())
    assert np.all(np.isfinite(vals))
    if fr.dynamic:
        assert set(est["dcrest"]) == {"grain_contact", "floor_contact", "mu_grain", "mu_floor", "mu_grain_dynamic",
                                      "mu_floor_dynamic"}
        # one factor per site scales a contact's static and dynamic mu alike: the pairs are scoreable, the
        # dynamic coefficient alone is not where a grain was tested both at rest and in motion
        assert est["exact"]["grain_contact"] and est["exact"]["floor_contact"]
        assert est["mixed_fraction"]["mu_grain_dynamic"] > 0
    else:
        assert set(est["dcrest"]) == {"mu_grain", "mu_floor"} and all(est["exact"].values())


def test_bad_inputs():
    with pytest.raises(ValueError, match="sigma > 0"):
        quenched_score_gradient(TINY, Friction(0.6, 0.3), seeds=4, steps=5)
    with pytest.raises(ValueError, match=">= 2 seeds"):
        quenched_score_gradient(TINY, Friction(0.6, 0.3, sigma=0.2), seeds=1, steps=5)
    with pytest.raises(ValueError, match="mu_floor = 0 cannot be scaled"):
        quenched_score_gradient(TINY, Friction(0.6, 0.0, sigma=0.2), seeds=4, steps=5)
    with pytest.raises(ValueError, match="has no site reads"):
        make_step(TINY, MOORE, with_reads=True)
