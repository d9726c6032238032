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


def test_unwritable_folder_is_one_line_and_no_cache(tmp_path, capsys):
    blocker = tmp_path / "a-file"
    blocker.write_text("not a folder")
    before = jax.config.jax_compilation_cache_dir
    assert compile_cache.enable(blocker / "cache") is None
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "no compilation cache" in err and compile_cache.ENV in err
    assert jax.config.jax_compilation_cache_dir == before  # nothing changed: the run goes on without it
    assert blocker.read_text() == "not a folder"


@pytest.mark.slow
def test_cli_fills_and_reuses_the_cache(tmp_path):
    """Two runs of one command on one cache folder: the first stores its runner, the second gives the same result."""
    cache = tmp_path / "cache"
    cmd = [sys.executable, "-m", "jaxca", "simulate", "--scene", "cylinder3d", "--rule", "friction", "--seeds", "2",
           "--max-steps", "3", "--json", "--quiet"]
    env = dict(os.environ, **{compile_cache.ENV: str(cache)})
    outs = []
    for _ in range(2):
        proc = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=300)
        assert proc.returncode == 0, proc.stderr
        assert "Error" not in proc.stderr and "Warning" not in proc.stderr, proc.stderr
        outs.append(json.loads(proc.stdout))
        entries = [p.name for p in cache.iterdir() if p.name.endswith("-cache")]
        assert any(name.startswith("jit_run") for name in entries), entries  # the compiled chunk runner
    for out in outs:
        out.pop("wall_s")
    assert outs[0] == outs[1]
