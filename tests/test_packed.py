"""The bit-sliced backend: the same automaton as the dense one, 32 members per word."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxca import baseline, metrics, reference, scenes
from jaxca.engine import packed, simulate
from jaxca.rules import FRICTION, MOORE, NEUMANN

from test_engine import random_scene


def test_member_layout_is_bit_i_mod_32_of_group_i_div_32():
    occ = np.zeros((70, 2, 3), bool)
    occ[37, 1, 2] = True  # member 37 -> group 1, bit 5
    words = packed.pack(occ)
    assert words[1, 1, 2] == 1 << 5 and np.count_nonzero(words) == 1


def test_pack_unpack_roundtrip(rng):
    for b in (1, 31, 32, 33, 70):
        occ = rng.random((b, 5, 7)) < 0.5
        words = packed.pack(occ)
        assert words.shape == (packed.n_groups(b), 5, 7) and words.dtype == np.uint32
        np.testing.assert_array_equal(packed.unpack(words, b), occ)


def _reference_bits(coin):
    """Dense-reference bit planes that make its tie-breaks follow the packed coin convention."""
    c = coin.astype(np.uint32)
    return (c | (c << 1) | ((1 - c) << 16))[None]  # coin, then priorities of the pair: heads -> first move


@pytest.mark.parametrize("rule", [MOORE, NEUMANN], ids=lambda r: r.name)
def test_packed_step_equals_cell_by_cell_reference(rule, rng):
    step = jax.jit(jax.vmap(packed.make_packed_step(rule), in_axes=(0, 0, None)))
    checked = 0
    for trial in range(6):
        scene = random_scene(rng)
        b = 40
        occ = np.stack([scene.init] + [(rng.random(scene.shape) < 0.45) & ~scene.solid for _ in range(b - 1)])
        for _ in range(3):
            coin_words = rng.integers(0, 2**32, size=(packed.n_groups(b), *scene.shape), dtype=np.uint32)
            new = packed.unpack(step(jnp.asarray(packed.pack(occ)), jnp.asarray(coin_words),
                                     jnp.asarray(scene.solid)), b)
            coins = packed.unpack(coin_words, b)
            if rule is MOORE:
                np.testing.assert_array_equal(new, baseline.moore_step(occ, scene.solid, coins))
            for i in range(0, b, 7):
                ref = reference.reference_step(rule.name, occ[i], scene.solid, _reference_bits(coins[i]))
                np.testing.assert_array_equal(new[i], ref)
                checked += 1
            assert np.array_equal(new.sum(axis=(1, 2)), occ.sum(axis=(1, 2)))
            occ = new
    assert checked >= 100


@pytest.mark.parametrize("lifted", [True, False], ids=["pipe-lift", "narrow-floor"])
def test_packed_run_replays_with_numpy_baseline(lifted):
    """The jitted runner (coins, pipe schedule, settling, edge flags) against a NumPy replay of the same coins."""
    from jaxca.lattice import side_edge_mask

    # The narrow floor is below the run-out bound: some members (not all) reach its edges.
    scene = scenes.cylinder(7, 6, margin=8, lift_speed=0.5) if lifted else scenes.cylinder(9, 8, margin=5)
    b, seed = 37, 11
    res = simulate(scene, MOORE, seeds=b, seed=seed, backend="packed", max_steps=200, chunk=16)
    assert res.all_settled and res.mass_conserved
    assert lifted or 0 < res.edge_hit.sum() < b
    keys = packed.group_keys(seed, packed.n_groups(b))
    occ = np.broadcast_to(scene.init, (b, *scene.shape)).copy()
    rows = np.arange(scene.shape[0])[:, None]
    last = np.full(b, -1)
    edge = side_edge_mask(scene.shape) & ~scene.solid
    hit = np.zeros(b, bool)
    for t in range(res.steps):
        solid = scene.solid | (scene.pipe & (rows >= np.float32(0.5) * np.float32(t))) if lifted else None
        coins = packed.unpack(np.asarray(packed.step_coins(keys, jnp.int32(t), scene.shape)), b)
        new = baseline.moore_step(occ, solid, coins)
        last = np.where((new != occ).any(axis=(1, 2)), t, last)
        hit |= (new & edge).any(axis=(1, 2))
        occ = new
    np.testing.assert_array_equal(res.occ, occ)
    np.testing.assert_array_equal(res.settle_step, last + 1)
    np.testing.assert_array_equal(res.edge_hit, hit)
    assert res.steps == last.max() + 2  # padding members never move: the run stops right after the last real move


def test_member_independent_of_ensemble_size_and_reproducible():
    scene = scenes.cylinder(9, 7, margin=10)
    a = simulate(scene, MOORE, seeds=40, seed=3, backend="packed")
    b = simulate(scene, MOORE, seeds=100, seed=3, backend="packed")
    c = simulate(scene, MOORE, seeds=40, seed=3, backend="packed")
    np.testing.assert_array_equal(a.occ, b.occ[:40])
    np.testing.assert_array_equal(a.occ, c.occ)
    assert len({m.tobytes() for m in a.occ}) > 1  # members differ from each other


def test_same_distribution_as_dense_backend():
    """Crest statistics of 1024 members agree between the backends (different random streams)."""
    scene = scenes.cylinder(11, 8, margin=12)
    stats = {}
    for backend in ("dense", "packed"):
        r = simulate(scene, MOORE, seeds=1024, seed=5, backend=backend)
        assert r.all_settled and r.mass_conserved
        stats[backend] = metrics.crest_width_cells(r.occ), metrics.column_heights(r.occ).mean(axis=0)
    (wd, hd), (wp, hp) = stats["dense"], stats["packed"]
    se = np.sqrt(wd.var() / wd.size + wp.var() / wp.size)
    assert abs(wd.mean() - wp.mean()) < 4 * se + 1e-9
    assert np.max(np.abs(hd - hp)) < 0.15  # mean column profile, cells


def test_packed_backend_rejects_what_it_cannot_run():
    scene = scenes.cylinder(5, 4, margin=4)
    with pytest.raises(ValueError, match="packed backend"):
        simulate(scene, FRICTION, seeds=4, backend="packed")
    with pytest.raises(ValueError, match="keys"):
        simulate(scene, MOORE, keys=jax.random.split(jax.random.key(0), 4), backend="packed")
    lifted = scenes.cylinder(5, 4, margin=4, lift_speed=0.5)
    with pytest.raises(ValueError, match="one value"):
        simulate(lifted, MOORE, seeds=2, params={"lift_speed": [0.5, 1.0]}, backend="packed")
    with pytest.raises(ValueError, match="backend"):
        simulate(scene, MOORE, seeds=2, backend="bits")
    for bad in ([], ["cpu"], jax.local_devices() * 2):
        with pytest.raises(ValueError, match="device"):
            simulate(scene, MOORE, seeds=2, devices=bad)


def test_split_ensemble_equals_one_run():
    """member_offset: two halves of an ensemble (as two hosts would run them) equal one run, both backends."""
    scene = scenes.cylinder(9, 7, margin=10)
    for backend, n in (("packed", 64), ("dense", 8)):
        whole = simulate(scene, MOORE, seeds=2 * n, seed=9, backend=backend)
        parts = [simulate(scene, MOORE, seeds=n, seed=9, backend=backend, member_offset=k * n) for k in (0, 1)]
        np.testing.assert_array_equal(whole.occ, np.concatenate([r.occ for r in parts]))
        np.testing.assert_array_equal(whole.settle_step, np.concatenate([r.settle_step for r in parts]))
    with pytest.raises(ValueError, match="multiple of 32"):
        simulate(scene, MOORE, seeds=32, backend="packed", member_offset=16)
