import json
import subprocess
import sys

import pytest

from jaxca.cli import main

KEYS = {"scene", "rule", "seeds", "width_mm", "height_mm", "settled", "steps", "mass_conserved", "wall_s"}


def run_json(capsys, *argv):
    assert main(["simulate", "--json", "--quiet", *argv]) == 0
    return json.loads(capsys.readouterr().out)


def test_simulate_json(capsys):
    # A block at least 2 h - 1 wide keeps its centre column (Moore): height = h exactly.
    out = run_json(capsys, "--seeds", "8", "--width-cells", "11", "--height-cells", "6")
    assert KEYS <= set(out)
    for k in ("width_mm", "height_mm"):
        assert set(out[k]) >= {"mean", "std", "sem"}
    assert out["settled"] is True and out["mass_conserved"] is True and out["seeds"] == 8
    assert out["height_mm"]["mean"] == 6 * 3.5


def test_simulate_hourglass_neumann_reports_not_settled(capsys):
    out = run_json(capsys, "--scene", "hourglass", "--rule", "neumann", "--seeds", "2", "--max-steps", "50")
    assert out["settled"] is False and out["steps"] == 50 and "relief_cells" in out


def test_plot_written(tmp_path, capsys):
    path = tmp_path / "pile.png"
    out = run_json(capsys, "--seeds", "4", "--width-cells", "9", "--height-cells", "6", "--plot", str(path))
    assert path.stat().st_size > 1000 and out["plot"] == str(path)


def test_progress_on_stderr(capsys):
    assert main(["simulate", "--seeds", "2", "--width-cells", "9", "--height-cells", "6"]) == 0
    cap = capsys.readouterr()
    assert "step" in cap.err and "crest width" in cap.out


@pytest.mark.parametrize("argv", [
    ["--seeds", "-3"],
    ["--seeds", "0"],
    ["--scene", "volcano"],
    ["--rule", "hex"],
    ["--width-cells", "30", "--domain-width-cells", "20"],
    ["--lift-speed", "nan"],
    ["--lift-speed", "-1"],
    ["--seed", "4294967296"],
    ["--seed", "99999999999999999999999"],
    ["--plot", "/nonexistent/folder/x.png"],
    ["--scene", "hourglass", "--width-cells", "30"],
    ["--rule", "friction", "--scene", "tilt", "--lift-speed", "1"],
    ["--rule", "friction", "--mu-floor", "1e39"],
])
@pytest.mark.filterwarnings("error")  # a warning would be one more line on a real command line's stderr
def test_bad_input_one_line_no_traceback(argv, capfd):
    assert _exit_code(["simulate", "--quiet", *argv]) == 2
    err = capfd.readouterr().err
    assert "Traceback" not in err
    assert len(err.strip().splitlines()) == 1 and "error" in err


def _exit_code(argv):
    """``main(argv)``'s exit status, in this process (argparse's refusals exit with 2)."""
    try:
        return main(argv)
    except SystemExit as e:
        return e.code


@pytest.mark.parametrize("argv", [["simulate", "--seeds", "0"], ["simulate", "--lift-speed", "nan"],
                                  ["sweep", "--param", "mu_floor=-1:2:3"]])
def test_bad_input_through_the_entry_point(argv):
    """The tests above call main in this process; these run ``python -m jaxca`` itself (an option's refusal by
    argparse, and two refused values)."""
    p = subprocess.run([sys.executable, "-m", "jaxca", *argv, "--quiet"], capture_output=True, text=True, timeout=120)
    assert p.returncode == 2 and "Traceback" not in p.stderr
    assert len(p.stderr.strip().splitlines()) == 1 and "error" in p.stderr


@pytest.mark.slow  # 23 s (the default tier's budget)
def test_friction_and_tilt_cli(capsys):
    out = run_json(capsys, "--rule", "friction", "--seeds", "2", "--width-cells", "9", "--height-cells", "6",
                   "--mu-grain", "0.9", "--mu-floor", "0.43")
    assert out["rule"] == "friction" and out["mass_conserved"] and out["params"]["mu_floor"] == pytest.approx(0.43)
    out = run_json(capsys, "--rule", "friction", "--scene", "tilt", "--mu-floor", "0.6")
    assert abs(out["onset_deg"] - out["atan_mu_deg"]) <= out["resolution_deg"] + 1e-4


def test_sweep_cli(capsys, tmp_path):
    assert main(["sweep", "--param", "mu_floor=0.3:0.9:2", "--seeds", "2", "--width-cells", "9",
                 "--height-cells", "6", "--json", "--quiet", "--plot", str(tmp_path / "s.png")]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["sweeps"][0]["values"] == pytest.approx([0.3, 0.9]) and (tmp_path / "s.png").exists()


@pytest.mark.parametrize("argv", [
    ["simulate", "--rule", "friction", "--mu-floor", "-1"],
    ["simulate", "--rule", "friction", "--mu-grain", "nan"],
    ["simulate", "--rule", "friction", "--mu-wall", "inf"],
    ["simulate", "--rule", "moore", "--scene", "tilt"],
    ["sweep", "--param", "mu_floor=1:2"],
    ["sweep", "--param", "mu_floor=-1:2:3"],
    ["sweep", "--param", "mu_wall=0.1:1:3"],
])
@pytest.mark.filterwarnings("error")
def test_bad_friction_input_one_line(argv, capfd):
    assert _exit_code([*argv, "--quiet"]) == 2
    err = capfd.readouterr().err
    assert "Traceback" not in err and len(err.strip().splitlines()) == 1


def test_simulate_packed_backend(capsys):
    out = run_json(capsys, "--seeds", "64", "--width-cells", "11", "--height-cells", "6", "--backend", "packed")
    assert out["backend"] == "packed" and out["settled"] and out["mass_conserved"]
    assert out["height_mm"]["mean"] == 6 * 3.5
    assert main(["simulate", "--quiet", "--rule", "friction", "--backend", "packed"]) == 2
    assert "gravity rules only" in capsys.readouterr().err


def test_animation_written_and_ends_where_member_0_ends(tmp_path, capsys):
    from PIL import Image

    path = tmp_path / "run.gif"
    out = run_json(capsys, "--seeds", "2", "--width-cells", "9", "--height-cells", "6", "--animate", str(path))
    assert out["animation"]["path"] == str(path) and out["animation"]["frames"] >= 3
    with Image.open(path) as im:
        assert im.n_frames == out["animation"]["frames"]


@pytest.mark.slow  # 19 s (the default tier's budget)
def test_trajectory_is_member_0_of_the_ensemble():
    import numpy as np

    from jaxca import FRICTION, Friction, scenes, simulate
    from jaxca.engine import trajectory

    sc = scenes.cylinder(9, 6, margin=10)
    frames = trajectory(sc, FRICTION, seed=3, member=1, params={"friction": Friction(mu_floor=0.3)})
    res = simulate(sc, FRICTION, seeds=2, seed=3, params={"friction": Friction(mu_floor=0.3)})
    assert np.array_equal(frames[-1], res.occ[1]) and np.array_equal(frames[0], sc.init)
    assert all(f.sum() == sc.n_grains for f in frames)


@pytest.mark.slow  # 20 s (the default tier's budget)
def test_simulate_friction_on_the_3d_pipe(capsys):
    out = run_json(capsys, "--scene", "cylinder3d", "--rule", "friction", "--seeds", "1", "--max-steps", "3")
    assert out["rule"] == "friction3d" and out["shape_cells"] == [14, 55, 55] and out["mass_conserved"]
    assert out["params"]["mu_grain"] == pytest.approx(0.9)
