"""The mean-field relaxation of the Moore rule (foundation of the differentiable twin)."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxca import metrics, scenes, simulate
from jaxca.twin import gravity as relax
from jaxca.engine import State, make_step
from jaxca.rules import MOORE

relaxed_step = jax.jit(relax.moore_step)


def test_mass_conserved_and_bounded(rng):
    p = jnp.asarray(rng.random((12, 20)), jnp.float32)
    solid = jnp.asarray(rng.random((12, 20)) < 0.1)
    p = jnp.where(solid, 0.0, p)
    m0 = float(p.sum())
    for _ in range(30):
        p = relaxed_step(p, solid)
        assert abs(float(p.sum()) - m0) < 1e-4 * m0
        assert float(p.min()) >= -1e-6 and float(p.max()) <= 1 + 1e-6
        assert float(jnp.abs(jnp.where(solid, p, 0.0)).max()) < 1e-6


def _tie_free(occ, solid):
    """True when no grain's Moore move needs a coin and no target has two diagonal proposers."""
    nz, nx = occ.shape
    blk = lambda z, x: True if not (0 <= z < nz and 0 <= x < nx) else bool(occ[z, x] or solid[z, x])
    targets = {}
    for z in range(nz):
        for x in range(nx):
            if not occ[z, x] or not blk(z - 1, x):
                continue
            dl, dr, l, r = blk(z - 1, x - 1), blk(z - 1, x + 1), blk(z, x - 1), blk(z, x + 1)
            if not dl and not dr and l == r:
                return False  # a coin toss
            if not dl and (dr or (r and not l)):
                t = (z - 1, x - 1)
            elif not dr:
                t = (z - 1, x + 1)
            else:
                continue
            targets[t] = targets.get(t, 0) + 1
    for (z, x), n in targets.items():
        if n > 1 and not (z + 1 < nz and occ[z + 1, x] and not solid[z, x]):
            return False  # two diagonal proposers and no grain from above: a coin toss
    return True


def test_binary_states_reproduce_the_exact_step(rng):
    """On binary p without random ties, one relaxed step is the exact Moore step."""
    scene = scenes.Scene("r", np.zeros((9, 12), bool), np.zeros((9, 12), bool))
    exact = jax.jit(make_step(scene, MOORE))
    checked = 0
    while checked < 25:
        occ = rng.random((9, 12)) < 0.5
        if not _tie_free(occ, np.zeros_like(occ)):
            continue
        new = exact(State(jnp.asarray(occ), jnp.int32(0)), jax.random.key(checked), {}).occ
        soft = relaxed_step(jnp.asarray(occ, jnp.float32), None)
        np.testing.assert_allclose(np.asarray(soft), np.asarray(new, np.float32), atol=1e-6)
        checked += 1


def test_mean_field_matches_the_exact_ensemble_on_the_cylinder():
    """The expected-flux Moore rule tracks the 512-seed mean occupancy."""
    scene = scenes.cylinder(21, 14)
    ens = simulate(scene, MOORE, seeds=512, seed=0)
    mean = ens.occ.mean(axis=0)
    p = jax.jit(relax.relaxed_run, static_argnums=(1,))(jnp.asarray(scene.init, jnp.float32), 60)
    l1 = float(np.abs(np.asarray(p) - mean).sum()) / scene.n_grains
    assert l1 < 0.02
    w, h = relax.soft_crest_mm(p)
    c = metrics.crest(ens.occ)
    assert abs(float(w) - c["width_mm"]["mean"]) < 3.5
    assert abs(float(h) - 49.0) < 0.5


def test_soft_metrics_equal_exact_metrics_on_binary_settled_piles():
    res = simulate(scenes.cylinder(21, 14), MOORE, seeds=8, seed=2)
    for occ in res.occ:
        w, h = relax.soft_crest_mm(jnp.asarray(occ, jnp.float32))
        assert float(w) == pytest.approx(metrics.crest_width_cells(occ) * 3.5, abs=1e-4)
        assert float(h) == pytest.approx(metrics.crest_height_cells(occ) * 3.5, abs=1e-4)


def test_gradients_are_finite_through_a_long_checkpointed_scan():
    """d(soft height)/d(initial occupancy): finite, through 200 checkpointed steps."""
    scene = scenes.cylinder(9, 6)
    p0 = jnp.asarray(scene.init, jnp.float32) * 0.9

    def loss(p):
        return relax.soft_height_cells(relax.relaxed_run(p, 200)) + relax.soft_width_cells(relax.relaxed_run(p, 200))

    g = jax.jit(jax.grad(loss))(p0)
    assert bool(jnp.all(jnp.isfinite(g)))
    assert float(jnp.abs(g).max()) > 0
