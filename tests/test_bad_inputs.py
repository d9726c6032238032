"""Bad input never costs work or gives a wrong answer (docs/reliability.md).

Every case runs the real command or API call and asserts:
* the exit status (2 at the command line) or a ``ValueError`` at the API;
* a message of one line that names the problem;
* that the refusal came before the work: it returns within seconds and
  allocated little (``tracemalloc`` sees NumPy's buffers; nothing here
  reaches the JAX runtime);
* that files already there are untouched.
"""
from __future__ import annotations

import os
import time
import tracemalloc

import numpy as np
import optax
import pytest

from calibrate.cli import build_parser as cal_parser, main as cal_main
from calibrate.fit import relaxed_fit
from calibrate.fit import TraceRow
from calibrate.fit.checkpoint import load_checkpoint, save_checkpoint
from jaxca import scenes
from jaxca.cli import main as ca_main
from jaxca.engine import ensemble_keys, simulate
from jaxca.engine.memory import check_fits, estimate_bytes, members_per_chunk
from jaxca.rules import FRICTION, FRICTION3D, MOORE

MAX_S = 30.0  # a refusal is immediate; this only catches one that starts the work (minutes)
MAX_BYTES = 64 * 2**20  # a refusal allocates almost nothing; the runs refused here would take gigabytes


def _guarded(call):
    """Run ``call()``; return (result, seconds, peak bytes traced by tracemalloc during it)."""
    tracemalloc.start()
    t = time.perf_counter()
    try:
        out = call()
    finally:
        peak = tracemalloc.get_traced_memory()[1]
        tracemalloc.stop()
    return out, time.perf_counter() - t, peak


def _one_line(text):
    lines = [ln for ln in text.strip().splitlines() if ln.strip()]
    assert len(lines) == 1, text
    assert "Traceback" not in text
    return lines[0]


@pytest.fixture
def existing(tmp_path):
    """A folder holding files a refused command must leave alone: returns (folder, snapshot function)."""
    d = tmp_path / "kept"
    d.mkdir()
    for name in ("fit.json", "fit.png", "report.json"):
        (d / name).write_text(f"earlier {name}")

    def snapshot():
        return {p.name: (p.read_text(), p.stat().st_mtime_ns) for p in d.iterdir()}

    return d, snapshot


# (id, program, argv, a phrase of the message); {kept} is a folder of existing files, {tmp} a scratch folder
CLI_CASES = [
    # 1. memory: refused from the shapes, before anything is allocated
    ("seeds-huge", "jaxca", ["simulate", "--rule", "friction", "--seeds", "4000000000"], "needs about"),
    ("width-huge", "jaxca", ["simulate", "--width-cells", "1000000000"], "needs about"),
    ("height-huge", "jaxca", ["simulate", "--height-cells", "30000000"], "needs about"),
    ("domain-huge", "jaxca", ["simulate", "--domain-width-cells", "10000000000"], "needs about"),
    ("sweep-huge", "jaxca", ["sweep", "--param", "mu_floor=1:0.1:1000000000"], "needs about"),
    ("landscape-huge", "calibrate", ["landscape", "--points", "100000"], "needs about"),
    ("fit-seeds-huge", "calibrate", ["fit", "--seeds", "100000000000"], "needs about"),
    ("fit-validate-huge", "calibrate", ["fit", "--validate-seeds", "100000000000"], "needs about"),
    # 2. outputs checked before the work
    ("landscape-out", "calibrate", ["landscape", "--out", "{kept}/fit.json"], "not a folder"),
    ("gradcheck-out", "calibrate", ["gradcheck", "--out", "/proc/no/such"], "cannot write"),
    ("report-out", "calibrate", ["report", "--quick", "--out", "{kept}/report.json"], "not a folder"),
    ("bench-out", "jaxca", ["bench", "--quick", "--out", "{kept}/fit.png"], "not a folder"),
    ("main-job-bench-out", "calibrate", ["bench", "--quick", "--out", "{kept}/fit.png"], "not a folder"),
    ("plot-ext", "jaxca", ["simulate", "--plot", "{tmp}/pile.jpg"], "must end in .png"),
    ("plot-dir", "jaxca", ["simulate", "--plot", "{tmp}"], "must end in .png"),
    ("plot-folder", "jaxca", ["simulate", "--plot", "{kept}/fit.png/pile.png"], "is not a folder"),
    ("plot-no-folder", "jaxca", ["simulate", "--plot", "{tmp}/none/pile.png"], "does not exist"),
    ("animate-ext", "jaxca", ["simulate", "--animate", "{tmp}/run.png"], "must end in .gif"),
    ("sweep-plot", "jaxca", ["sweep", "--plot", "/proc/sweep.png"], "cannot write"),
    ("fit-out", "calibrate", ["fit", "--out", "{kept}/fit.json"], "not a folder"),
    # 5. a folder holding another fit
    ("fit-reuse", "calibrate", ["fit", "--out", "{kept}"], "already holds a fit"),
    ("fit-force-bad", "calibrate", ["fit", "--out", "{kept}", "--force", "--fit", "mu_cat"], "cannot fit"),
    ("fit-force-no-out", "calibrate", ["fit", "--force"], "without --out"),
    ("friction3d-mu-ok-but-plot", "jaxca", ["simulate", "--scene", "cylinder3d", "--rule", "friction3d",
                                            "--mu-grain", "0.8", "--plot", "{tmp}/x.jpg"], "must end in .png"),
    ("fit-force-resume", "calibrate", ["fit", "--method", "relaxed", "--dim", "2", "--out", "{kept}", "--force",
                                       "--resume"], "give one"),
    # 6. flags that would do nothing
    ("mu-under-moore", "jaxca", ["simulate", "--rule", "moore", "--mu-grain", "nan"], "friction-rule option"),
    ("disorder-under-moore", "jaxca", ["simulate", "--rule", "moore", "--disorder", "0.2"], "friction-rule option"),
    ("mu-wall-no-walls", "jaxca", ["simulate", "--rule", "friction", "--mu-wall", "0.3"], "no walls"),
    ("tilt-seeds", "jaxca", ["simulate", "--scene", "tilt", "--rule", "friction", "--seeds", "4"], "tilt scene"),
    ("tilt-max-steps", "jaxca", ["simulate", "--scene", "tilt", "--rule", "friction", "--max-steps", "5"],
     "tilt scene"),
    ("grid-lr", "calibrate", ["fit", "--method", "grid", "--lr", "9"], "--lr is a relaxed or score option"),
    ("grid-tau", "calibrate", ["fit", "--method", "grid", "--tau-start", "5"], "--tau-start is a relaxed"),
    ("grid-popsize", "calibrate", ["fit", "--method", "grid", "--popsize", "3"], "--popsize is a cma option"),
    ("newton-points", "calibrate", ["fit", "--points", "3"], "--points is a grid option"),
    ("cma-residual", "calibrate", ["fit", "--method", "cma", "--residual", "relaxed"], "--residual is a relaxed"),
    ("newton-steps", "calibrate", ["fit", "--steps", "10"], "--steps is a relaxed or score option"),
    # 7. the same seed check everywhere
    ("landscape-seed", "calibrate", ["landscape", "--seed", "-1"], "[0, 2**32)"),
    ("gradcheck-seed", "calibrate", ["gradcheck", "--seed", "-1"], "[0, 2**32)"),
    ("fit-seed", "calibrate", ["fit", "--seed", "-1"], "[0, 2**32)"),
    ("simulate-seed", "jaxca", ["simulate", "--seed", "-1"], "[0, 2**32)"),
    # 8. short messages
    ("truth-nan", "calibrate", ["landscape", "--truth", "nan,0.3"], "must be finite"),
    ("reuse-missing", "calibrate", ["report", "--reuse", "{tmp}/none.json"], "no such file"),
]


@pytest.mark.parametrize("case", CLI_CASES, ids=[c[0] for c in CLI_CASES])
def test_cli_refuses_before_any_work(case, existing, tmp_path, capsys):
    _, prog, argv, phrase = case
    kept, snapshot = existing
    before = snapshot()
    argv = [a.format(kept=kept, tmp=tmp_path) for a in argv]
    main = ca_main if prog == "jaxca" else cal_main

    def call():
        try:
            return main(argv)
        except SystemExit as e:  # argparse's own refusals (type errors) exit 2 the same way
            return e.code

    rc, seconds, peak = _guarded(call)
    err = _one_line(capsys.readouterr().err)
    assert rc == 2, err
    assert phrase in err, err
    assert seconds < MAX_S and peak < MAX_BYTES, (seconds, peak)
    assert snapshot() == before
    assert not [p for p in tmp_path.iterdir() if p.name != "kept"], "a refused run wrote files"


def test_report_default_out_is_not_the_committed_report():
    args = cal_parser().parse_args(["report"])
    assert args.out == "out/report"


def test_ctrl_c_says_where_the_checkpoint_is(tmp_path, capsys, monkeypatch):
    import calibrate.cli as cli

    (tmp_path / "checkpoint.npz").write_bytes(b"kept")

    def interrupted(*a, **k):
        raise KeyboardInterrupt

    monkeypatch.setattr(cli, "solve", interrupted)
    rc = cal_main(["fit", "--dim", "2", "--method", "relaxed", "--out", str(tmp_path), "--resume", "--quiet"])
    err = _one_line(capsys.readouterr().err)
    assert rc == 130 and "checkpoint.npz" in err and "--resume" in err
    assert (tmp_path / "checkpoint.npz").read_bytes() == b"kept"


def test_force_keeps_the_old_fit_until_the_new_one_is_written(tmp_path):
    from calibrate.cli import check_out_folder, settle_old

    def names():
        return sorted(p.name for p in tmp_path.iterdir())

    for name in ("fit.json", "fit.png", "checkpoint.npz", "notes.txt"):
        (tmp_path / name).write_text("old")
    args = cal_parser().parse_args(["fit", "--out", str(tmp_path), "--force"])
    aside = check_out_folder(args)
    assert names() == [".replaced-checkpoint.npz", ".replaced-fit.json", ".replaced-fit.png", "notes.txt"]
    settle_old(str(tmp_path), aside, done=False)  # the new fit failed before writing: the old one is back
    assert names() == ["checkpoint.npz", "fit.json", "fit.png", "notes.txt"]
    assert (tmp_path / "fit.json").read_text() == "old"
    aside = check_out_folder(args)
    (tmp_path / "fit.json").write_text("new")
    settle_old(str(tmp_path), aside, done=True)  # it wrote: only its files and the user's remain
    assert names() == ["fit.json", "notes.txt"] and (tmp_path / "fit.json").read_text() == "new"


def test_check_file_refuses_a_folder_named_like_a_file(tmp_path):
    from jaxca.outputs import check_file

    (tmp_path / "pile.png").mkdir()
    with pytest.raises(ValueError, match="is a folder"):
        check_file(str(tmp_path / "pile.png"), ".png", "--plot")


# ---------------------------------------------------------------- the API

SCENE = scenes.cylinder(5, 3, margin=3)


def _probabilities():
    p = np.zeros(SCENE.shape)
    p[SCENE.init] = 0.4
    p[0, 0] = 0.4  # a cell outside the block: a cast would make it a grain
    return p


API_CASES = [
    ("init-probabilities", lambda: simulate(SCENE, MOORE, init=_probabilities()), "hold only 0 and 1"),
    ("init-nan", lambda: simulate(SCENE, MOORE, init=np.where(SCENE.init, np.nan, 0.0)), "hold only 0 and 1"),
    ("rule-string", lambda: simulate(SCENE, "moore"), "rule must be a jaxca rule object"),
    ("scene-string", lambda: simulate("cylinder", MOORE), "scene must be a jaxca Scene"),
    ("keys-ints", lambda: simulate(SCENE, MOORE, keys=np.arange(4)), "keys must be"),
    ("relaxed-hourglass", lambda: relaxed_fit(scene=scenes.hourglass(), progress=False), "pipe-lift cylinder"),
    ("relaxed-seed-neg", lambda: relaxed_fit(seed=-1, progress=False), "seed must be"),
    ("relaxed-seed-float", lambda: relaxed_fit(seed=1.5, progress=False), "seed must be"),
    ("target-tuple", lambda: relaxed_fit(target=(155.0, 30.0), progress=False), "target must be"),
    ("lattice-huge", lambda: scenes.cylinder3d(margin=100000), "needs about"),
    ("members-huge", lambda: simulate(scenes.cylinder3d(), FRICTION3D, seeds=2**31), "needs about"),
]


@pytest.mark.parametrize("case", API_CASES, ids=[c[0] for c in API_CASES])
def test_api_refuses_before_any_work(case):
    _, call, phrase = case

    def guarded():
        with pytest.raises(ValueError) as e:
            call()
        return str(e.value)

    msg, seconds, peak = _guarded(guarded)
    assert phrase in _one_line(msg), msg
    assert seconds < MAX_S and peak < MAX_BYTES, (seconds, peak)


def test_init_of_zeros_and_ones_is_accepted_exactly():
    ones = SCENE.init.astype(np.float64)
    a = simulate(SCENE, MOORE, init=ones, seeds=2, max_steps=3)
    b = simulate(SCENE, MOORE, seeds=2, max_steps=3)
    assert np.array_equal(a.occ, b.occ) and a.mass0.tolist() == [SCENE.n_grains] * 2


# ---------------------------------------------------------------- checkpoints

NAMES = ("mu_grain", "mu_floor")


def _checkpoint(path, **override):
    """A checkpoint as the driver writes it, with fields replaced by ``override``; returns the fresh state."""
    opt = optax.chain(optax.clip_by_global_norm(1.0), optax.adam(0.1))
    theta = np.zeros(2, np.float32)
    state = opt.init(theta)
    rows = [TraceRow(dict(zip(NAMES, (0.9, 0.4))), 0.5, 150.0, 30.0, 0.01)]
    save_checkpoint(str(path), theta, state, rows, [1.0], {"method": "relaxed"})
    if override:
        with np.load(path) as ck:
            d = {k: ck[k] for k in ck.files}
        d.update(override)
        np.savez(path, **d)
    return state


CHECKPOINT_CASES = [
    ("theta-shape", {"theta": np.zeros(3, np.float32)}, "theta has shape"),
    ("theta-nan", {"theta": np.array([np.nan, 0.0], np.float32)}, "theta is not finite"),
    ("adam-slot", {"s1": np.zeros(5, np.float32)}, "optimizer slot s1"),
    ("slot-dtype", {"s1": np.zeros(2, np.int32)}, "optimizer slot s1"),
    ("iteration-negative", {"iteration": np.int64(-1)}, "iteration must be"),
    ("history-length", {"history": np.zeros(4)}, "history has shape"),
    ("settings-json", {"settings": np.asarray("{not json")}, "not valid JSON"),
]


@pytest.mark.parametrize("case", CHECKPOINT_CASES, ids=[c[0] for c in CHECKPOINT_CASES])
def test_edited_checkpoint_is_refused(case, tmp_path):
    _, override, phrase = case
    ck = tmp_path / "checkpoint.npz"
    state = _checkpoint(ck, **override)
    before = ck.read_bytes()
    with pytest.raises(ValueError) as e:
        load_checkpoint(str(ck), {"method": "relaxed"}, state, NAMES)
    assert phrase in _one_line(str(e.value)) and "--resume" in str(e.value)
    assert ck.read_bytes() == before


def test_intact_checkpoint_loads(tmp_path):
    ck = tmp_path / "checkpoint.npz"
    state = _checkpoint(ck)
    theta, _, rows, it, times = load_checkpoint(str(ck), {"method": "relaxed"}, state, NAMES)
    assert theta.shape == (2,) and it == 1 and len(rows) == 1 and times == [1.0]


# ---------------------------------------------------------------- the memory model

def test_memory_model_chunks_instead_of_refusing():
    from jaxca.engine import memory

    budget = 4 * 2**30
    shape, members = (14, 55, 55), 4096
    assert estimate_bytes(shape, FRICTION3D, members) > budget  # 44 GB at once
    k = members_per_chunk(shape, FRICTION3D, members, budget=budget)
    fixed = memory.FIXED_BYTES  # held by the running process already: not asked of the budget
    assert 1 <= k < members and estimate_bytes(shape, FRICTION3D, k) - fixed <= budget
    assert estimate_bytes(shape, FRICTION3D, k + 1) - fixed > budget  # as many as fit, no fewer
    check_fits(shape, FRICTION3D, members, budget=budget)  # chunked: only the host's copies must fit
    with pytest.raises(ValueError, match="needs about"):
        check_fits(shape, FRICTION3D, members, budget=budget, chunked=False)


# friction: 22 s, in the slow tier (the default tier's budget)
@pytest.mark.parametrize("rule", [MOORE, pytest.param(FRICTION, marks=pytest.mark.slow)], ids=["moore", "friction"])
def test_chunked_ensemble_is_the_one_big_run(rule, monkeypatch):
    """An ensemble too big for the memory at once runs in chunks, with every member's result bit for bit."""
    from jaxca.engine import memory

    scene = scenes.cylinder(5, 4, margin=6)
    keys = ensemble_keys(3, 5)
    whole = simulate(scene, rule, keys=keys, max_steps=300)
    one = memory.estimate_bytes(scene.shape, rule, 1) - memory.FIXED_BYTES
    monkeypatch.setattr(memory, "budget_bytes", lambda: 2 * one)  # two members fit at once
    assert memory.members_per_chunk(scene.shape, rule, 5) == 2
    parts = simulate(scene, rule, keys=keys, max_steps=300)
    assert whole.all_settled and np.array_equal(whole.occ, parts.occ)
    for k in ("settle_step", "settled", "edge_hit", "mass"):
        assert np.array_equal(getattr(whole, k), getattr(parts, k)), k
    assert whole.steps == parts.steps
    with pytest.raises(ValueError, match="needs about"):  # stop_at_edge couples the members' stops: not split
        simulate(scene, rule, keys=keys, max_steps=300, stop_at_edge=True)


def test_atomic_write_gives_the_usual_permissions(tmp_path):
    from jaxca.outputs import write_json

    path = tmp_path / "out.json"
    write_json(str(path), {"a": 1})
    mask = os.umask(0)
    os.umask(mask)
    assert path.stat().st_mode & 0o777 == 0o666 & ~mask and path.read_text().startswith("{")
    assert [p.name for p in tmp_path.iterdir()] == ["out.json"]  # no temporary file left behind
