"""Ensembles and sweeps sharded over devices give the single-device results bit for bit.

Runs in a fresh process with ``XLA_FLAGS=--xla_force_host_platform_device_count=4`` (four CPU devices), since
the device count is fixed when JAX starts.
"""
import json
import os
import subprocess
import sys
import textwrap

import pytest

SCRIPT = textwrap.dedent("""
    import json, jax, numpy as np
    from jaxca import Friction, engine, scenes
    from jaxca.rules import FRICTION, MOORE
    from jaxca.sweeps import ensemble_crests
    devs = jax.devices()
    out = {"devices": len(devs)}
    sc = scenes.cylinder(7, 6, margin=8)
    lifted = scenes.cylinder(7, 6, margin=8, lift_speed=0.5)
    placed = engine.place([np.zeros((6, 3), bool)], 6, None)[0]
    out["placed_devices"] = len(placed.sharding.device_set)
    out["placed_shape"] = list(placed.shape)
    cases = {
        "moore-dense": lambda d: engine.simulate(lifted, MOORE, seeds=6, seed=2, devices=d),
        "moore-packed": lambda d: engine.simulate(sc, MOORE, seeds=200, seed=2, backend="packed", devices=d),
        "friction-sweep": lambda d: engine.simulate(sc, FRICTION, seeds=8, seed=4, devices=d,
                                                    params={"friction": Friction(mu_floor=np.linspace(0.2, 0.9, 8))}),
    }
    for name, run in cases.items():
        a, b = run(None), run(devs[:1])
        out[name] = bool(np.array_equal(a.occ, b.occ) and np.array_equal(a.settle_step, b.settle_step)
                         and a.steps == b.steps and np.array_equal(a.edge_hit, b.edge_hit))
    sweep = ensemble_crests(sc, FRICTION, {"friction": Friction(mu_floor=[0.3, 0.6, 0.9])}, 3, seeds=4, seed=1)
    out["sweep_members"] = int(sweep["members"])
    print(json.dumps(out))
""")


@pytest.mark.slow
def test_sharded_equals_single_device_bit_for_bit():
    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=4", JAX_PLATFORMS="cpu")
    proc = subprocess.run([sys.executable, "-c", SCRIPT], capture_output=True, text=True, env=env,
                          cwd=os.path.dirname(os.path.dirname(os.path.abspath(__file__))), timeout=600)
    assert proc.returncode == 0, proc.stderr[-2000:]
    out = json.loads(proc.stdout.strip().splitlines()[-1])
    assert out["devices"] == 4
    assert out["placed_devices"] == 4 and out["placed_shape"] == [8, 3]  # 6 members padded to 8, over 4 devices
    assert out["moore-dense"] and out["moore-packed"] and out["friction-sweep"]
    assert out["sweep_members"] == 12
