"""The gradient-free baseline fit, judged on the exact CA (small scene to keep CI fast)."""

import numpy as np
import pytest

from calibrate.cli import main
from calibrate.judge import crest_at, small_scene
from calibrate.fit import grid_fit
from calibrate.loss import loss
from calibrate.targets import Target
from jaxca import Friction

SMALL = small_scene()


def test_loss_is_zero_at_target_and_weighted():
    t = Target(100.0, 20.0, 1.0, 0.0)
    assert loss(100.0, 55.0, t) == 0.0
    assert loss(110.0, 20.0, t) == pytest.approx(0.01)


def test_crest_at_uses_common_random_numbers():
    a = crest_at(Friction(mu_floor=[0.3, 0.3]), seeds=4, scene=SMALL)
    assert a["width_mm"][0] == a["width_mm"][1] and a["members"] == 8


@pytest.mark.slow
def test_synthetic_recovery_within_one_cell():
    """Target made by the exact CA at mu* = (0.7, 0.35); the fit must land within a cell of it."""
    truth = crest_at(Friction(mu_grain=0.7, mu_floor=0.35), seeds=64, seed=7, scene=SMALL)
    target = Target(float(truth["width_mm"][0]), float(truth["height_mm"][0]))
    res = grid_fit(target, start={"mu_grain": 0.9, "mu_floor": 0.6}, points=5, rounds=4, seeds=16,
                   validate_seeds=64, scene=SMALL, progress=False)
    assert abs(res.exact["error_mm"]["width"]) <= 3.5
    assert abs(res.exact["error_mm"]["height"]) <= 3.5
    assert res.exact["seeds"] == 64 and res.simulator_calls == 5
    assert np.all(np.diff(res.loss_history) <= 0)  # the best loss never gets worse


@pytest.mark.parametrize("argv,msg", [
    (["--fit", "mu_cat"], "cannot fit"),
    (["--fit", "mu_wall"], "no effect"),
    (["--target-width-mm", "-5"], "width_mm"),
    (["--target-height-mm", "nan"], "height_mm"),
    (["--seeds", "0"], "seeds"),
    (["--method", "grid", "--points", "1"], "points must be"),
    (["--method", "score", "--resume"], "--resume needs --out"),
    (["--method", "score", "--lr", "-1"], "lr"),
    (["--method", "score", "--tau-start", "0"], "tau"),
    (["--method", "relaxed", "--tau-end", "nan"], "tau-end must be"),
    (["--method", "score", "--seeds", "1"], "seeds"),
    (["--method", "grid", "--resume", "--out", "/tmp/x"], "--resume applies"),
    (["--method", "relaxed", "--tau-start", "-1"], "tau"),
    (["--method", "cma", "--popsize", "0"], "popsize must be"),
    (["--method", "relaxed", "--steps", "0"], "steps must be"),
    (["--start-mu-floor", "-0.1"], "mu_floor"),
    (["--dim", "3", "--method", "relaxed"], "2D only"),
])
def test_cli_bad_input(argv, msg, capsys):
    assert main(["fit", "--quiet", *argv]) == 2
    err = capsys.readouterr().err
    assert msg in err and len(err.strip().splitlines()) == 1


@pytest.mark.slow
def test_score_fit_moves_towards_the_target_and_resumes(tmp_path):
    """Two Adam steps on the score gradient, then a resumed third; the fit is checked on the exact CA."""
    from calibrate.fit import score_fit

    target = Target(150.0, 30.0, 1.0, 0.0)  # the small pile is far narrower: mu_floor must fall
    ck = tmp_path / "ck.npz"
    kw = dict(names=("mu_floor",), seeds=8, steps=60, validate_seeds=16, scene=SMALL, checkpoint=str(ck),
              progress=False, lr=0.5, tau=(0.05, 0.05))
    with pytest.raises(ValueError, match="tau schedule"):
        score_fit(target, iters=2, **dict(kw, tau=(0.05, 0.01)))
        score_fit(target, iters=3, resume=True, **dict(kw, tau=(0.05, 0.01)))
    a = score_fit(target, iters=2, **kw)
    assert ck.exists() and len(a.loss_history) == 2
    assert a.mu["mu_floor"] < 0.43  # moved the right way from the measured value
    b = score_fit(target, iters=3, resume=True, **kw)
    assert len(b.loss_history) == 3 and b.loss_history[:2] == a.loss_history
    with pytest.raises(ValueError, match="differs in scene"):  # never resumed on another scene (here 3D)
        score_fit(target, iters=3, resume=True, **dict(kw, scene=small_scene(3)))
    assert np.isfinite(b.exact["width_mm"]["mean"]) and b.exact["seeds"] == 16


@pytest.mark.slow  # a relaxed fit run three times: about 22 s (the default tier's budget)
def test_relaxed_fit_improves_the_exact_loss_and_resume_equals_an_uninterrupted_run(tmp_path):
    """Relaxed Jacobian, exact residual: the exact loss falls; 4 iterations + a resume to 5 = 5 in one go."""
    from calibrate.fit import relaxed_fit, score_fit

    target = Target(150.0, 30.0, 1.0, 0.0)
    ck = tmp_path / "ck.npz"
    kw = dict(names=("mu_floor",), check_seeds=8, steps=60, validate_seeds=16, scene=SMALL, progress=False, lr=0.3)
    a = relaxed_fit(target, iters=4, checkpoint=str(ck), **kw)  # the exact crest is flat at first, then widens
    assert ck.exists() and len(a.loss_history) == 4 and len(a.checks) == 4
    assert a.mu["mu_floor"] < 0.43 and a.checks[-1]["loss"] < a.checks[0]["loss"]
    b = relaxed_fit(target, iters=5, resume=True, checkpoint=str(ck), **kw)
    c = relaxed_fit(target, iters=5, **kw)
    assert b.loss_history == c.loss_history and b.trajectory == c.trajectory and b.mu == c.mu
    assert len(b.checks) == 5 and b.exact == c.exact
    with pytest.raises(ValueError, match="already has 5 iterations"):
        relaxed_fit(target, iters=3, resume=True, checkpoint=str(ck), **kw)
    with pytest.raises(ValueError, match="different fit"):
        relaxed_fit(target, iters=6, resume=True, checkpoint=str(ck), **dict(kw, lr=0.1))
    with pytest.raises(ValueError, match="different fit"):
        score_fit(target, iters=6, resume=True, names=("mu_floor",), seeds=4, steps=60, validate_seeds=16,
                  scene=SMALL, checkpoint=str(ck), progress=False)
    ck.write_bytes(b"not a checkpoint")
    with pytest.raises(ValueError, match="unreadable"):
        relaxed_fit(target, iters=6, resume=True, checkpoint=str(ck), **kw)
    with pytest.raises(ValueError, match="outside the fit's bounds"):
        relaxed_fit(target, start={"mu_floor": 5.0}, iters=1, **kw)


@pytest.mark.slow  # 26 s (the default tier's budget)
def test_cma_baseline_explores_and_beats_its_start():
    from calibrate.fit import cma_fit
    from calibrate.loss import loss

    target = Target(150.0, 30.0, 1.0, 0.0)  # far wider than the small pile at the measured mu
    r = cma_fit(target, names=("mu_floor",), iters=3, popsize=4, seeds=8, validate_seeds=16, scene=SMALL,
                progress=False)
    start = crest_at(Friction(), seeds=8, scene=SMALL)
    assert r.loss_history[-1] < loss(start["width_mm"][0], start["height_mm"][0], target)
    assert r.mu["mu_floor"] < 0.43 and r.simulator_calls == 4 and r.exact["seeds"] == 16


@pytest.mark.slow
def test_fit_cli_writes_json_and_plot(tmp_path):
    import json

    out = tmp_path / "o"
    assert main(["fit", "--quiet", "--dim", "2", "--method", "relaxed", "--iters", "1", "--seeds", "4",
                 "--validate-seeds", "8",
                 "--steps", "60", "--out", str(out), "--json"]) == 0
    d = json.loads((out / "fit.json").read_text())
    for key in ("mu", "exact", "loss_history", "iterations", "wall_s", "method"):
        assert key in d
    assert set(d["exact"]["width_mm"]) == {"mean", "sem"} and (out / "fit.png").stat().st_size > 10_000


@pytest.mark.slow
def test_fit_cli_dim3_has_the_2d_json_and_validates_on_the_exact_3d_ca(tmp_path):
    import json

    out2, out3 = tmp_path / "d2", tmp_path / "d3"
    common = ["fit", "--quiet", "--small", "--method", "grid", "--points", "2", "--iters", "1", "--seeds", "2",
              "--json"]
    assert main(common + ["--dim", "2", "--validate-seeds", "4", "--out", str(out2)]) == 0
    assert main(common + ["--dim", "3", "--validate-seeds", "4", "--out", str(out3)]) == 0
    d2, d3 = (json.loads((o / "fit.json").read_text()) for o in (out2, out3))
    assert set(d2) == set(d3)  # the same JSON in 2D and 3D
    assert d3["dim"] == 3 and len(d3["scene"]["shape"]) == 3 and d2["dim"] == 2
    assert d3["exact"]["seeds"] == 4 and d3["exact"]["settled_fraction"] == 1.0
    assert 0 < d3["exact"]["width_mm"]["mean"] < 21 * 3.5 and d3["exact"]["height_mm"]["mean"] <= 5 * 3.5
    assert (out3 / "fit.png").stat().st_size > 10_000


@pytest.mark.slow
def test_fit_cli_dim3_score_fits_with_the_stochastic_3d_rule(tmp_path):
    """Two Adam steps of the 3D score fit from mu_grain 0.5, where the small 3D pile (51 mm) is narrower than the
    60 mm target and the crest is steep in mu_grain (tests/test_score.py), so mu_grain falls."""
    import json

    out = tmp_path / "s3"
    assert main(["fit", "--quiet", "--small", "--dim", "3", "--method", "score", "--fit", "mu_grain",
                 "--start-mu-grain", "0.5", "--iters", "2", "--seeds", "32", "--steps", "40", "--lr", "0.5",
                 "--target-width-mm", "60", "--height-weight", "0", "--validate-seeds", "4", "--out", str(out),
                 "--json"]) == 0
    d = json.loads((out / "fit.json").read_text())
    assert d["method"] == "score" and d["dim"] == 3 and len(d["loss_history"]) == 2
    # mu_grain 0.5 -> 0.373 -> 0.288 when written; with 8 seeds the first estimate had the wrong sign, hence 32.
    assert d["mu"]["mu_grain"] < 0.5 and d["mu"]["mu_floor"] == 0.43
    assert d["exact"]["seeds"] == 4 and np.isfinite(d["exact"]["width_mm"]["mean"])


@pytest.mark.parametrize("argv, method, seeds", [
    ([], "newton", 8), (["--dim", "2"], "newton", 16), (["--dim", "2", "--method", "relaxed"], "relaxed", 32),
    (["--dim", "3", "--method", "grid"], "grid", 2), (["--dim", "3", "--method", "cma"], "cma", 2),
    (["--dim", "3", "--method", "score"], "score", 8), (["--dim", "3", "--method", "score", "--seeds", "5"], "score", 5),
])
def test_fit_defaults_depend_on_dim_and_method(argv, method, seeds):
    from calibrate.cli import build_parser, fill_dim_defaults

    args = fill_dim_defaults(build_parser().parse_args(["fit", *argv]))
    assert (args.method, args.seeds) == (method, seeds)
