"""Where a 3D friction step's time goes, by the element types of each fusion's outputs (docs/performance.md).

Runs the main job's 16-member chunk runner (``calibrate.judge.default_scene(3)``, the disordered rule, the
fitted mu 0.4718 / 0.7183, sigma 0.2) to step 30, profiles steps 30 to 34 with ``jax.profiler``, and sums
each XLA fusion's thread time by the element types of its outputs in the compiled HLO.  The share of the
fusions whose outputs are all bool bounds what packing the boolean parts across members could gain.

    .venv/bin/python docs/profile/fusion_types.py      # about a minute on a 2-core CPU; writes /tmp only
"""
import collections
import glob
import gzip
import json
import re
import tempfile
import time

import jax
import jax.numpy as jnp
import numpy as np

from calibrate.judge import default_scene, rule_for
from jaxca.engine.ensemble import ensemble_keys, resolve_params
from jaxca.engine.settle import dense_runner, start_carry
from jaxca.coefficients import Friction

MEMBERS, START, STEPS = 16, 30, 4
OP = re.compile(r"^\s*(?:ROOT )?%?([\w.\-]+) = (\(?[^=]*?\)?) (fusion|copy|transpose|pad|slice|dynamic-slice|"
                r"dynamic-update-slice|gather|scatter|reduce|select|concatenate|broadcast)\(", re.M)
TYPES = re.compile(r"\b(pred|f32|f64|s8|u8|s32|u32|s64)\[")


def main():
    scene = default_scene(3)
    rule = rule_for(scene, True)
    mu = {"friction": Friction(mu_grain=0.4718, mu_floor=0.7183, sigma=0.2)}
    p = jax.tree.map(jnp.asarray, resolve_params(scene, rule, mu, MEMBERS))
    keys = ensemble_keys(0, MEMBERS)
    occ = jnp.asarray(np.broadcast_to(scene.init, (MEMBERS,) + scene.shape))
    run = dense_runner(scene, rule)
    carry = jax.block_until_ready(run(occ, keys, p, *start_carry(MEMBERS), jnp.int32(START)))
    args = (carry[0], keys, p, *carry[1:4], jnp.int32(START + STEPS))
    jax.block_until_ready(run(*args))
    t0 = time.perf_counter()
    jax.block_until_ready(run(*args))
    print(f"{(time.perf_counter() - t0) / STEPS * 1e3:.0f} ms a step (wall)")
    ops = {m.group(1): m.group(2) for m in OP.finditer(run.lower(*args).compile().as_text())}
    with tempfile.TemporaryDirectory() as trace:
        jax.profiler.start_trace(trace)
        jax.block_until_ready(run(*args))
        jax.profiler.stop_trace()
        events = json.load(gzip.open(glob.glob(f"{trace}/**/*.trace.json.gz", recursive=True)[0]))["traceEvents"]
    by_type = collections.Counter()
    for e in events:
        if e.get("ph") == "X" and e.get("name") in ops:
            types = set(TYPES.findall(ops[e["name"]]))
            by_type["bool only" if types == {"pred"} else "+".join(sorted(types)) or "other"] += e["dur"]
    total = sum(by_type.values())
    print(f"fusions' thread time: {total / STEPS / 1e3:.0f} ms a step")
    for kind, us in by_type.most_common():
        print(f"  {kind:12s} {us / STEPS / 1e3:7.1f} ms  {100 * us / total:5.1f} %")
    share = by_type["bool only"] / total
    print(f"if every bool-only fusion were free: at most {1 / (1 - share):.2f}x faster a step")


if __name__ == "__main__":
    main()
