"""The NumPy baselines are faithful: the bench compares like with like."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from calibrate.exact import small_scene
from jaxca import baseline, engine, scenes
from jaxca.rules import FRICTION


@pytest.mark.parametrize("scene", [small_scene(), scenes.hourglass()], ids=["cylinder", "hourglass"])
def test_numpy_friction_step_equals_jax_bit_for_bit(scene):
    """From the engine's own random planes, every step of a 32-member sweep over mu."""
    b = 32
    layout = engine.bit_layout(FRICTION.coin_bits, FRICTION.ranks)
    step = jax.jit(jax.vmap(engine.make_step(scene, FRICTION), in_axes=(engine.State(0, None), 0, 0)))
    planes = jax.jit(jax.vmap(lambda k, t: engine.step_bits(k, t, scene.shape, layout[0]), in_axes=(0, None)))
    keys = engine.ensemble_keys(3, b)
    mus = {"mu_grain": np.linspace(0.3, 1.2, b), "mu_floor": np.linspace(0.8, 0.1, b), "mu_wall": np.linspace(0, 1, b)}
    mus = {k: v.astype(np.float32) for k, v in mus.items()}
    occ = np.broadcast_to(scene.init, (b, *scene.shape)).copy()
    moving = 0
    solid = scene.solid if scene.solid.any() else None
    for t in range(60):
        new = np.asarray(step(engine.State(jnp.asarray(occ), jnp.int32(t)), keys, mus).occ)
        bits = np.moveaxis(np.asarray(planes(keys, jnp.int32(t))), 1, 0)
        ref = baseline.friction_step(occ, solid, bits, mus["mu_grain"], mus["mu_floor"], mus["mu_wall"], layout)
        np.testing.assert_array_equal(new, ref, err_msg=f"step {t}")
        moving += int((new != occ).any(axis=(1, 2)).sum())
        occ = new
    assert moving > 300  # the comparison covered real motion, not a settled pile


def test_numpy_runs_stop_when_settled(rng):
    scene = small_scene()
    occ = np.broadcast_to(scene.init, (8, *scene.shape))
    out, steps = baseline.moore_run(occ, None, 500, rng)
    assert steps < 500 and np.array_equal(out.sum(axis=(1, 2)), occ.sum(axis=(1, 2)))
    assert np.array_equal(baseline.moore_step(out, None, rng.random(out.shape) < 0.5), out)


def test_numpy_moore3d_step_equals_jax_bit_for_bit(rng):
    """Random 3D piles with solid cells, 16 members, every step."""
    from jaxca.rules import MOORE3D

    shape = (7, 9, 8)
    solid = rng.random(shape) < 0.08
    scene = scenes.Scene("random3d", (rng.random(shape) < 0.4) & ~solid, solid)
    b = 16
    layout = engine.bit_layout(MOORE3D.coin_bits, MOORE3D.ranks)
    step = jax.jit(jax.vmap(engine.make_step(scene, MOORE3D), in_axes=(engine.State(0, None), 0, None)))
    planes = jax.jit(jax.vmap(lambda k, t: engine.step_bits(k, t, scene.shape, layout[0]), in_axes=(0, None)))
    keys = engine.ensemble_keys(5, b)
    occ = (rng.random((b, *shape)) < 0.4) & ~solid
    moving = 0
    for t in range(20):
        new = np.asarray(step(engine.State(jnp.asarray(occ), jnp.int32(t)), keys, {}).occ)
        bits = np.moveaxis(np.asarray(planes(keys, jnp.int32(t))), 1, 0)
        np.testing.assert_array_equal(new, baseline.moore3d_step(occ, solid, bits, layout), err_msg=f"step {t}")
        assert np.array_equal(new.sum(axis=(1, 2, 3)), occ.sum(axis=(1, 2, 3)))
        moving += int((new != occ).any(axis=(1, 2, 3)).sum())
        occ = new
    assert moving > 60  # the comparison covered real motion (98 moving member-steps when written)
