"""Dynamic friction (docs/friction-model.md section 13): a grain in motion is held by the dynamic coefficients."""
import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from calibrate.judge import small_scene
from jaxca import Friction, baseline, engine, metrics, scenes, simulate
from jaxca.cli import main
from jaxca.rules import FRICTION, FRICTION3D, FRICTION_DISORDER, MOORE, with_dynamic
from jaxca.tilt import tilt_angles

DYNAMIC = with_dynamic(FRICTION)
SMALL = small_scene()


def _oracle_runs(scene, rule, step_fn, mus, dyn, seed, steps):
    """Step JAX (``make_step`` vmapped, the moving plane carried) and the NumPy oracle side by side.

    Returns ``(moving member-steps, member-steps whose move differs from the static rule's)``.
    """
    b = len(mus[0])
    layout = engine.bit_layout(rule.coin_bits, rule.ranks)
    step = jax.jit(jax.vmap(engine.make_step(scene, rule), in_axes=(engine.State(0, None, 0), 0, 0)))
    static = jax.jit(jax.vmap(engine.make_step(scene, FRICTION3D if scene.ndim == 3 else FRICTION),
                              in_axes=(engine.State(0, None), 0, 0)))
    planes = jax.jit(jax.vmap(lambda k, t: engine.step_bits(k, t, scene.shape, layout[0]), in_axes=(0, None)))
    keys = engine.ensemble_keys(seed, b)
    f32 = [np.asarray(m, np.float32) for m in (*mus, *dyn)]
    params = {"friction": Friction(*f32[:3], np.zeros(b, np.float32), *f32[3:])}
    solid = scene.solid if scene.solid.any() else None
    occ = np.broadcast_to(scene.init, (b, *scene.shape)).copy()
    moving = np.zeros_like(occ)
    live = differs = 0
    spatial = tuple(range(1, scene.ndim + 1))
    for t in range(steps):
        new = step(engine.State(jnp.asarray(occ), jnp.int32(t), jnp.asarray(moving)), keys, params)
        bits = np.moveaxis(np.asarray(planes(keys, jnp.int32(t))), 1, 0)
        ref, ref_moving = step_fn(occ, solid, bits, *f32[:3], layout, moving=moving, dynamic=tuple(f32[3:]))
        np.testing.assert_array_equal(np.asarray(new.occ), ref, err_msg=f"step {t}")
        np.testing.assert_array_equal(np.asarray(new.moving), ref_moving, err_msg=f"step {t}")
        assert np.array_equal(ref.sum(axis=spatial), occ.sum(axis=spatial))
        plain = np.asarray(static(engine.State(jnp.asarray(occ), jnp.int32(t)), keys,
                                  {"friction": Friction(*f32[:3], np.zeros(b, np.float32))}).occ)
        live += int(moving.any(axis=spatial).sum())
        differs += int((plain != ref).any(axis=spatial).sum())
        occ, moving = ref, ref_moving
    return live, differs


def test_numpy_dynamic_friction_step_equals_jax_with_walls():
    """Posts beside the collapsing block (walls, so the wall term and its dynamic coefficient are live), 16
    members, 40 steps."""
    base = scenes.cylinder(9, 8, margin=12)
    solid = np.zeros(base.shape, bool)
    solid[:3, 6] = solid[:3, 26] = True  # three cells high, six cells from the block on either side
    scene = scenes.Scene("posts", base.init, solid)
    rng = np.random.default_rng(3)
    b = 16
    mus = [rng.choice([0.3, 0.6, 0.9], b), rng.choice([0.2, 0.43, 0.6], b), rng.choice([0.2, 0.43, 0.9], b)]
    dyn = [m * rng.choice([0.3, 0.6, 1.0], b) for m in mus]
    live, differs = _oracle_runs(scene, DYNAMIC, baseline.friction_step, mus, dyn, 2, 40)
    assert live > 300 and differs > 20, (live, differs)  # 585 and 58 when written


def test_numpy_dynamic_friction3d_step_equals_jax():
    """The small 3D pipe, 4 members with low dynamic coefficients, every step of the collapse."""
    b = 4
    mus = [[0.9, 0.6, 0.5, 0.9], [0.43, 0.3, 0.43, 0.6], [0.43] * b]
    dyn = [[0.3, 0.6, 0.2, 0.45], [0.15, 0.1, 0.43, 0.2], [0.43] * b]
    live, differs = _oracle_runs(small_scene(3), with_dynamic(FRICTION3D), baseline.friction3d_step, mus, dyn, 4,
                                 24)
    assert live > 30 and differs > 10, (live, differs)  # 50 and 29 when written


@pytest.mark.parametrize("scene, static, kw", [
    (scenes.cylinder(9, 6, margin=12, lift_speed=0.5), FRICTION, {}),  # the lifted pipe's walls
    (SMALL, FRICTION_DISORDER, {"sigma": 0.3}),
    pytest.param(small_scene(3), FRICTION3D, {}, marks=pytest.mark.slow),  # 3D: 20 s (the default tier's budget)
])
def test_dynamic_equal_to_static_is_the_static_rule_bit_for_bit(scene, static, kw):
    fr = Friction(mu_grain=0.5, mu_floor=0.3, mu_wall=0.4, **kw)
    a = simulate(scene, static, seeds=6, seed=2, params={"friction": fr}, max_steps=600)
    b = simulate(scene, with_dynamic(static), seeds=6, seed=2, params={"friction": fr}, max_steps=600, chunk=7)
    np.testing.assert_array_equal(a.occ, b.occ)
    np.testing.assert_array_equal(a.settle_step, b.settle_step)
    # the dynamic rule settles after two quiet steps (jaxca.engine.settle.quiet_steps): one more, moving nothing
    assert b.steps == a.steps + 1 and a.all_settled and b.all_settled
    # ... and a lower dynamic coefficient does change the outcome (the plane is really read).
    c = simulate(scene, with_dynamic(static), seeds=6, seed=2, max_steps=600,
                 params={"friction": fr.replace(mu_grain_dynamic=0.2, mu_floor_dynamic=0.1)})
    assert not np.array_equal(a.occ, c.occ) and c.mass_conserved and c.all_settled


def test_lower_dynamic_friction_spreads_the_pile_further():
    """Moving grains held less: the collapse runs out further and ends lower, the more so the lower
    mu_grain_dynamic (32 members; the small pile's base does not slide, so mu_floor_dynamic barely acts here)."""
    fr = Friction(mu_grain=0.9, mu_floor=0.43)
    runs = [simulate(SMALL, DYNAMIC, seeds=32, seed=1, params={"friction": fr.replace(mu_grain_dynamic=g)},
                     max_steps=2000) for g in (0.9, 0.45, 0.18)]
    c = [metrics.crest(r.occ) for r in runs]
    assert all(r.all_settled and r.mass_conserved for r in runs)
    for lo, hi in ((c[0], c[1]), (c[1], c[2])):  # 87.6, 100.2, 131.6 mm wide when written
        w_lo, w_hi = lo["width_mm"], hi["width_mm"]
        assert w_hi["mean"] > w_lo["mean"] + 3 * np.hypot(w_hi["sem"], w_lo["sem"]) + 3.5
        assert hi["height_mm"]["mean"] <= lo["height_mm"]["mean"]


def test_static_rules_carry_no_motion_plane():
    """A gravity rule and the static friction rule compile nothing of motion: their state has no plane."""
    for rule in (MOORE, FRICTION):
        step = engine.make_step(SMALL, rule)
        out = jax.eval_shape(step, engine.State(jnp.asarray(SMALL.init), jnp.int32(0)), jax.random.key(0),
                             jax.tree.map(lambda v: v[0], engine.resolve_params(SMALL, rule, None, 1)))
        assert out.moving is None
    out = jax.eval_shape(engine.make_step(SMALL, DYNAMIC), engine.State(jnp.asarray(SMALL.init), jnp.int32(0)),
                         jax.random.key(0), jax.tree.map(lambda v: v[0], engine.resolve_params(SMALL, DYNAMIC, None, 1)))
    assert out.moving.shape == SMALL.shape and out.moving.dtype == bool


def test_changing_a_dynamic_coefficient_does_not_recompile(compiles_once):
    compiles_once(scenes.cylinder(9, 6, margin=9), DYNAMIC,  # a runner of its own
                  [Friction(mu_grain_dynamic=0.5), Friction(mu_grain_dynamic=0.2, mu_floor_dynamic=0.1),
                   Friction(mu_floor_dynamic=np.array([0.1, 0.3]))])


@pytest.mark.parametrize("bad, word", [
    (Friction(mu_grain_dynamic=1.2), "at most mu_grain"),
    (Friction(mu_floor=0.3, mu_floor_dynamic=np.array([0.1, 0.31])), "at most mu_floor"),
    (Friction(mu_wall_dynamic=-0.1), "mu_wall_dynamic must be finite"),
    (Friction(mu_floor_dynamic=float("nan")), "mu_floor_dynamic must be finite"),
])
def test_bad_dynamic_coefficients_are_refused(bad, word):
    with pytest.raises(ValueError, match=word):
        simulate(SMALL, DYNAMIC, seeds=2, params={"friction": bad})


def test_a_dynamic_coefficient_needs_the_dynamic_rule_and_moving_needs_a_grain():
    with pytest.raises(ValueError, match="with_dynamic"):
        simulate(SMALL, FRICTION, seeds=1, params={"friction": Friction(mu_grain_dynamic=0.3)})
    simulate(SMALL, FRICTION, seeds=1, max_steps=2, params={"friction": Friction(mu_grain_dynamic=0.9)})  # = static
    with pytest.raises(ValueError, match="track motion"):
        simulate(SMALL, FRICTION, seeds=1, moving=SMALL.init)
    with pytest.raises(ValueError, match="no grain"):
        simulate(SMALL, DYNAMIC, seeds=1, moving=~SMALL.init)


@pytest.mark.parametrize("substrate, mu", [("floor", (0.6, 0.3)), ("grain", (0.9, 0.5))])
def test_tilt_onset_is_atan_static_and_stop_is_atan_dynamic(substrate, mu):
    name = "mu_floor" if substrate == "floor" else "mu_grain"
    fr = Friction(**{name: mu[0], name + "_dynamic": mu[1]})
    out = tilt_angles(FRICTION, fr, substrate=substrate)
    grid = out["resolution_deg"] + 1e-4
    assert abs(out["onset_deg"] - np.degrees(np.arctan(mu[0]))) <= grid
    assert abs(out["stop_deg"] - np.degrees(np.arctan(mu[1]))) <= grid
    same = tilt_angles(FRICTION, Friction(**{name: mu[0]}), substrate=substrate)
    assert same["onset_deg"] == same["stop_deg"] == out["onset_deg"]


@pytest.mark.parametrize("substrate", ["floor", "grain"])
def test_between_the_two_angles_the_layer_shows_hysteresis(substrate):
    """At rest the layer stays at rest for 4 steps; set moving, it slides in every one of them."""
    name = "mu_floor" if substrate == "floor" else "mu_grain"
    fr = Friction(**{name: 0.8, name + "_dynamic": 0.4})
    between = float(np.degrees(np.arctan(0.6)))
    scene = scenes.tilt(substrate=substrate)
    p = {"friction": fr, "tilt_deg": between}
    rest = simulate(scene, DYNAMIC, seeds=1, params=p, max_steps=4)
    going = simulate(scene, DYNAMIC, seeds=1, params=p, max_steps=4, moving=scene.init)
    assert np.array_equal(rest.occ[0], scene.init) and rest.settle_step[0] == 0
    assert going.settle_step[0] == 4 and going.steps == 4 and going.mass_conserved
    shift = np.argmax(going.occ[0].any(axis=0)) - np.argmax(scene.init.any(axis=0))
    assert shift == 4  # one cell down the slope per step, as one body


def test_cli_dynamic_flags(capsys):
    assert main(["simulate", "--json", "--quiet", "--rule", "friction", "--mu-floor-dynamic", "0.2", "--seeds", "4",
                 "--width-cells", "9", "--height-cells", "6"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["rule"] == "friction-dynamic" and out["params"]["mu_floor_dynamic"] == pytest.approx(0.2)
    assert out["params"]["mu_grain_dynamic"] == pytest.approx(0.9)  # defaults to the static value
    assert main(["simulate", "--json", "--scene", "tilt", "--rule", "friction", "--mu-floor", "0.6",
                 "--mu-floor-dynamic", "0.3"]) == 0
    tilt = json.loads(capsys.readouterr().out)
    assert abs(tilt["onset_deg"] - 30.96) < 0.06 and abs(tilt["stop_deg"] - 16.70) < 0.06
    for argv, word in ((["--mu-floor", "0.3", "--mu-floor-dynamic", "0.4"], "--mu-floor-dynamic must be at most"),
                       (["--rule", "moore", "--mu-grain-dynamic", "0.4"], "friction-rule option"),
                       (["--mu-wall-dynamic", "0.1"], "no walls")):
        assert main(["simulate", "--rule", "friction", *argv]) == 2
        err = capsys.readouterr().err
        assert word in err and len(err.strip().splitlines()) == 1, err


@pytest.mark.slow  # two sweeps of the 2D rule (the default tier's budget)
def test_sweep_of_a_dynamic_coefficient(capsys):
    assert main(["sweep", "--json", "--quiet", "--param", "mu_grain_dynamic=0.2:0.9:3", "--seeds", "8",
                 "--width-cells", "9", "--height-cells", "6"]) == 0
    sw = json.loads(capsys.readouterr().out)
    assert sw["rule"] == "friction-dynamic" and sw["sweeps"][0]["param"] == "mu_grain_dynamic"
    w = sw["sweeps"][0]["width_mm"]["mean"]
    assert w[0] > w[-1] + 3.5  # less dynamic grain friction, a wider crest
    assert main(["sweep", "--param", "mu_floor_dynamic=0.1:0.6:3", "--seeds", "2"]) == 2  # above mu_floor 0.43
