"""The command lines' persistent compilation cache (jaxca.compile_cache)."""
import json
import os
import pathlib
import subprocess
import sys

import jax
import pytest

from jaxca import compile_cache


@pytest.mark.parametrize("value", ["off", "OFF", "0", "", " none ", "false", "no"])
def test_turned_off(value):
    assert compile_cache.cache_dir({compile_cache.ENV: value, "HOME": "/h"}) is None
    assert compile_cache.enable(environ={compile_cache.ENV: value}) is None


def test_where():
    assert compile_cache.cache_dir({compile_cache.ENV: "/x/y"}) == pathlib.Path("/x/y")
    assert compile_cache.cache_dir({"XDG_CACHE_HOME": "/c"}) == pathlib.Path("/c/jaxca/xla")
    home = compile_cache.cache_dir({})
    assert home == pathlib.Path(os.path.expanduser("~")) / ".cache" / "jaxca" / "xla"


@pytest.mark.parametrize("where", ["under-a-file", "~no-such-user-jaxca/x"])
def test_unusable_folder_is_no_error_and_no_cache(tmp_path, capsys, where):
    blocker = tmp_path / "a-file"
    blocker.write_text("not a folder")
    before = jax.config.jax_compilation_cache_dir
    path = blocker / "cache" if where == "under-a-file" else where
    assert compile_cache.enable(path if where == "under-a-file" else None, environ={compile_cache.ENV: path}) is None
    assert compile_cache.problem  # said once the command has finished (run_main), not here
    assert capsys.readouterr().err == ""
    assert jax.config.jax_compilation_cache_dir == before  # nothing changed: the run goes on without it
    assert blocker.read_text() == "not a folder" and sorted(p.name for p in tmp_path.iterdir()) == ["a-file"]


def _cli(args, cache, timeout=120):
    env = dict(os.environ, **{compile_cache.ENV: str(cache)})
    return subprocess.run([sys.executable, "-m", "jaxca", *args], capture_output=True, text=True, env=env,
                          timeout=timeout)


def test_cli_with_an_unusable_cache_folder(tmp_path):
    """Bad input stays one line; a good run works and says in one line, at its end, that it ran without the cache."""
    blocker = tmp_path / "a-file"
    blocker.write_text("x")
    bad = _cli(["simulate", "--seeds", "0"], blocker / "cache")
    assert bad.returncode == 2 and len(bad.stderr.strip().splitlines()) == 1 and "--seeds" in bad.stderr
    good = _cli(["simulate", "--max-steps", "2", "--json", "--quiet"], blocker / "cache")
    assert good.returncode == 0, good.stderr
    lines = good.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("note: no compilation cache") and compile_cache.ENV in lines[0]


def test_a_refused_command_writes_no_cache(tmp_path):
    """Refused by the job's own checks (after the cache is turned on), before any compilation: no cache folder."""
    cache = tmp_path / "cache"
    bad = _cli(["simulate", "--plot", str(tmp_path / "heap.txt")], cache)
    assert bad.returncode == 2 and ".png" in bad.stderr and not cache.exists()


@pytest.mark.slow
def test_cli_fills_and_reuses_the_cache(tmp_path):
    """Two runs of one command on one cache folder: the second loads the first's runner and gives the same result."""
    cache = tmp_path / "cache"
    args = ["simulate", "--scene", "cylinder3d", "--rule", "friction", "--seeds", "2", "--max-steps", "3", "--json",
            "--quiet"]
    outs, stored = [], []
    for _ in range(2):
        proc = _cli(args, cache, timeout=300)
        assert proc.returncode == 0 and proc.stderr == "", proc.stderr
        outs.append(json.loads(proc.stdout))
        entries = {p.name: p.stat().st_mtime_ns for p in cache.iterdir() if p.name.endswith("-cache")}
        assert any(name.startswith("jit_run") for name in entries), entries  # the compiled chunk runner
        stored.append(entries)
    assert stored[1] == stored[0]  # nothing compiled and stored again: the second run loaded every runner
    for out in outs:
        out.pop("wall_s")
    assert outs[0] == outs[1]
