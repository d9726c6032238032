"""Quenched friction disorder (docs/friction-model.md section 11): the invariants, not tuned numbers."""
import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from calibrate.judge import crest_at, small_scene
from jaxca import Friction, engine, scenes, simulate
from jaxca.cli import main
from jaxca.engine.step import State, make_step, site_bits
from jaxca.lattice import CELL_MM
from jaxca.rules import FRICTION, FRICTION3D, FRICTION3D_DISORDER, FRICTION_DISORDER, MOORE, with_disorder
from jaxca.rules.friction import disorder_factor

SMALL = small_scene()
LOW = Friction(0.5, 0.3, 0.4)  # low enough that trains and carried stacks occur


@pytest.mark.parametrize("scene,plain,disordered", [
    (scenes.cylinder(9, 6, margin=12, lift_speed=0.5), FRICTION, FRICTION_DISORDER),  # lifted pipe: walls
    # 3D: 42 s, in the slow tier (the default tier's budget)
    pytest.param(small_scene(3), FRICTION3D, FRICTION3D_DISORDER, marks=pytest.mark.slow),
])
def test_sigma_zero_is_the_paper_rule_bit_for_bit(scene, plain, disordered):
    a = simulate(scene, plain, seeds=6, seed=2, params={"friction": LOW}, max_steps=600)
    b = simulate(scene, disordered, seeds=6, seed=2, params={"friction": LOW.replace(sigma=0.0)}, max_steps=600)
    np.testing.assert_array_equal(a.occ, b.occ)
    np.testing.assert_array_equal(a.settle_step, b.settle_step)
    assert a.steps == b.steps and a.all_settled
    # ... and a non-zero sigma does change the outcome (the field is really applied).
    c = simulate(scene, disordered, seeds=6, seed=2, params={"friction": LOW.replace(sigma=0.3)}, max_steps=600)
    assert not np.array_equal(a.occ, c.occ) and c.mass_conserved


@pytest.mark.parametrize("sigma", [0.1, 0.5, 1.0])
def test_factor_has_mean_one_and_median_exp_minus_half_sigma_squared(sigma):
    bits = site_bits(jax.random.key(7), (1024, 1024))
    f = np.asarray(disorder_factor(bits, sigma), np.float64)
    sem = f.std(ddof=1) / np.sqrt(f.size)
    assert abs(f.mean() - 1.0) < 4 * sem
    assert abs(np.log(np.median(f)) + sigma**2 / 2) < 0.01
    assert np.all(np.isfinite(f)) and np.all(f > 0)
    assert np.all(np.asarray(disorder_factor(bits, 0.0)) == 1.0)


def test_every_word_gives_a_finite_factor_and_exactly_one_at_sigma_zero():
    """The extreme words too (all ones: u stays below 1): no inf, no NaN, and the field is symmetric."""
    words = jnp.uint32([0, 1, 0x1FF, 0x200, 0x7FFFFFFF, 0x80000000, 0xFFFFFE00, 0xFFFFFF00, 0xFFFFFFFF])
    for sigma in (0.0, 0.2, 1.0, 2.0):
        f = np.asarray(disorder_factor(words, sigma))
        assert np.all(np.isfinite(f)) and np.all(f > 0)
    assert np.all(np.asarray(disorder_factor(words, 0.0)) == 1.0)
    lo, hi = (float(np.log(disorder_factor(jnp.uint32([w]), 1.0)[0])) + 0.5 for w in (0, 0xFFFFFFFF))
    assert lo == pytest.approx(-hi, abs=1e-5) and hi > 5  # xi(u) = -xi(1 - u); the tails reach |xi| = 5.29


def test_the_disorder_is_quenched_per_member_and_site():
    """The contact mu a step uses is mu times the member's factor field, the same at every step."""
    scene, sigma = SMALL, 0.4
    step = jax.jit(make_step(scene, FRICTION_DISORDER, with_aux=True))
    params = {"friction": jax.tree.map(jnp.float32, LOW.replace(sigma=sigma))}
    key = engine.ensemble_keys(5, 2)[1]
    want = np.asarray(disorder_factor(site_bits(key, scene.shape), sigma))
    state = State(jnp.asarray(scene.init), jnp.int32(0))
    seen = []
    for _ in range(6):
        new, aux = step(state, key, params)
        occ = np.asarray(state.occ)
        on_grain = occ & np.concatenate([np.zeros((1, occ.shape[1]), bool), occ[:-1]])  # contact with a grain
        on_floor = occ.copy()
        on_floor[1:] = False
        cmu = np.asarray(aux[-2])
        np.testing.assert_allclose(cmu[on_grain], (LOW.mu_grain * want)[on_grain], rtol=1e-6)
        np.testing.assert_allclose(cmu[on_floor], (LOW.mu_floor * want)[on_floor], rtol=1e-6)
        seen.append(int(on_grain.sum()))
        state = new
    assert min(seen) > 0
    # Another member has another field; the same member always the same one.
    other = np.asarray(disorder_factor(site_bits(engine.ensemble_keys(5, 2)[0], scene.shape), sigma))
    assert not np.array_equal(want, other)
    np.testing.assert_array_equal(want, np.asarray(disorder_factor(site_bits(key, scene.shape), sigma)))


def test_same_seed_same_disorder_and_trajectory():
    p = {"friction": LOW.replace(sigma=0.3)}
    a = simulate(SMALL, FRICTION_DISORDER, seeds=4, seed=9, params=p)
    b = simulate(SMALL, FRICTION_DISORDER, seeds=4, seed=9, params=p, chunk=7)
    c = simulate(SMALL, FRICTION_DISORDER, seeds=4, seed=10, params=p)
    np.testing.assert_array_equal(a.occ, b.occ)
    assert not np.array_equal(a.occ, c.occ)


@pytest.mark.slow
@pytest.mark.parametrize("sigma", [1e-4, 0.2, 0.5])
def test_every_member_settles_and_keeps_its_mass(sigma):
    """Quenched disorder is a fixed heterogeneous mu: the pile comes to rest (no creep), grains are conserved.

    (Up to sigma 0.5; from sigma 1 a few members fall into two-step cycles, docs/friction-model.md section 11.)
    """
    for scene, rule in ((SMALL, FRICTION_DISORDER), (small_scene(3), FRICTION3D_DISORDER)):
        r = simulate(scene, rule, seeds=8, seed=1, params={"friction": Friction(sigma=sigma)}, max_steps=3000)
        assert r.all_settled and r.mass_conserved and r.steps < 3000


@pytest.mark.slow
def test_disorder_removes_the_staircase_in_mu_grain():
    """Small 2D pile, mu_grain 0.5 .. 1.2 by 0.05, 64 members with common random numbers.

    Without disorder the width has a plateau and a jump larger than 2 sem + 1 cell between neighbouring
    mu; with sigma = 0.2 it falls monotonically (within 2 sem) with no such jump.
    """
    g = np.round(np.arange(0.5, 1.201, 0.05), 3)
    mus = Friction(mu_grain=g)

    def worst(r):
        w, s = r["width_mm"], r["width_sem"]
        tol = 2 * np.hypot(s[1:], s[:-1])
        rise = np.diff(w) - tol  # > 0: not monotone (falling) within 2 sem
        jump = -np.diff(w) - tol - CELL_MM  # > 0: a jump larger than 2 sem + 1 cell
        assert r["edge_hit"].max() == 0 and r["settled"].min() == 1
        return rise.max(), jump.max()

    rise0, jump0 = worst(crest_at(mus, seeds=64, scene=SMALL))
    rise, jump = worst(crest_at(mus.replace(sigma=0.2), seeds=64, scene=SMALL))
    assert jump0 > 0  # the paper's rule: a staircase
    assert rise <= 0 and jump <= 0  # disorder: smooth and monotone


def test_changing_disorder_does_not_recompile(compiles_once):
    compiles_once(scenes.cylinder(9, 6, margin=11), FRICTION_DISORDER,  # a runner of its own
                  [Friction(sigma=0.1), Friction(mu_grain=0.6, sigma=0.7), Friction(sigma=np.array([0.0, 2.0]))])


@pytest.mark.parametrize("bad", [-0.1, float("nan"), float("inf"), 3.5])
def test_bad_disorder_is_a_one_line_error(bad, capsys):
    with pytest.raises(ValueError, match="disorder"):
        simulate(SMALL, FRICTION_DISORDER, seeds=1, params={"friction": Friction(sigma=bad)})
    assert main(["simulate", "--rule", "friction", "--disorder", str(bad), "--seeds", "2"]) == 2
    err = capsys.readouterr().err
    assert "disorder" in err and len(err.strip().splitlines()) == 1


def test_disorder_is_refused_where_it_means_nothing(capsys):
    with pytest.raises(ValueError, match="friction rules"):
        with_disorder(MOORE)
    for argv in (["--rule", "moore", "--disorder", "0.2"], ["--scene", "tilt", "--rule", "friction", "--disorder", "0.2"]):
        assert main(["simulate", *argv]) == 2
        assert len(capsys.readouterr().err.strip().splitlines()) == 1


@pytest.mark.slow  # 15 s (the default tier's budget)
def test_cli_simulate_and_sweep_with_disorder(capsys):
    assert main(["simulate", "--json", "--quiet", "--rule", "friction", "--disorder", "0.2", "--seeds", "4",
                 "--width-cells", "11", "--height-cells", "8"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["rule"] == "friction-disorder" and out["params"]["sigma"] == pytest.approx(0.2)
    assert out["settled"] and out["mass_conserved"]
    assert main(["sweep", "--json", "--quiet", "--param", "sigma=0:0.4:3", "--seeds", "4", "--width-cells", "11",
                 "--height-cells", "8"]) == 0
    sw = json.loads(capsys.readouterr().out)
    assert sw["rule"] == "friction-disorder" and sw["sweeps"][0]["param"] == "sigma"
    assert len(sw["sweeps"][0]["values"]) == 3


@pytest.mark.slow  # 21 s (the default tier's budget)
def test_calibrate_fit_grid_with_disorder_is_judged_on_the_disordered_ca(capsys):
    from calibrate.cli import main as cal_main
    from calibrate.fit import as_friction
    from calibrate.judge import crest_at

    argv = ["fit", "--small", "--dim", "2", "--method", "grid", "--disorder", "0.2", "--points", "3", "--iters", "1",
            "--seeds", "4", "--validate-seeds", "4", "--json", "--quiet"]
    assert cal_main(argv) == 0
    d = json.loads(capsys.readouterr().out)
    assert d["mu"]["disorder"] == 0.2
    # The validation is the disordered exact CA at the fitted mu, on its fresh seeds (seed + 1).
    ev = crest_at(as_friction([d["mu"]]), seeds=4, seed=1, scene=SMALL)
    assert d["exact"]["width_mm"]["mean"] == pytest.approx(float(ev["width_mm"][0]))
    plain = crest_at(as_friction([{k: v for k, v in d["mu"].items() if k != "disorder"}]), seeds=4, seed=1,
                     scene=SMALL)
    assert float(plain["width_mm"][0]) != float(ev["width_mm"][0])
    # --disorder is not --cma-step (CMA-ES's step), and the gradient methods refuse it until their twin has it.
    assert cal_main(["fit", "--small", "--dim", "2", "--method", "relaxed", "--disorder", "0.2", "--quiet"]) == 2
    assert "--disorder" in capsys.readouterr().err


def test_a_sweep_past_the_range_and_a_disorder_in_start_are_one_line_errors(capsys):
    from calibrate.fit import grid_fit

    assert main(["sweep", "--param", "sigma=0:5:40", "--seeds", "2"]) == 2
    assert len(capsys.readouterr().err.strip().splitlines()) == 1
    with pytest.raises(ValueError, match="disorder is its own argument"):
        grid_fit(start={"disorder": 0.2}, scene=SMALL, progress=False)
