"""The main job's fit (calibrate.fit.newton_fit): Gauss-Newton on the exact disordered CA, and its one-cell range."""
import json

import numpy as np
import pytest

from calibrate.cli import build_parser, fill_dim_defaults, main
from calibrate.fit import newton_fit
from calibrate.fit.newton import crn_jacobian, gauss_newton_step
from calibrate.fit.uncertainty import one_cell_range
from calibrate.judge import crest_at, small_scene
from calibrate.targets import Target
from jaxca import Friction

SMALL3 = small_scene(3)
TRUTH = {"mu_grain": 0.62, "mu_floor": 0.43}  # away from the measured 0.9 and from the trust region's first step


def test_gauss_newton_step_solves_a_linear_crest_and_leaves_an_inert_coefficient_alone():
    t = Target(150.0, 30.0)
    jac = np.array([[-80.0, 0.0], [30.0, 0.0]])  # mm per unit mu; the second coefficient moves nothing
    x_true = 0.5
    crest = np.array([150.0, 30.0]) + jac[:, 0] * (0.8 - x_true)  # the crest at mu_grain 0.8 of a linear model
    d = gauss_newton_step(jac, crest, t)
    assert d[0] == pytest.approx(x_true - 0.8, abs=1e-9) and d[1] == 0.0


def test_gauss_newton_step_is_the_least_squares_minimum_of_the_loss_when_both_numbers_cannot_be_met():
    from calibrate.loss import loss

    t = Target(150.0, 30.0, 1.0, 2.0)
    jac = np.array([[-80.0], [30.0]])  # one coefficient, two numbers: no mu meets both
    crest = np.array([140.0, 33.0])
    d = gauss_newton_step(jac, crest, t)[0]
    grid = np.linspace(-0.5, 0.5, 200_001)
    brute = grid[np.argmin(loss(crest[0] + jac[0, 0] * grid, crest[1] + jac[1, 0] * grid, t))]
    assert d == pytest.approx(brute, abs=1e-5) and d < 0


def test_jacobian_threshold_is_student_t_on_the_members():
    # a signal at t = 2.6: significant on 8 members (2.36), not on 4 (3.18)
    def ev_for(diff):
        n = len(diff)
        return {"width_all": np.array([[100.0] * n, [100.0] * n, list(100.0 + np.asarray(diff))]),
                "height_all": np.zeros((3, n))}
    for n, kept in ((8, True), (4, False)):
        base = np.array([1.0, -1.0] * (n // 2))
        diff = 0.5 + base  # mean 0.5, std ~1.07 (n=8) / 1.15 (n=4)
        tval = diff.mean() / (diff.std(ddof=1) / np.sqrt(n))
        diff = diff * 1.0 + (2.6 - tval) * diff.std(ddof=1) / np.sqrt(n)  # shift the mean to t = 2.6
        jac, sem = crn_jacobian(ev_for(diff), [(1, 2, 1.0)])
        assert diff.mean() / sem[0, 0] == pytest.approx(2.6)
        assert bool(jac[0, 0] != 0) == kept


def test_jacobian_keeps_signal_and_zeroes_a_single_member_jump():
    # rows: the point, then mu_grain -h, +h, then mu_floor -h, +h (central differences over 2 h = 0.1)
    ev = {"width_all": np.array([[150.0] * 8, [150.0] * 8, list(146.0 + 0.1 * np.arange(8)), [150.0] * 8,
                                 [150.0] * 8]),
          "height_all": np.array([[28.0] * 8] * 4 + [[28.0] * 7 + [31.5]])}
    jac, sem = crn_jacobian(ev, [(1, 2, 0.1), (3, 4, 0.1)])
    assert jac[0, 0] == pytest.approx(np.mean(146.0 + 0.1 * np.arange(8) - 150.0) / 0.1)
    assert jac[1, 1] == 0.0 and sem[1, 1] > 0  # one member of 8 jumping a cell is not significant (t at 95 %)


def test_one_cell_range_of_a_linear_crest_is_the_analytic_interval():
    t = Target(150.0, 30.0)
    mu = {"mu_grain": 0.5, "mu_floor": 0.43}
    jac = np.array([[-70.0, 0.0], [35.0, 0.0]])
    r = one_cell_range(mu, jac, (150.0, 30.0), (0.0, 0.0), t, ("mu_grain", "mu_floor"))
    # the width binds (|-70 d| <= 3.5 -> d in [-0.05, 0.05]; the height allows 0.1); grid step 0.0035
    assert r["mu_grain"]["low"] == pytest.approx(0.45, abs=0.004)
    assert r["mu_grain"]["high"] == pytest.approx(0.55, abs=0.004)
    assert r["mu_grain"]["identified"] and r["mu_grain"]["se"] == 0.0
    s = (0.4, 0.9)  # the search crest's sem: se is the least-squares error of mu_grain
    se = one_cell_range(mu, jac, (150.0, 30.0), (0.0, 0.0), t, ("mu_grain", "mu_floor"), fit_sem=s)["mu_grain"]["se"]
    assert se == pytest.approx(np.hypot(70 * s[0], 35 * s[1]) / (70 ** 2 + 35 ** 2))
    assert (r["mu_floor"]["low"], r["mu_floor"]["high"], r["mu_floor"]["identified"]) == (0.1, 1.5, False)
    wide = one_cell_range(mu, jac, (150.0, 30.0), (0.5, 0.5), t, ("mu_grain", "mu_floor"))
    assert wide["mu_grain"]["high"] - wide["mu_grain"]["low"] < r["mu_grain"]["high"] - r["mu_grain"]["low"]
    assert one_cell_range(mu, jac[:, :1], (160.0, 40.0), (0.0, 0.0), t, ("mu_grain",)
                          )["mu_grain"]["low"] is None  # no mu keeps both numbers within a cell


@pytest.mark.slow
def test_synthetic_target_on_the_small_3d_scene_is_recovered_within_one_cell_and_its_range_holds_the_truth():
    """A target made by the exact disordered 3D CA at TRUTH (static friction), fitted from the measured mu."""
    ev = crest_at(Friction(**TRUTH, sigma=0.2), seeds=64, seed=99, scene=SMALL3)
    target = Target(float(ev["width_mm"][0]), float(ev["height_mm"][0]))
    r = newton_fit(target, "static", scene=SMALL3, validate_seeds=64, progress=False)
    assert r.method == "newton" and r.mu["disorder"] == 0.2 and r.exact["seeds"] == 64
    assert abs(r.exact["error_mm"]["width"]) <= 3.5 and abs(r.exact["error_mm"]["height"]) <= 3.5
    g = r.uncertainty["mu_grain"]
    assert g["identified"] and g["low"] <= TRUTH["mu_grain"] <= g["high"]
    f = r.uncertainty["mu_floor"]
    assert f["low"] <= TRUTH["mu_floor"] <= f["high"]
    first = next(m for row, m in zip(r.trajectory, r.iteration_members)
                 if abs(row.width_mm - target.width_mm) <= 3.5 and abs(row.height_mm - target.height_mm) <= 3.5)
    assert r.members_to_one_cell == first and r.members == r.iteration_members[-1] + 64
    # far iterations: 3 points x 4 seeds; near ones: 5 points x 8 seeds; the last ones are near
    steps = np.diff([0] + r.iteration_members)
    assert set(steps) <= {12, 40} and steps[0] == 12 and steps[-1] == 40
    assert list(steps) == sorted(steps)  # once near, for good


@pytest.mark.slow  # a small 3D fit of about 30 s (the default tier's budget)
def test_a_synthetic_dynamic_pair_is_recovered_with_the_static_coefficients_held():
    """Target made at the dynamic pair (0.5, 0.3) with the measured static mu held (small 3D scene, sigma 0.2):
    the default fit (the dynamic coefficients) lands within a cell, its ranges hold the truth, and
    mu_floor_dynamic, which the small pile's crest does not move, is reported at its static value."""
    truth = Friction(mu_grain_dynamic=0.5, mu_floor_dynamic=0.3, sigma=0.2)
    ev = crest_at(truth, seeds=64, seed=99, scene=SMALL3)
    target = Target(float(ev["width_mm"][0]), float(ev["height_mm"][0]))
    r = newton_fit(target, scene=SMALL3, validate_seeds=64, progress=False)
    assert r.mu["mu_grain"] == 0.9 and r.mu["mu_floor"] == 0.43  # held at the measured values
    assert abs(r.exact["error_mm"]["width"]) <= 3.5 and abs(r.exact["error_mm"]["height"]) <= 3.5
    g, f = r.uncertainty["mu_grain_dynamic"], r.uncertainty["mu_floor_dynamic"]
    assert g["identified"] and g["low"] <= 0.5 <= g["high"] and g["high"] <= 0.9
    # not identified (the small pile's base never slides): reported at its static value, not the truth's 0.3
    # nor the search's 0.215, and its range is the whole box, which holds the truth
    assert not f["identified"] and r.mu["mu_floor_dynamic"] == 0.43 and f["low"] <= 0.3 <= f["high"]
    assert r.trajectory[0].mu == {"mu_grain_dynamic": 0.45, "mu_floor_dynamic": 0.215}  # searched from half


@pytest.mark.parametrize("argv, method, dim, seeds, vseeds", [
    ([], "newton", 3, 8, 64), (["--dim", "2"], "newton", 2, 16, 256), (["--method", "grid"], "grid", 3, 2, 64),
    (["--dim", "2", "--method", "relaxed"], "relaxed", 2, 32, 256),
])
def test_the_main_job_defaults_to_the_3d_newton_fit(argv, method, dim, seeds, vseeds):
    args = fill_dim_defaults(build_parser().parse_args(["fit", *argv]))
    assert (args.method, args.dim, args.seeds, args.validate_seeds) == (method, dim, seeds, vseeds)


@pytest.mark.parametrize("argv, msg", [
    (["--method", "grid", "--fd-step", "0.1"], "newton option"),
    (["--method", "cma", "--max-step", "0.1"], "newton option"),
    (["--fd-step", "-0.1"], "fd-step"),
    (["--max-step", "nan"], "max-step"),
    (["--fd-step", "0.5"], "--fd-step must be in"),
    (["--max-step", "2"], "--max-step must be in"),
    (["--method", "grid", "--tau-start", "0.1"], "relaxed or score option"),
    (["--disorder", "-1"], "disorder"),
    (["--method", "score", "--disorder", "0.2"], "--disorder"),
    (["--method", "relaxed", "--dim", "2", "--fit", "dynamic"], "static friction only"),
    (["--fit", "mu_wall_dynamic"], "no walls"),
    (["--fit", "tau"], "cannot fit 'tau'"),
])
def test_newton_flags_are_checked_before_any_work(argv, msg, capsys):
    assert main(["fit", "--quiet", *argv]) == 2
    err = capsys.readouterr().err
    assert msg in err and len(err.strip().splitlines()) == 1


@pytest.mark.slow  # two small 3D fits through the command line: about 40 s (the default tier's 8-minute budget)
def test_cli_writes_the_one_cell_range_and_the_comparison_with_the_measured_mu(tmp_path, capsys):
    out = tmp_path / "o"
    assert main(["fit", "--small", "--quiet", "--iters", "1", "--validate-seeds", "4", "--fit", "static", "--out",
                 str(out)]) == 0
    text = capsys.readouterr().out
    assert "one-cell range" in text and "against the measured mu" in text
    # 155 x 30 mm is out of the small pile's reach (17.5 mm high): no mu gets within a cell, and it says so;
    # mu_floor does not move the small pile's crest at all, and the line beside it says that
    assert "mu_floor 0.430 vs 0.43 (+0.000, not identified: the crest does not move with it)" in text
    assert "mu_floor: no mu in the box keeps the crest within one cell" in text
    assert "NOT within one cell (3.5 mm) of the target" in text and "on the rice pipe" not in text
    # a target the small pile meets at the start: the crest moves by less than a cell over the box, so neither
    # coefficient is identified, and the line beside mu says so
    assert main(["fit", "--small", "--quiet", "--iters", "1", "--validate-seeds", "16", "--target-width-mm", "45.3",
                 "--target-height-mm", "12.5", "--fit", "static"]) == 0
    text = capsys.readouterr().out
    assert "mu_floor 0.430 vs 0.43 (+0.000, not identified: the crest does not move with it)" in text
    assert "mu_floor: 0.100 to 1.500, reaching the fit's bound: not identified by the crest" in text
    assert "within one cell (3.5 mm) of the target on both numbers" in text
    # the default: the dynamic coefficients, the static ones held and said so
    assert main(["fit", "--small", "--quiet", "--iters", "1", "--validate-seeds", "4", "--out", str(tmp_path / "d")]) == 0
    text = capsys.readouterr().out
    assert (tmp_path / "d" / "fit.png").stat().st_size > 10_000
    assert "dynamic friction: mu_grain_dynamic" in text and "held: mu_grain 0.9 (measured, Table 4)" in text
    d = json.loads((out / "fit.json").read_text())
    assert d["method"] == "newton" and d["dim"] == 3 and d["mu"]["disorder"] == 0.2
    assert set(d["uncertainty"]) >= {"mu_grain", "mu_floor", "jacobian", "tol_mm"}
    assert (out / "fit.png").stat().st_size > 10_000


class _LuckyFarSample:
    """A stand-in problem (no CA): a linear width in one coefficient, whose first members (the far mode's)
    are one cell closer to the target height at the start point than anywhere else, as a coarse sample can be."""

    names = ("mu_grain_dynamic",)
    bounds = (np.array([0.05]), np.array([0.9]))
    x0 = np.array([0.45])
    target = Target(150.0, 30.0)

    def evaluate(self, xs, seeds):
        w = np.array([[150.0 - 60.0 * (x[0] - 0.5)] * seeds for x in xs])
        h = np.full((len(xs), seeds), 30.0)
        for i, x in enumerate(xs):  # members beyond the far mode's are one cell high everywhere, those at x0 not
            at_x0 = np.array_equal(x, self.x0)
            h[i, :] += np.where(np.arange(seeds) < 4, 0.0 if at_x0 else 3.5, self.rest_at_x0 if at_x0 else 3.5)
        return {"width_all": w, "height_all": h, "width_mm": w.mean(1), "height_mm": h.mean(1),
                "width_sem": np.zeros(len(xs)), "height_sem": np.zeros(len(xs)),
                "edge_hit": np.array([float(self.edge_at_x0 and seeds > 4 and np.array_equal(x, self.x0)) for x in xs]),
                "members": len(xs) * seeds}

    edge_at_x0 = False  # on the near mode's members
    rest_at_x0 = 3.5  # the height offset of the members beyond the far mode's at x0

    def loss(self, width_mm, height_mm):
        from calibrate.loss import loss
        return loss(width_mm, height_mm, self.target)

    def text(self, x):
        return f"x={x}"

    def fitted(self, x):
        return {"mu_grain_dynamic": float(x[0])}


def test_a_near_iterate_worse_than_a_lucky_far_sample_returns_to_it_and_measures_it_again():
    from calibrate.fit.config import NewtonConfig
    from calibrate.fit.newton import NewtonSolver

    problem, solver = _LuckyFarSample(), NewtonSolver(NewtonConfig(iters=8, seeds=8))
    s, notes = solver.init(problem), []
    for k in range(8):
        s, step = solver.step(problem, s, k)
        notes.append(step.text)
        if solver.done(s):
            break
    # The far start (4 lucky members) beats every near iterate on those members; the search goes back to it
    # once, measures it on all 8 members (accepted there), and then stops on a near comparison instead of
    # halving towards it until the iteration cap.
    assert "back to it, measured on 8" in notes[1], notes[1]
    assert s.best.near and np.array_equal(s.best.x, problem.x0), s.best
    assert solver.done(s) and k < 7, notes


def test_a_far_best_that_reaches_the_edge_on_the_near_members_stops_the_search():
    from calibrate.fit.config import NewtonConfig
    from calibrate.fit.newton import NewtonSolver

    problem, solver = _LuckyFarSample(), NewtonSolver(NewtonConfig(iters=8, seeds=8))
    problem.edge_at_x0 = True
    s = solver.init(problem)
    for k in range(8):
        s, step = solver.step(problem, s, k)
        if solver.done(s):
            break
    assert k == 2 and "domain's edge" in s.stop, (k, s.stop)  # far start, near step, the start again: stop
    assert s.best.near and s.best.k == 1 and "iteration 2) had none, and is kept" in s.stop  # the edge-free one


def test_a_far_best_worse_than_the_first_near_iterate_on_the_near_members_gives_way_to_it():
    from calibrate.fit.config import NewtonConfig
    from calibrate.fit.newton import NewtonSolver

    problem, solver = _LuckyFarSample(), NewtonSolver(NewtonConfig(iters=8, seeds=8))
    problem.rest_at_x0 = 10.0  # x0 is lucky on the far members only: on all 8 the first near iterate beats it
    s, xs, notes = solver.init(problem), [], []
    for k in range(8):
        xs.append(s.x.copy())
        s, step = solver.step(problem, s, k)
        notes.append(step.text)
        if solver.done(s):
            break
    assert "back to it, measured on 8" in notes[1] and np.array_equal(xs[2], problem.x0), notes[:3]
    assert "worse on 8 members than iteration 2: back to it" in notes[2], notes[2]
    assert np.array_equal(xs[3], xs[1])  # the first near iterate, measured again and then stepped from
    assert s.best.near and not np.array_equal(s.best.x, problem.x0)
