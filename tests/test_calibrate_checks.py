"""The gradient check and the loss landscape (tiny sizes: the harness must run and be self-consistent)."""
import contextlib

import numpy as np
import pytest

from calibrate import landscape
from calibrate.judge import small_scene
from calibrate.estimators.gradcheck import gradient_check, plot_check, table
from calibrate.targets import Target

SMALL = small_scene()


@pytest.mark.slow
def test_gradient_check_rows_and_the_sign_where_the_fd_is_clearly_non_zero(tmp_path):
    """On the small scene at (0.9, 0.2), sigma 0.2: dW/dmu_floor is clearly negative (the run-out flank);
    every 2D estimator of the disordered CA must get its sign."""
    pt = {"mu_grain": 0.9, "mu_floor": 0.2}
    r = gradient_check(2, [pt], batch=16, max_seeds=32, scene=SMALL, only=["fd_small", "twin", "pathwise", "quenched_score"],
                       target=Target(150.0, 30.0), progress=False)
    assert len(r["rows"]) == 4 and {(x["coefficient"], x["quantity"]) for x in r["rows"]} == {
        (n, q) for n in ("mu_grain", "mu_floor") for q in ("width", "height")}
    for row in r["rows"]:
        assert np.isfinite(row["fd"]) and row["sem"] >= 0 and row["seeds"] in (16, 32)
        assert row["scored"] == (abs(row["fd"]) >= 3 * row["sem"])
        for k in ("fd_small", "twin", "pathwise", "quenched_score"):  # the quenched score: too noisy for the sign below
            assert np.isfinite(row[k]["value"]) and row[k]["bias"] == pytest.approx(row[k]["value"] - row["fd"])
            assert (row[k]["sign_ok"] is None) == (not row["scored"])
    flank = next(x for x in r["rows"] if x["coefficient"] == "mu_floor" and x["quantity"] == "width")
    assert flank["scored"] and flank["fd"] < 0
    for k in ("fd_small", "twin", "pathwise"):
        assert flank[k]["sign_ok"], (k, flank[k], flank["fd"])
    assert table(r).count("WRONG") == sum(1 for x in r["rows"] for k in r["summary"] if x[k]["sign_ok"] is False)
    # The stored reference is reused when nothing changed (no exact runs: a second call takes no reference time).
    again = gradient_check(2, [pt], batch=16, max_seeds=32, scene=SMALL, only=["fd_small"], reuse=r, progress=False)
    assert again["wall_s"]["reference"] == r["wall_s"]["reference"]
    assert [x["fd"] for x in again["rows"]] == [x["fd"] for x in r["rows"]]
    plot_check(r, str(tmp_path / "g.png"))
    assert (tmp_path / "g.png").stat().st_size > 0


def test_gradient_check_refuses_bad_settings():
    for kw, word in (({"sigma": 0.0}, "sigma"), ({"batch": 1}, "batch"), ({"only": ["nope"]}, "estimator")):
        with pytest.raises(ValueError, match=word):
            gradient_check(2, [{"mu_grain": 0.9, "mu_floor": 0.2}], scene=SMALL, progress=False,
                           **{"batch": 4, "max_seeds": 4, **kw})


@pytest.mark.slow  # 15 s (the default tier's budget)
def test_landscape_grid_and_plateau():
    g = landscape.crest_grid(points=3, seeds=2, scene=SMALL)
    assert np.asarray(g["width_mm"]).shape == (3, 3)
    t = Target(float(g["width_mm"][1][1]), float(g["height_mm"][1][1]))
    gl = landscape.with_loss(g, t)
    assert np.min(gl["loss"]) == 0.0 and 0 < landscape.plateau_fraction(gl) <= 1
    # A wider crest for the lowest floor friction at every mu_grain.
    w = np.asarray(g["width_mm"])
    assert np.all(w[:, 0] >= w[:, -1])


@pytest.mark.parametrize("argv, word", [
    (["--disorder", "0"], "disorder"), (["--disorder", "nan"], "disorder"), (["--h", "0.5"], "h must be"),
    (["--batch", "1"], "batch"), (["--reuse", "/no/such/file.json"], "reuse"), (["--dim", "4"], "dim"),
    (["--only", "nope", "--max-seeds", "2", "--batch", "2"], "--only"), (["--only", ","], "--only"),
])
def test_gradcheck_cli_bad_input_is_one_line_and_costs_no_work(argv, word, capsys, tmp_path):
    from calibrate.cli import main

    out = tmp_path / "never"
    with pytest.raises(SystemExit) if word == "dim" else contextlib.nullcontext():
        code = main(["gradcheck", "--quiet", "--out", str(out), *argv])
        assert code == 2
    err = capsys.readouterr().err.strip()
    assert word in err and len(err.splitlines()) == 1
    assert not out.exists()  # refused before anything was written


def test_report_refuses_a_gradcheck_folder_without_results(capsys, tmp_path):
    from calibrate.cli import main

    (tmp_path / "gradcheck_2d.json").write_text("[1, 2]")
    for folder in (tmp_path / "empty", tmp_path):
        folder.mkdir(exist_ok=True)
        assert main(["report", "--quiet", "--out", str(tmp_path / "rep"), "--gradcheck", str(folder)]) == 2
        err = capsys.readouterr().err.strip()
        assert "gradcheck" in err and len(err.splitlines()) == 1
    assert not (tmp_path / "rep").exists()


def test_report_reuse_keeps_the_measurements_and_reads_the_3d_fits_again(capsys, tmp_path):
    """--reuse: the measured sections of a report.json are kept bit for bit; the 3D fit comes from its fit.json."""
    import json
    import os
    import shutil

    from calibrate.cli import main

    root = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "docs")
    old = os.path.join(root, "report", "report.json")
    fits = tmp_path / "fits"
    shutil.copytree(os.path.join(root, "calibration", "real3d_newton"), fits / "real3d_newton")
    out = tmp_path / "rep"
    assert main(["report", "--quiet", "--reuse", old, "--fits", str(fits), "--out", str(out)]) == 0
    rep, prev = json.loads((out / "report.json").read_text()), json.load(open(old))
    for key in ("exact", "relaxed", "score", "stability", "machine", "wall_s"):
        assert rep[key] == prev[key]
    fit = json.loads((fits / "real3d_newton" / "fit.json").read_text())
    c = rep["calibration3d"]["newton"]
    assert c["exact"] == fit["exact"] and c["members_to_one_cell"] == fit["members_to_one_cell"]
    assert "skipped" in rep["calibration3d"]["cma"] and all("skipped" in v for v in rep["calibration"].values())
    assert "reused from" in (out / "report.md").read_text() and (out / "error_vs_runtime.png").stat().st_size > 20_000
    capsys.readouterr()
    for argv, word in ((["--reuse", str(tmp_path / "nope.json")], "--reuse"),
                       (["--reuse", str(out / "report.md")], "--reuse"),
                       (["--reuse", old, "--quick"], "--quick")):
        assert main(["report", "--quiet", "--out", str(tmp_path / "rep2"), *argv]) == 2
        err = capsys.readouterr().err.strip()
        assert word in err and len(err.splitlines()) == 1
    assert not (tmp_path / "rep2").exists()
