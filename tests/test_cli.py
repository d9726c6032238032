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
])
def test_bad_input_one_line_no_traceback(argv):
    p = subprocess.run([sys.executable, "-m", "jaxca", "simulate", "--quiet", *argv],
                       capture_output=True, text=True, timeout=120)
    assert p.returncode == 2
    assert "Traceback" not in p.stderr
    assert len(p.stderr.strip().splitlines()) == 1 and "error" in p.stderr
