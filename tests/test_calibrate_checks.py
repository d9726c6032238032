"""The gradient check and the loss landscape (tiny sizes: the harness must run and be self-consistent)."""
import numpy as np
import pytest

from calibrate import landscape
from calibrate.judge import small_scene
from calibrate.estimators.gradcheck import gradient_check, table
from calibrate.targets import Target

SMALL = small_scene()


@pytest.mark.slow
def test_gradient_check_rows_and_signs():
    r = gradient_check(({"mu_grain": 0.9, "mu_floor": 0.2},), seeds=8, batches=2, steps=40, scene=SMALL,
                       target=Target(150.0, 30.0), progress=False)
    assert len(r["rows"]) == 2 and {row["coefficient"] for row in r["rows"]} == {"mu_grain", "mu_floor"}
    for row in r["rows"]:
        for k in ("fd", "fd_sem", "relaxed", "relaxed_exact_residual", "score", "score_sem"):
            assert np.isfinite(row[k])
        assert row["relaxed_bias"] == pytest.approx(row["relaxed"] - row["fd"])
        if row["relaxed_sign_ok"] is not None:  # only where the FD is clearly non-zero
            assert abs(row["fd"]) > 2 * row["fd_sem"]
    assert table(r).count("\n") == 3
    with pytest.raises(ValueError, match="batches"):
        gradient_check(seeds=2, batches=2, scene=SMALL, progress=False)


def test_landscape_grid_and_plateau():
    g = landscape.crest_grid(points=3, seeds=2, scene=SMALL)
    assert np.asarray(g["width_mm"]).shape == (3, 3)
    t = Target(float(g["width_mm"][1][1]), float(g["height_mm"][1][1]))
    gl = landscape.with_loss(g, t)
    assert np.min(gl["loss"]) == 0.0 and 0 < landscape.plateau_fraction(gl) <= 1
    # A wider crest for the lowest floor friction at every mu_grain.
    w = np.asarray(g["width_mm"])
    assert np.all(w[:, 0] >= w[:, -1])
