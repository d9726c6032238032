"""Invariants of the engine: mass, reference agreement, determinism, no recompiles."""
import jax
import numpy as np
import pytest

from jaxca import engine, reference, scenes
from jaxca.engine import State, ensemble_keys, make_step, simulate
from jaxca.rules import MOORE, NEUMANN

RULES = [MOORE, NEUMANN]


def random_scene(rng, shape=(9, 11), fill=0.45, solid_frac=0.1):
    init = rng.random(shape) < fill
    solid = (rng.random(shape) < solid_frac) & ~init
    return scenes.Scene("random", init, solid)


# von Neumann: 17 s, in the slow tier (the default tier's budget)
@pytest.mark.parametrize("rule", [MOORE, pytest.param(NEUMANN, marks=pytest.mark.slow)], ids=lambda r: r.name)
def test_matches_numpy_reference_bit_for_bit(rule, rng):
    for trial in range(4):
        scene = random_scene(rng)
        keys = ensemble_keys(100 + trial, 3)
        res = simulate(scene, rule, keys=keys, max_steps=10, chunk=4)
        for i in range(3):
            ref = reference.reference_run(scene, rule.name, keys[i], res.steps)
            np.testing.assert_array_equal(ref, res.occ[i])


def test_reference_with_pipe_lift():
    scene = scenes.cylinder(5, 4, lift_speed=0.5)
    keys = ensemble_keys(7, 2)
    res = simulate(scene, MOORE, keys=keys, max_steps=40)
    assert res.all_settled
    for i in range(2):
        np.testing.assert_array_equal(reference.reference_run(scene, "moore", keys[i], res.steps), res.occ[i])


@pytest.mark.parametrize("rule", RULES, ids=lambda r: r.name)
def test_grain_count_constant_every_step(rule, rng):
    scene = random_scene(rng, (12, 16), fill=0.5)
    step = jax.jit(make_step(scene, rule))
    key = jax.random.key(3)
    state = State(jax.numpy.asarray(scene.init), jax.numpy.int32(0))
    n0 = scene.n_grains
    for _ in range(40):
        new = step(state, key, {})
        assert int(new.occ.sum()) == n0
        assert not np.any(np.asarray(new.occ) & scene.solid)
        state = new


def test_same_key_same_trajectory():
    scene = scenes.cylinder(9, 6)
    a = simulate(scene, NEUMANN, seeds=4, seed=11, max_steps=50)
    b = simulate(scene, NEUMANN, seeds=4, seed=11, max_steps=50)
    np.testing.assert_array_equal(a.occ, b.occ)
    c = simulate(scene, NEUMANN, seeds=4, seed=12, max_steps=50)
    assert not np.array_equal(a.occ, c.occ)
    # Member i does not depend on the ensemble size.
    d = simulate(scene, NEUMANN, seeds=2, seed=11, max_steps=50)
    np.testing.assert_array_equal(a.occ[:2], d.occ)


def test_settles_and_reports_steps():
    res = simulate(scenes.cylinder(), MOORE, seeds=8)
    assert res.all_settled and res.mass_conserved
    # The ensemble stops one step after its last move.
    assert res.steps == int(res.settle_step.max()) + 1
    assert not res.edge_hit.any()


def test_neumann_never_settles_and_is_reported():
    res = simulate(scenes.cylinder(9, 6), NEUMANN, seeds=4, max_steps=120)
    assert res.steps == 120
    assert not res.settled.any()
    assert res.mass_conserved


def test_edge_guard_flags_small_domain():
    scene = scenes.cylinder(21, 14, domain_width=25)  # far below the run-out bound
    res = simulate(scene, MOORE, seeds=4)
    assert res.edge_hit.all() and res.mass_conserved
    assert not simulate(scenes.cylinder(21, 14), MOORE, seeds=4).edge_hit.any()


def test_no_recompile_when_seed_or_params_change():
    scene = scenes.cylinder(7, 5, lift_speed=1.0)
    run = engine.dense_runner(scene, MOORE)
    simulate(scene, MOORE, seeds=4, seed=0)
    size = run._cache_size()
    simulate(scene, MOORE, seeds=4, seed=5)
    simulate(scene, MOORE, seeds=4, seed=6, params={"lift_speed": 0.25})
    simulate(scene, MOORE, seeds=4, seed=6, params={"lift_speed": np.array([0.5, 1, 2, 3])})
    simulate(scene, MOORE, seeds=4, seed=6, max_steps=17)
    assert run._cache_size() == size == 1


def test_vmap_over_parameters_matches_single_runs():
    scene = scenes.cylinder(7, 5, lift_speed=1.0)
    speeds = np.array([0.2, 0.5, 1.0, 5.0], np.float32)
    keys = ensemble_keys(3, 1)
    sweep = simulate(scene, MOORE, keys=jax.numpy.repeat(keys, 4), params={"lift_speed": speeds})
    for i, v in enumerate(speeds):
        single = simulate(scene, MOORE, keys=keys, params={"lift_speed": float(v)})
        np.testing.assert_array_equal(sweep.occ[i], single.occ[0])
    # A slow lift keeps the pile taller for longer: it takes more steps to settle.
    assert sweep.settle_step[0] > sweep.settle_step[-1]


def test_step_is_pure_and_vmaps():
    scene = scenes.cylinder(7, 5)
    step = make_step(scene, MOORE)
    keys = ensemble_keys(0, 3)
    occ = jax.numpy.broadcast_to(jax.numpy.asarray(scene.init), (3, *scene.shape))
    out = jax.vmap(step, in_axes=(State(0, None), 0, None))(State(occ, jax.numpy.int32(0)), keys, {})
    again = jax.vmap(step, in_axes=(State(0, None), 0, None))(State(occ, jax.numpy.int32(0)), keys, {})
    np.testing.assert_array_equal(out.occ, again.occ)
    assert np.all(np.asarray(out.t) == 1)


def test_bad_inputs_raise_value_error():
    scene = scenes.cylinder(7, 5)
    with pytest.raises(ValueError, match="seeds"):
        simulate(scene, MOORE, seeds=0)
    with pytest.raises(ValueError, match="seed"):
        simulate(scene, MOORE, seed=-1)
    with pytest.raises(ValueError, match="max_steps"):
        simulate(scene, MOORE, max_steps=-5)
    with pytest.raises(ValueError, match="unknown parameter"):
        simulate(scene, MOORE, params={"mu": 1.0})
    with pytest.raises(ValueError, match="init"):
        simulate(scene, MOORE, init=np.zeros((3, 3), bool))
    lifted = scenes.cylinder(7, 5, lift_speed=1.0)
    for bad in (0.0, -1.0, float("nan"), float("inf")):
        with pytest.raises(ValueError, match="lift_speed"):
            simulate(lifted, MOORE, params={"lift_speed": bad})
    with pytest.raises(ValueError, match="shape"):
        simulate(lifted, MOORE, seeds=2, params={"lift_speed": np.ones(3)})


def test_bit_layout_fits_words():
    planes, coin, prio = engine.bit_layout(1, (0, 1, 1))
    assert planes == 1 and coin == (0, 0, 1)
    assert prio[0] is None and prio[1] == (0, 1, 15) and prio[2] == (0, 16, 15)
    planes, _, prio = engine.bit_layout(2, (0,) + (1,) * 4 + (2,) * 4)
    assert planes == 4
    assert all(p[1] + p[2] <= 32 for p in prio if p is not None)


@pytest.mark.parametrize("lift_speed", [0.13, 0.5])
def test_trajectory_stops_where_simulate_does(lift_speed):
    """trajectory() is member `member` of simulate(): the same frames' end state and the same step count."""
    scene = scenes.cylinder(width=9, height=6, lift_speed=lift_speed)
    res = simulate(scene, MOORE, seeds=3, seed=5, max_steps=400)
    for member in range(3):
        frames = engine.trajectory(scene, MOORE, seed=5, member=member, max_steps=400)
        np.testing.assert_array_equal(frames[-1], res.occ[member])
    # Every frame moved a grain, and the first one is the initial state.
    np.testing.assert_array_equal(frames[0], scene.init)
    assert all(not np.array_equal(a, b) for a, b in zip(frames, frames[1:]))
    assert res.all_settled and res.mass_conserved


def test_a_run_of_many_chunks_compiles_its_runner_once():
    """The first chunk's fresh loop carry is committed like the later chunks' (no second compilation)."""
    scene = scenes.cylinder(9, 6, margin=7)
    run = engine.dense_runner(scene, MOORE, True)  # a cache entry of its own (stop_at_edge)
    res = simulate(scene, MOORE, seeds=3, max_steps=200, chunk=3, stop_at_edge=True)
    assert res.steps > 6 and run._cache_size() == 1
    engine.trajectory(scene, MOORE, every=2)
    assert engine.dense_runner(scene, MOORE)._cache_size() == 1
