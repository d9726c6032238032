"""The 3D friction rule: the force pass's balances, mass, the Moore limit, symmetry, hand cases, no recompiles."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxca import Friction, engine, metrics, scenes
from jaxca.engine import simulate
from jaxca.forces import force_pass
from jaxca.rules import FRICTION3D, MOORE3D

FIRST_SLIDE = FRICTION3D.first_slide

SMALL = scenes.cylinder3d(diameter=7, height=5, margin=7)  # 5 x 21 x 21, 185 grains
LOW_MU = {"friction": Friction(0.4, 0.3, 0.43)}  # friction spreads the small heap here


@pytest.fixture(scope="module")
def moore_heap():
    """A settled 3D Moore heap (at rest everywhere: the force pass's input)."""
    return np.asarray(simulate(SMALL, MOORE3D, seeds=1, seed=5).occ[0])


def _random_pile(rng, shape=(5, 9, 9), p=0.6, solids=True):
    occ = rng.random(shape) < p
    solid = np.zeros(shape, bool)
    if solids:
        solid[rng.random(shape) < 0.08] = True
        occ &= ~solid
    return occ, solid


def test_load_balance_on_a_heap(moore_heap):
    f = force_pass(jnp.asarray(moore_heap), None, 0.9, 0.43)
    # A settled heap: every grain rests or lies, so the floor carries every grain's weight.
    assert np.asarray(f.at_rest).sum() > 0.5 * moore_heap.sum()
    total = float(np.sum(f.floor) + f.absorbed + f.wall)
    assert total == pytest.approx(moore_heap.sum(), rel=1e-5)
    assert float(f.absorbed) == pytest.approx(0.0, abs=1e-6)  # the domain is wide: nothing falls off its sides
    assert float(np.max(f.load)) <= SMALL.shape[0] * 5  # loads stay within a column's weight times the spread


@pytest.fixture(scope="module")
def pile_among_solids():
    """Random grains (45 %) among random solid cells (8 %), 6 x 11 x 11."""
    return _random_pile(np.random.default_rng(7), shape=(6, 11, 11), p=0.45)


def test_load_balance_with_solids_and_walls(pile_among_solids):
    """A settled pile among solid cells: floor + solids + domain sides + wall friction carry every grain."""
    occ, solid = pile_among_solids
    settled = np.asarray(simulate(scenes.Scene("pile3d", occ, solid), MOORE3D, seeds=1, seed=0).occ[0])
    f = force_pass(jnp.asarray(settled), jnp.asarray(solid), 0.02, 0.02, 0.6)  # weak friction: carries reach walls
    total = float(np.sum(f.floor) + f.absorbed + f.wall)
    assert total == pytest.approx(settled.sum(), rel=1e-5)
    assert float(f.absorbed) > 0 and float(f.wall) > 0  # solids carry part of it; wall friction engages
    assert float(np.min(np.asarray(f.load)[settled])) >= 1 - 1e-6


def test_pushes_are_symmetric_under_quarter_turn_and_mirror(moore_heap):
    """Rotating the heap by 90 degrees rotates the push 2-vector; mirroring x flips D_x."""
    f = force_pass(jnp.asarray(moore_heap), None, 0.9, 0.43)
    rot = np.rot90(moore_heap, axes=(1, 2))  # new[x, y] = old[y, n - 1 - x]: D rotates with it
    g = force_pass(jnp.asarray(rot.copy()), None, 0.9, 0.43)
    dx, dy = np.asarray(f.pushes)
    gx, gy = np.asarray(g.pushes)
    np.testing.assert_allclose(gx, np.rot90(-dy, axes=(1, 2)), atol=1e-5)
    np.testing.assert_allclose(gy, np.rot90(dx, axes=(1, 2)), atol=1e-5)
    np.testing.assert_allclose(np.asarray(g.load), np.rot90(np.asarray(f.load), axes=(1, 2)), rtol=1e-5)
    m = force_pass(jnp.asarray(moore_heap[:, ::-1].copy()), None, 0.9, 0.43)
    np.testing.assert_allclose(np.asarray(m.pushes[0]), -dx[:, ::-1], atol=1e-5)
    np.testing.assert_allclose(np.asarray(m.pushes[1]), dy[:, ::-1], atol=1e-5)


def test_pushes_point_outward_on_a_heap(moore_heap):
    f = force_pass(jnp.asarray(moore_heap), None, 0.9, 0.43)
    nz, nx, ny = moore_heap.shape
    x, y = np.meshgrid(np.arange(nx) - (nx - 1) / 2, np.arange(ny) - (ny - 1) / 2, indexing="ij")
    dx, dy = np.asarray(f.pushes)
    radial = (dx * x + dy * y)[f.at_rest]
    assert radial.sum() > 0 and (radial < -1e-6).mean() < 0.1


@pytest.mark.slow  # 27 s (the default tier's budget); the 2D one stays
def test_huge_mu_is_the_3d_moore_rule_bit_for_bit():
    huge = {"friction": Friction(1e6, 1e6, 1e6)}
    a = simulate(SMALL, FRICTION3D, seeds=8, seed=2, params=huge)
    b = simulate(SMALL, MOORE3D, seeds=8, seed=2)
    assert np.array_equal(a.occ, b.occ) and a.steps == b.steps


@pytest.mark.slow  # 29 s (the default tier's budget); the open 3D oracle test in test_baseline.py counts the grains every step
def test_mass_exact_every_step_with_solids_and_walls(pile_among_solids):
    """Random piles with solid cells, the wall term on: one grain count from first step to last."""
    occ, solid = pile_among_solids
    sc = scenes.Scene("pile3d", occ, solid)
    step = jax.jit(jax.vmap(engine.make_step(sc, FRICTION3D), in_axes=(0, 0, None)))
    keys = engine.ensemble_keys(1, 8)
    state = engine.State(jnp.broadcast_to(jnp.asarray(occ), (8,) + occ.shape), jnp.zeros(8, jnp.int32))
    mu = {"friction": jax.tree.map(jnp.float32, Friction(0.3, 0.2, 0.3))}
    moved = 0
    for _ in range(8):
        new = step(state, keys, mu)
        assert np.array_equal(np.asarray(new.occ.sum(axis=(1, 2, 3))), np.full(8, occ.sum()))
        assert not np.any(np.asarray(new.occ) & solid)
        moved += int(np.sum(np.asarray(new.occ) != np.asarray(state.occ)))
        state = new
    assert moved > 50


@pytest.fixture(scope="module")
def low_mu_ensemble():
    return simulate(SMALL, FRICTION3D, seeds=128, seed=3, params=LOW_MU)


@pytest.mark.slow  # the 128-member ensemble to rest: 36 s with the next test (the default tier's budget)
def test_friction_spreads_and_lowers_the_heap(low_mu_ensemble):
    r = low_mu_ensemble
    assert r.all_settled and r.mass_conserved and not r.edge_hit.any()
    g = simulate(SMALL, MOORE3D, seeds=128, seed=3)
    cf, cg = metrics.crest3d(r.occ), metrics.crest3d(g.occ)
    assert cf["diameter_mm"]["mean"] > cg["diameter_mm"]["mean"] + 3.5  # wider by more than a cell (7.5 mm measured)
    assert cf["height_mm"]["mean"] < cg["height_mm"]["mean"]


@pytest.mark.slow  # the 128-member ensemble above
def test_quarter_turn_and_mirror_symmetry_of_ensemble_statistics(low_mu_ensemble):
    occ = low_mu_ensemble.occ
    d = metrics.diameters_cells(occ)
    se = d.std(axis=0, ddof=1) / np.sqrt(d.shape[0])
    for a, b in ((0, 4), (2, 6), (1, 7), (3, 5)):  # 0 vs 90, 45 vs 135, and mirror pairs
        assert abs(d[:, a].mean() - d[:, b].mean()) < 4 * np.hypot(se[a], se[b]) + 1e-9
    top = metrics.column_heights3d(occ)
    mean_top = top.mean(axis=0)
    var = np.maximum(top.var(axis=0), 0.02)
    for turned, v in ((np.rot90(mean_top), np.rot90(var)), (mean_top[::-1], var[::-1])):
        assert np.all(np.abs(mean_top - turned) < 4.5 * np.sqrt((var + v) / occ.shape[0]))  # 441 cells compared


def _step_once(occ, solid=None, params=None, seed=0):
    sc = scenes.Scene("case", occ, np.zeros_like(occ) if solid is None else solid)
    p = params or {"friction": Friction(0.1, 0.1, 0.43)}
    step = jax.jit(engine.make_step(sc, FRICTION3D))
    new = step(engine.State(jnp.asarray(occ), jnp.int32(0)), engine.ensemble_keys(seed, 1)[0],
               jax.tree.map(jnp.float32, p))
    return np.asarray(new.occ)


def _choices(occ, params, coin=0):
    from jaxca.lattice import neighbour
    from jaxca.rules.base import Context

    def propose(o, p):
        ctx = Context(o, None, lambda d: neighbour(o, d, True), jnp.full(occ.shape, coin, jnp.uint32), p)
        return FRICTION3D.propose(ctx)[0]

    return np.asarray(jax.jit(propose)(jnp.asarray(occ), jax.tree.map(jnp.float32, params)))


@pytest.mark.slow  # 26 s (the default tier's budget)
def test_slides_point_away_from_the_centre_along_one_axis():
    """A stepped pyramid at tiny mu: every slide it proposes leads outward, along x or along y."""
    occ = np.zeros((3, 9, 9), bool)
    occ[0, 2:7, 2:7] = True  # a 5 x 5 base
    occ[1, 3:6, 3:6] = True  # a 3 x 3 layer on it
    occ[2, 4, 4] = True  # one grain on top
    params = {"friction": Friction(0.05, 0.05, 0.43)}
    ch = _choices(occ, params)
    slides = ch >= FIRST_SLIDE
    assert slides.any()
    # Every slide points away from the centre along one axis: +x on the +x side, -y on the -y side ...
    for z, x, y in zip(*np.nonzero(slides)):
        move = FRICTION3D.moves[ch[z, x, y] - 1]
        r = np.array([x - 4, y - 4])
        assert np.dot(r, move[1:]) > 0
    new = _step_once(occ, params=params)
    assert new.sum() == occ.sum()
    assert new[0].sum() >= occ[0].sum()  # the base spreads or stays; nothing climbs


def _pyramid(shape=(3, 9, 11), c=(4, 5)):
    """A stepped pyramid (5 x 5, 3 x 3, 1) on a non-square floor, centred at cell ``c``."""
    occ = np.zeros(shape, bool)
    x, y = c
    occ[0, x - 2:x + 3, y - 2:y + 3] = True
    occ[1, x - 1:x + 2, y - 1:y + 2] = True
    occ[2, x, y] = True
    return occ


@pytest.mark.slow  # 27 s (the default tier's budget)
def test_a_grain_pushed_equally_along_x_and_y_slides_along_the_axis_its_coin_picks():
    """The corner grain of the pyramid's middle layer: equal force along +x and +y (an exact tie)."""
    occ = _pyramid()
    params = {"friction": Friction(0.05, 0.05, 0.43)}
    corner = (1, 5, 6)
    picks = {}
    for bit in (0, 1):
        ch = _choices(occ, params, coin=bit)
        picks[bit] = FRICTION3D.moves[ch[corner] - 1] if ch[corner] else None
    assert picks[1] == (0, 1, 0) and picks[0] == (0, 0, 1)  # coin bit 1: along x; 0: along y


def _parts(occ, solid, params, key):
    """One step's accepted proposals and final movers (trains and carried stacks included)."""
    from jaxca.lattice import neighbour
    from jaxca.rules.base import Context

    rule = FRICTION3D
    planes, coin_spec, prio_spec = engine.bit_layout(rule.coin_bits, rule.ranks)
    bits = engine.step_bits(key, jnp.int32(0), occ.shape, planes)
    blocked = occ | solid
    ctx = Context(occ, solid, lambda o: neighbour(blocked, o, True), engine.bit_field(bits, coin_spec), params)
    choice, aux = rule.propose(ctx)
    prio = [None if p is None else engine.bit_field(bits, p) for p in prio_spec]
    accepted = engine.accept(choice, rule.moves, rule.ranks, prio)
    movers = rule.followers(ctx, aux, accepted)
    arrivals = sum(neighbour(m, tuple(-o for o in d), False).astype(jnp.int32) for m, d in zip(movers, rule.moves))
    leaving = sum(m.astype(jnp.int32) for m in movers)
    heads = sum(jnp.sum(a) for a in accepted[FIRST_SLIDE - 1:])
    sliders = sum(jnp.sum(m) for m in movers[FIRST_SLIDE - 1:])
    return arrivals, leaving, heads, sliders


@pytest.mark.slow
def test_trains_and_carried_stacks_never_put_two_grains_in_one_cell(pile_among_solids):
    """Exclusion, move by move: every cell receives at most one grain, only where it is free or vacated."""
    occ_r, solid_r = pile_among_solids
    cases = [(_pyramid((4, 11, 13), (5, 6)), np.zeros((4, 11, 13), bool)), (occ_r, solid_r)]
    pyr = cases[0][0]
    pyr[3, 5, 6] = True  # a column on the pyramid: a stack to carry
    params = {"friction": jax.tree.map(jnp.float32, Friction(0.05, 0.05, 0.1))}
    total_heads = total_followers = 0
    for occ, solid in cases:
        o, s = jnp.asarray(occ), jnp.asarray(solid)
        fn = jax.jit(jax.vmap(lambda k: _parts(o, s, params, k)))
        arrivals, leaving, heads, sliders = (np.asarray(a) for a in fn(engine.ensemble_keys(9, 16)))
        assert arrivals.max() <= 1 and leaving.max() <= 1  # one grain into a cell, one move per grain
        assert not np.any(arrivals.astype(bool) & solid)
        assert not np.any(leaving.astype(bool) & ~occ)  # only grains move
        stay = occ & ~leaving.astype(bool)
        assert not np.any(arrivals.astype(bool) & stay)  # nobody moves into a grain that stays
        total_heads += int(heads.sum())
        total_followers += int((sliders - heads).sum())
    assert total_heads > 0 and total_followers > 0  # slides happened, and trains or stacks came along


def test_changing_mu_does_not_recompile(compiles_once):
    compiles_once(scenes.cylinder3d(diameter=5, height=4, margin=5), FRICTION3D,  # a scene of its own
                  [Friction(mu_grain=0.5), Friction(0.7, 0.2), Friction(mu_floor=np.array([0.1, 0.9]))], max_steps=5)


def test_tilt_and_glued_are_refused_in_3d():
    solid = np.zeros_like(SMALL.init)
    solid[0, 0, 0] = True
    init = SMALL.init & ~solid
    sc = scenes.Scene("glued3d", init, solid, glued=solid)
    with pytest.raises(ValueError, match="3D friction"):
        simulate(sc, FRICTION3D, seeds=1, max_steps=2)
