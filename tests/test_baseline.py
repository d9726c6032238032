"""The NumPy baselines are faithful: the bench compares like with like."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from calibrate.judge import small_scene
from jaxca import Friction, baseline, engine, scenes
from jaxca.rules import FRICTION


# the hourglass: 26 s, in the slow tier (the default tier's budget)
@pytest.mark.parametrize("scene", [small_scene(), pytest.param(scenes.hourglass(), marks=pytest.mark.slow)],
                         ids=["cylinder", "hourglass"])
def test_numpy_friction_step_equals_jax_bit_for_bit(scene):
    """From the engine's own random planes, every step of a 32-member sweep over mu."""
    b = 32
    layout = engine.bit_layout(FRICTION.coin_bits, FRICTION.ranks)
    step = jax.jit(jax.vmap(engine.make_step(scene, FRICTION), in_axes=(engine.State(0, None), 0, 0)))
    planes = jax.jit(jax.vmap(lambda k, t: engine.step_bits(k, t, scene.shape, layout[0]), in_axes=(0, None)))
    keys = engine.ensemble_keys(3, b)
    mus = {"mu_grain": np.linspace(0.3, 1.2, b), "mu_floor": np.linspace(0.8, 0.1, b), "mu_wall": np.linspace(0, 1, b)}
    mus = {k: v.astype(np.float32) for k, v in mus.items()}
    params = {"friction": Friction(**mus, sigma=np.zeros(b, np.float32))}
    occ = np.broadcast_to(scene.init, (b, *scene.shape)).copy()
    moving = 0
    solid = scene.solid if scene.solid.any() else None
    for t in range(60):
        new = np.asarray(step(engine.State(jnp.asarray(occ), jnp.int32(t)), keys, params).occ)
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


@pytest.mark.slow  # 15 s (the default tier's budget); the 3D friction oracle test stays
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


def _friction3d_runs(scene, mus, seed, steps, until_settled):
    """Step the JAX runner and the NumPy baseline side by side from the engine's own bits; returns the counts.

    One runner call per step: ``engine.dense_runner`` is ``vmap(make_step(scene, FRICTION3D))`` in the
    settle loop, the compilation that ``simulate`` (and the bench) use.
    """
    from jaxca.rules import FRICTION3D

    assert baseline.FRICTION3D_MOVES == FRICTION3D.moves and baseline.FRICTION3D_RANKS == FRICTION3D.ranks
    b = len(mus["mu_grain"])
    mus = {k: np.asarray(v, np.float32) for k, v in mus.items()}
    layout = engine.bit_layout(FRICTION3D.coin_bits, FRICTION3D.ranks)
    run = engine.dense_runner(scene, FRICTION3D)
    planes = jax.jit(jax.vmap(lambda k, t: engine.step_bits(k, t, scene.shape, layout[0]), in_axes=(0, None)))
    # Committed to the device as simulate places them, so this test and simulate share one compilation.
    dev = jax.devices()[0]
    keys = jax.device_put(engine.ensemble_keys(seed, b), dev)
    params = jax.device_put(engine.resolve_params(scene, FRICTION3D, {"friction": Friction(**mus)}, b), dev)
    solid = scene.solid if scene.solid.any() else None
    occ = np.broadcast_to(scene.init, (b, *scene.shape)).copy()
    _, last_move, edge_hit = engine.start_carry(b)
    counts = {}
    for t in range(steps):
        carry = run(jax.device_put(occ, dev), keys, params, jnp.int32(t), last_move, edge_hit, jnp.int32(t + 1))
        new = np.asarray(carry[0])
        bits = np.moveaxis(np.asarray(planes(keys, jnp.int32(t))), 1, 0)
        ref = baseline.friction3d_step(occ, solid, bits, mus["mu_grain"], mus["mu_floor"], mus["mu_wall"], layout,
                                       counts)
        np.testing.assert_array_equal(new, ref, err_msg=f"step {t}")
        assert np.array_equal(new.sum(axis=(1, 2, 3)), occ.sum(axis=(1, 2, 3)))
        if until_settled and np.array_equal(new, occ):
            counts["settled_at"] = t
            break
        occ = new
    return counts


def test_numpy_friction3d_step_equals_jax_bit_for_bit():
    """The 3D friction rule, 8 members with their own mu, every step until all have settled.

    Low mu (down to 0.05 on grains, 0.02 on the floor) so that trains, the x-or-y choice of grains in two
    trains and carried stacks all occur; the counts below keep the comparison from passing vacuously.
    """
    mus = {"mu_grain": [0.05, 0.2, 0.4, 0.9, 0.3, 0.5, 0.3, 1.2],
           "mu_floor": [0.02, 0.3, 0.1, 0.43, 0.3, 0.2, 0.05, 0.6], "mu_wall": [0.43] * 8}
    counts = _friction3d_runs(small_scene(3), mus, seed=3, steps=200, until_settled=True)
    assert "settled_at" in counts  # the whole run, to the fixed point (no move at step 16 when written)
    # When written: 1276 grains slid (moves 10-13), 1228 of them in trains, 48 carried, 587 in an x- and a y-train.
    assert counts["slid"] > 600 and counts["carried"] > 20 and counts["cross"] > 250


@pytest.mark.slow  # 19 s (the default tier's budget); the open 3D oracle test stays
def test_numpy_friction3d_step_with_solid_walls_equals_jax():
    """Random 3D piles among solid cells, the wall term on (mu_wall), 8 members, the first steps."""
    rng = np.random.default_rng(7)
    shape = (6, 11, 11)
    solid = rng.random(shape) < 0.08
    scene = scenes.Scene("pile3d", (rng.random(shape) < 0.45) & ~solid, solid)
    mus = {"mu_grain": np.linspace(0.02, 0.6, 8), "mu_floor": np.linspace(0.3, 0.02, 8),
           "mu_wall": np.linspace(0, 1, 8)}
    counts = _friction3d_runs(scene, mus, seed=1, steps=12, until_settled=False)
    assert counts["slid"] > 60 and counts["wall"] > 100  # 122 slid, 179 grain-steps held by walls when written


@pytest.mark.slow
def test_numpy_friction3d_step_on_a_non_square_floor_equals_jax():
    """A block on a 9 x 13 floor, every step until settled: the x and y lines differ in length, so the line
    walks run once per axis instead of stacked (``jaxca.lattice.grouped``); the counts keep it from passing
    vacuously."""
    shape = (7, 9, 13)
    occ = np.zeros(shape, bool)
    occ[:6, 2:7, 3:10] = True
    scene = scenes.Scene("block3d-oblong", occ, np.zeros(shape, bool))
    mus = {"mu_grain": [0.05, 0.2, 0.4, 0.9, 0.3, 0.5, 0.3, 1.2],
           "mu_floor": [0.02, 0.3, 0.1, 0.43, 0.3, 0.2, 0.05, 0.6], "mu_wall": [0.43] * 8}
    counts = _friction3d_runs(scene, mus, seed=3, steps=200, until_settled=True)
    assert "settled_at" in counts
    # When written: 642 grains slid, 14 of them carried, 191 in an x- and a y-train; settled at step 18.
    assert counts["slid"] > 300 and counts["carried"] > 5 and counts["cross"] > 90


def test_numpy_friction3d_run_stops_when_settled(rng):
    from jaxca.rules import FRICTION3D

    scene = small_scene(3)
    occ = np.broadcast_to(scene.init, (4, *scene.shape))
    mu = np.float32([0.1, 0.3, 0.9, 0.9]), np.float32([0.05, 0.3, 0.43, 1.0]), np.full(4, 0.43, np.float32)
    layout = engine.bit_layout(FRICTION3D.coin_bits, FRICTION3D.ranks)
    out, steps = baseline.friction3d_run(occ, None, 300, rng, *mu, layout)
    assert steps < 300 and np.array_equal(out.sum(axis=(1, 2, 3)), occ.sum(axis=(1, 2, 3)))
    assert out[0, 0].sum() > out[2, 0].sum()  # low mu spreads the heap over more floor cells
