"""The gradient-free baseline fit, judged on the exact CA (small scene to keep CI fast)."""

import numpy as np
import pytest

from calibrate.cli import main
from calibrate.exact import crest_at
from calibrate.fit import grid_fit, loss
from calibrate.targets import Target
from jaxca import scenes

SMALL = scenes.cylinder(11, 8, margin=24)


def test_loss_is_zero_at_target_and_weighted():
    t = Target(100.0, 20.0, 1.0, 0.0)
    assert loss(100.0, 55.0, t) == 0.0
    assert loss(110.0, 20.0, t) == pytest.approx(0.01)


def test_crest_at_uses_common_random_numbers():
    a = crest_at([{"mu_floor": 0.3}, {"mu_floor": 0.3}], seeds=4, scene=SMALL)
    assert a["width_mm"][0] == a["width_mm"][1] and a["members"] == 8


def test_synthetic_recovery_within_one_cell():
    """Target made by the exact CA at mu* = (0.7, 0.35); the fit must land within a cell of it."""
    truth = crest_at([{"mu_grain": 0.7, "mu_floor": 0.35}], seeds=64, seed=7, scene=SMALL)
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
    (["--points", "1"], "points"),
    (["--method", "score", "--resume"], "--resume needs --out"),
    (["--method", "score", "--lr", "-1"], "lr"),
    (["--method", "score", "--tau-start", "0"], "tau"),
    (["--method", "score", "--seeds", "1"], "seeds"),
])
def test_cli_bad_input(argv, msg, capsys):
    assert main(["fit", "--quiet", *argv]) == 2
    err = capsys.readouterr().err
    assert msg in err and len(err.strip().splitlines()) == 1


def test_score_fit_moves_towards_the_target_and_resumes(tmp_path):
    """Two Adam steps on the score gradient, then a resumed third; the fit is checked on the exact CA."""
    from calibrate.fit import score_fit

    target = Target(150.0, 30.0, 1.0, 0.0)  # the small pile is far narrower: mu_floor must fall
    ck = tmp_path / "ck.npz"
    kw = dict(names=("mu_floor",), seeds=8, steps=60, validate_seeds=16, scene=SMALL, checkpoint=str(ck),
              progress=False, lr=0.5)
    a = score_fit(target, iters=2, **kw)
    assert ck.exists() and len(a.loss_history) == 2
    assert a.mu["mu_floor"] < 0.43  # moved the right way from the measured value
    b = score_fit(target, iters=3, resume=True, **kw)
    assert len(b.loss_history) == 3 and b.loss_history[:2] == a.loss_history
    assert np.isfinite(b.exact["width_mm"]["mean"]) and b.exact["seeds"] == 16
