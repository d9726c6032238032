import pytest

from calibrate import EXPERIMENT, Target, relative_errors


def test_experiment_target():
    assert (EXPERIMENT.width_mm, EXPERIMENT.height_mm) == (155.0, 30.0)
    e = relative_errors(164.5, 38.5)
    assert e["width"] == pytest.approx(9.5 / 155) and e["height"] == pytest.approx(8.5 / 30)


@pytest.mark.parametrize("kw", [{"width_mm": -1}, {"height_mm": float("nan")}, {"width_weight": -0.5}])
def test_bad_target(kw):
    with pytest.raises(ValueError):
        Target(**kw)
