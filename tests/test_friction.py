"""The friction rule of Section 4: limits, balance, symmetry, tilt test, inputs."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxca import Friction, engine, forces, metrics, scenes
from jaxca.engine import ensemble_keys, simulate
from jaxca.rules import FRICTION, MOORE
from jaxca.sweeps import monotone_violations, sweep
from jaxca.tilt import tilt_angles

force_pass = jax.jit(forces.force_pass, static_argnames=("k",))

HUGE = {"friction": Friction(1e6, 1e6, 1e6)}
MEASURED = {"friction": Friction(mu_grain=0.9, mu_floor=0.43)}


@pytest.fixture(scope="module")
def moore_pile():
    """A settled Moore pile (a static pile: every grain at rest)."""
    res = simulate(scenes.cylinder(21, 14, margin=20), MOORE, seeds=4, seed=3)
    assert res.all_settled
    return res.occ


def random_scene(rng, shape=(10, 14), fill=0.45, solid_frac=0.08):
    init = rng.random(shape) < fill
    solid = (rng.random(shape) < solid_frac) & ~init
    return scenes.Scene("random", init, solid)


def test_huge_mu_is_the_moore_rule_bit_for_bit(rng):
    sc = scenes.cylinder(21, 14, margin=20)
    keys = ensemble_keys(5, 16)
    a = simulate(sc, MOORE, keys=keys)
    b = simulate(sc, FRICTION, keys=keys, params=HUGE)
    np.testing.assert_array_equal(a.occ, b.occ)
    assert a.steps == b.steps
    scene = random_scene(rng)  # with solids, so the wall term is compiled too
    for trial in range(3):  # new grains each time, same compiled scene
        init = (rng.random((4, *scene.shape)) < 0.45) & ~scene.solid
        keys = ensemble_keys(trial, 4)
        a = simulate(scene, MOORE, keys=keys, init=init, max_steps=30)
        b = simulate(scene, FRICTION, keys=keys, init=init, params=HUGE, max_steps=30)
        np.testing.assert_array_equal(a.occ, b.occ)


def test_floor_reaction_balances_the_grains(moore_pile):
    for occ in moore_pile:
        f = force_pass(jnp.asarray(occ), None, 0.9, 0.43)
        assert bool(f.at_rest[jnp.asarray(occ)].all())  # static pile
        assert float(f.floor.sum()) == pytest.approx(occ.sum(), rel=1e-5)
        assert float(f.absorbed) == 0 and float(f.wall) == 0
        assert float(f.load[occ].min()) >= 1 - 1e-6  # every grain carries at least itself


def test_load_balance_with_walls_and_solids():
    h = scenes.hourglass()
    res = simulate(h, MOORE, seeds=1)
    occ = jnp.asarray(res.occ[0])
    f = force_pass(occ, jnp.asarray(h.solid), 0.9, 0.43, 0.43)
    total = float(f.floor.sum() + f.absorbed + f.wall)
    assert total == pytest.approx(float(occ.sum()), rel=1e-5)


def test_push_flips_sign_under_mirror(moore_pile, rng):
    occs = list(moore_pile) + [rng.random((12, 20)) < 0.6 for _ in range(3)]
    for occ in occs:
        occ = jnp.asarray(occ)
        f = force_pass(occ, None, 0.9, 0.43)
        g = force_pass(occ[:, ::-1], None, 0.9, 0.43)
        np.testing.assert_allclose(np.asarray(g.pushes[0]), -np.asarray(f.pushes[0])[:, ::-1], atol=1e-5)
        np.testing.assert_allclose(np.asarray(g.load), np.asarray(f.load)[:, ::-1], atol=1e-5)
        np.testing.assert_allclose(np.asarray(g.carry[0]), np.asarray(f.carry[1])[:, ::-1], atol=1e-5)  # c_+x, c_-x
        np.testing.assert_allclose(np.asarray(g.thrusts[0]), -np.asarray(f.thrusts[0])[:, ::-1], atol=1e-6)


def test_pushes_point_outward_on_a_pile(moore_pile):
    occ = moore_pile[0]
    f = force_pass(jnp.asarray(occ), None, 0.9, 0.43)
    cols = np.nonzero(occ[0])[0]
    centre = (cols[0] + cols[-1]) / 2
    d = np.asarray(f.pushes[0])[0]
    assert np.all(d[cols[cols > centre + 0.5]] > 0) and np.all(d[cols[cols < centre - 0.5]] < 0)


@pytest.mark.parametrize("mu", [(0.9, 0.43), (0.3, 0.1), (0.0, 0.0)])
def test_friction_conserves_mass_every_step(mu, rng):
    scene = random_scene(rng, (12, 18), fill=0.55)
    step = jax.jit(engine.make_step(scene, FRICTION))
    params = {"friction": jax.tree.map(jnp.float32, Friction(mu_grain=mu[0], mu_floor=mu[1], mu_wall=0.43))}
    state = engine.State(jnp.asarray(scene.init), jnp.int32(0))
    key = jax.random.key(1)
    for _ in range(30):
        state = step(state, key, params)
        assert int(state.occ.sum()) == scene.n_grains
        assert not np.any(np.asarray(state.occ) & scene.solid)


def test_frictionless_pile_runs_to_the_edge_and_is_flagged():
    res = simulate(scenes.cylinder(9, 6, margin=8), FRICTION, seeds=2, params={"friction": Friction(0.0, 0.0)})
    assert res.mass_conserved and res.edge_hit.all()


SWEEP_SCENE = scenes.cylinder(21, 14, margin=42)


@pytest.mark.slow  # 21 s (the default tier's budget)
def test_sim2_direction():
    """Towards Sim II: wider and lower than Sim I at the measured mu; wider still on a slippery floor.

    At the measured mu the 45-degree flanks of the Moore pile are steeper
    than atan(mu_grain) = 42 degrees, so their step-edge grains slide
    (docs/friction-model.md section 6a) and the crest sinks; a floor of
    mu_floor = 0.2 also lets the base spread.
    """
    keys = ensemble_keys(0, 64)
    params = {"friction": Friction(mu_grain=np.float32([0.9] * 64 + [0.9] * 64),
                                   mu_floor=np.float32([0.43] * 64 + [0.2] * 64))}
    a = metrics.crest(simulate(SWEEP_SCENE, MOORE, keys=keys).occ)
    res = simulate(SWEEP_SCENE, FRICTION, keys=jnp.tile(keys, 2), params=params)
    assert res.all_settled and res.mass_conserved and not res.edge_hit.any()
    measured, slippery = metrics.crest(res.occ[:64]), metrics.crest(res.occ[64:])
    assert measured["width_mm"]["mean"] > a["width_mm"]["mean"] + 1.5 * 3.5  # 1.5 cells wider
    assert measured["height_mm"]["mean"] < a["height_mm"]["mean"] - 1.5 * 3.5  # 1.5 cells lower
    assert slippery["width_mm"]["mean"] > measured["width_mm"]["mean"] + 3.5
    assert slippery["height_mm"]["mean"] < measured["height_mm"]["mean"]


@pytest.mark.slow
@pytest.mark.parametrize("name,values,fixed", [
    ("mu_floor", [0.1, 0.2, 0.3, 0.43, 0.6, 0.9, 1.2], Friction(mu_grain=0.9)),
    ("mu_grain", [0.3, 0.6, 0.9, 1.2, 1.5], Friction(mu_floor=0.43)),
])
def test_crest_is_monotone_in_mu(name, values, fixed):
    """Width non-increasing and height non-decreasing in each mu, within 3 sem."""
    r = sweep(SWEEP_SCENE, FRICTION, name, values, seeds=64, friction=fixed)
    assert not any(r["edge_hit_fraction"])
    assert monotone_violations(r["width_mm"]["mean"], r["width_mm"]["sem"], increasing=False) == []
    assert monotone_violations(r["height_mm"]["mean"], r["height_mm"]["sem"], increasing=True) == []
    # The sweep really responds: friction matters over this range.
    assert r["width_mm"]["mean"][0] > r["width_mm"]["mean"][-1] + 3.5


def test_changing_mu_does_not_recompile(compiles_once):
    compiles_once(scenes.cylinder(9, 6, margin=13), FRICTION,  # a scene no other test runs
                  [MEASURED["friction"], Friction(0.5, 0.2, 3.0), Friction(mu_floor=np.array([0.1, 0.9]))])


@pytest.mark.parametrize("bad", [-0.1, float("nan"), float("inf")])
@pytest.mark.parametrize("name", ["mu_grain", "mu_floor", "mu_wall"])
def test_bad_mu_raises_value_error(name, bad):
    with pytest.raises(ValueError, match=name):
        simulate(scenes.cylinder(9, 6), FRICTION, seeds=1, params={"friction": Friction(**{name: bad})})


@pytest.mark.parametrize("mu", [0.43, 0.6, 0.9])
@pytest.mark.parametrize("substrate", ["floor", "grain"])
def test_tilt_onset_single_layer_is_atan_mu(mu, substrate):
    friction = Friction(**{"mu_floor" if substrate == "floor" else "mu_grain": mu})
    out = tilt_angles(FRICTION, friction, substrate=substrate)
    assert out["onset_deg"] is not None
    assert abs(out["onset_deg"] - np.degrees(np.arctan(mu))) <= out["resolution_deg"] + 1e-4


@pytest.mark.slow  # 13 s (the default tier's budget); the single-layer onset tests stay
def test_tilt_onset_rises_with_mu_for_thick_layers():
    """Base sliding of a thick block; mu_grain is large so its 45-degree ends hold."""
    onsets = [tilt_angles(FRICTION, Friction(1e3, m, 0.43), layers=2)["onset_deg"]
              for m in (0.43, 0.6, 0.9)]
    assert onsets[0] < onsets[1] < onsets[2]


# 3 layers: 11 s, in the slow tier (the default tier's budget)
@pytest.mark.parametrize("layers", [2, pytest.param(3, marks=pytest.mark.slow)])
def test_a_45_degree_step_holds_iff_mu_grain_reaches_tan_45(layers):
    """Eq. 1 on a step: the block's 45-degree ends slide on the level iff mu_grain < tan(45 deg) = 1."""
    assert tilt_angles(FRICTION, Friction(0.95, 1e3, 0.43), layers=layers)["onset_deg"] == 0.0
    assert tilt_angles(FRICTION, Friction(1.05, 1e3, 0.43), layers=layers)["onset_deg"] > 0.0


def _context(scene, occ, params, key=jax.random.key(0)):
    from jaxca.lattice import neighbour
    from jaxca.rules.base import Context

    occ = jnp.asarray(occ)
    solid = jnp.asarray(scene.solid) if scene.solid.any() else None
    blocked = occ if solid is None else occ | solid
    coin = jax.random.bits(key, occ.shape, jnp.uint32)
    return Context(occ, solid, lambda o: neighbour(blocked, o, True), coin, jax.tree.map(jnp.float32, params))


@pytest.mark.parametrize("mu_floor", [0.2, 0.3, 0.43])
def test_every_sliding_body_is_pushed_harder_than_its_friction(moore_pile, mu_floor):
    """Eq. 1 for the body: the sum of D - C over every proposed train is > 0."""
    scene = scenes.cylinder(21, 14, margin=20)
    params = {"friction": Friction(mu_floor=mu_floor)}
    n_trains = 0

    @jax.jit
    def propose(occ):
        ctx = _context(scene, occ, params)
        return FRICTION.propose(ctx)[1], FRICTION.forces(ctx)

    for occ in moore_pile:
        aux, f = propose(jnp.asarray(occ))
        in_r, end_r, in_l, end_l = aux[:4]
        ex_r = np.asarray(f.pushes[0] - f.resist)
        ex_l = np.asarray(-f.pushes[0] - f.resist)[:, ::-1]
        for members, ends, ex in ((np.asarray(in_r), np.asarray(end_r), ex_r),
                                  (np.asarray(in_l), np.asarray(end_l), ex_l)):
            for z, b in {(z, int(ends[z, x])) for z, x in zip(*np.nonzero(members))}:
                body = members[z] & (ends[z] == b)
                assert ex[z][body].sum() > 0
                n_trains += 1
    assert n_trains > 0  # the check saw real trains


def test_friction_mass_fuzz(rng):
    """64 members with random mu (0 included) on a scene with solids: exact mass every step."""
    scene = random_scene(rng, (12, 20), fill=0.5)
    n = 64
    init = (rng.random((n, *scene.shape)) < 0.5) & ~scene.solid
    mu = rng.choice([0.0, 0.05, 0.3, 0.43, 0.9], size=(3, n)).astype(np.float32)
    params = {"friction": Friction(*mu, sigma=np.zeros(n, np.float32))}
    vstep = jax.vmap(engine.make_step(scene, FRICTION), in_axes=(engine.State(0, None), 0, 0),
                     out_axes=engine.State(0, None))
    keys = ensemble_keys(9, n)

    @jax.jit
    def run(occ):
        def body(s, _):
            s = vstep(s, keys, params)
            return s, s.occ.sum(axis=(1, 2))
        return jax.lax.scan(body, engine.State(occ, jnp.int32(0)), None, length=40)

    final, counts = run(jnp.asarray(init))
    np.testing.assert_array_equal(np.asarray(counts), np.broadcast_to(init.sum(axis=(1, 2)), (40, n)))
    assert not np.any(np.asarray(final.occ) & scene.solid)
    assert np.any(np.asarray(final.occ) != init)


def test_load_on_a_shelf_is_absorbed_by_the_shelf():
    """Independent load check: grains on a solid shelf load the shelf, not the floor."""
    init = np.zeros((8, 20), bool)
    solid = np.zeros_like(init)
    solid[3, 2:7] = True  # a shelf of 5 cells at row 3
    init[4:6, 3:6] = True  # 6 grains resting on it (a 3 x 2 block sits inside the shelf)
    init[0:2, 12:15] = True  # 6 grains on the floor
    f = force_pass(jnp.asarray(init), jnp.asarray(solid), 0.9, 0.43, 0.43)
    assert float(f.absorbed) == pytest.approx(6.0, rel=1e-6)
    assert float(f.floor.sum()) == pytest.approx(6.0, rel=1e-6)


def test_step_thrust_is_weight_times_step_slope():
    """tan(beta) = 1/m for a grain at the edge of a terrace of m grains that then drops."""
    occ = np.zeros((3, 12), bool)
    occ[0, 1:10] = True  # floor row, x = 1..9
    occ[1, 2:7] = True  # row 1, x = 2..6
    occ[2, 3:5] = True  # row 2, x = 3..4
    f = force_pass(jnp.asarray(occ), None, 0.9, 0.43)
    t = np.asarray(f.thrusts[0])
    assert t[1, 6] == pytest.approx(1 / 3)  # terrace x = 7..9 below it, then a drop: m = 3
    assert t[1, 2] == pytest.approx(-1.0)  # terrace x = 1 towards -x: m = 1, the 45-degree flank
    assert t[2, 4] == pytest.approx(1 / 2) and t[2, 3] == pytest.approx(-1.0)
    assert np.all(t[0] == 0)  # the floor row stands on the floor, not on a step
    assert np.all(t[1, 3:6] == 0)  # inner grains: no open side


def _count_eqns(jaxpr):
    n = 0
    for eqn in jaxpr.eqns:
        n += 1
        for v in eqn.params.values():  # nested scans, while loops, checkpoints
            inner = getattr(v, "jaxpr", None)
            if inner is not None and hasattr(inner, "eqns"):
                n += _count_eqns(inner)
    return n


def test_scene_without_walls_compiles_no_wall_term():
    """mu_wall is read only where the scene has solid cells: the no-wall step ignores it."""
    params = {"friction": jax.tree.map(jnp.float32, Friction())}
    key = jax.random.key(0)
    open_scene = scenes.cylinder(9, 6, margin=5)
    walled = scenes.Scene("walled", open_scene.init, np.zeros((6, 19), bool) | (np.arange(19) == 0))
    j_open = jax.make_jaxpr(engine.make_step(open_scene, FRICTION))(
        engine.State(jnp.asarray(open_scene.init), jnp.int32(0)), key, params)
    j_wall = jax.make_jaxpr(engine.make_step(walled, FRICTION))(
        engine.State(jnp.asarray(walled.init), jnp.int32(0)), key, params)
    mu_wall_open = j_open.jaxpr.invars[-2]  # a Friction flattens in field order: mu_grain, mu_floor, mu_wall, sigma
    used = {v for eqn in j_open.jaxpr.eqns for v in eqn.invars if not hasattr(v, "val")}
    assert mu_wall_open not in used
    assert _count_eqns(j_open.jaxpr) < _count_eqns(j_wall.jaxpr)
