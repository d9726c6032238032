"""The memory model against measurements: ``python docs/reliability/memory_check.py`` (about 3 minutes).

For a few rules, lattices and ensemble sizes it compares
:func:`jaxca.engine.memory.estimate_bytes` with two measurements:

* **XLA**: the compiled chunk runner's arguments, outputs and temporaries
  (``compiled.memory_analysis()``) plus the host's copies of the grains,
  i.e. what the model's per-member part stands for;
* **process**: the growth of the process's peak resident memory (``ru_maxrss``)
  over a short run of that ensemble in a fresh process, from just before
  ``simulate`` (JAX imported, nothing compiled) to its end: compilation,
  buffers and everything the runtime adds.

Writes ``docs/reliability/memory.json`` and prints a Markdown table.
"""
import json
import os
import subprocess
import sys

CASES = [("moore", "2d", 1024), ("moore", "packed", 4096), ("friction", "2d", 64), ("friction", "2d", 1024), ("moore3d", "3d", 64),
         ("friction3d", "3d", 16), ("friction3d", "3d", 64)]

CHILD = r"""
import json, resource, sys
import jax, jax.numpy as jnp, numpy as np
from jaxca import engine, scenes
from jaxca.engine import memory
from jaxca.rules import get_rule
rule_name, dim, n = sys.argv[1], sys.argv[2], int(sys.argv[3])
scene = scenes.cylinder3d(margin=17) if dim == "3d" else scenes.cylinder(21, 14, margin=42)
rule = get_rule(rule_name)
backend = "packed" if dim == "packed" else "dense"
if backend == "packed":
    from jaxca.engine import packed
    g = packed.n_groups(n)
    run = packed.packed_runner(scene, rule)
    args = (jax.ShapeDtypeStruct((g, *scene.shape), jnp.uint32), packed.group_keys(0, g), {}, *packed.start_carry(g),
            jnp.int32(1))
else:
    run = engine.dense_runner(scene, rule)
    args = (jax.ShapeDtypeStruct((n, *scene.shape), bool), engine.ensemble_keys(0, n),
            engine.resolve_params(scene, rule, None, n), *engine.start_carry(n), jnp.int32(1))
m = run.lower(*args).compile().memory_analysis()
cells = int(np.prod(scene.shape))
xla = m.argument_size_in_bytes + m.output_size_in_bytes + m.temp_size_in_bytes
before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024
engine.simulate(scene, rule, seeds=n, max_steps=2, backend=backend)
after = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024
est = memory.estimate_bytes(scene.shape, rule, n, backend)
print(json.dumps({"rule": rule_name, "backend": backend, "shape": list(scene.shape), "members": n, "estimate_bytes": est,
                  "estimate_per_member_bytes": est - memory.FIXED_BYTES,
                  "xla_plus_host_bytes": xla + n * cells * memory.HOST_BYTES_PER_MEMBER_CELL,
                  "process_growth_bytes": after - before}))
"""


def main():
    rows = []
    for rule, dim, n in CASES:
        out = subprocess.run([sys.executable, "-c", CHILD, rule, dim, str(n)], capture_output=True, text=True,
                             check=True, env=dict(os.environ, JAX_PLATFORMS="cpu"))
        rows.append(json.loads(out.stdout.strip().splitlines()[-1]))
        print(rows[-1], file=sys.stderr)
    path = os.path.join(os.path.dirname(os.path.abspath(__file__)), "memory.json")
    with open(path, "w") as fh:
        json.dump(rows, fh, indent=2)
    mib = lambda b: f"{b / 2**20:.0f}"  # noqa: E731
    print("| rule | backend | lattice | members | estimate, per-member part (MiB) | XLA + host copies (MiB) | ratio |"
          " process growth (MiB) | estimate in all (MiB) |")
    print("|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['rule']} | {r['backend']} | {' x '.join(map(str, r['shape']))} | {r['members']} | {mib(r['estimate_per_member_bytes'])}"
              f" | {mib(r['xla_plus_host_bytes'])} | {r['estimate_per_member_bytes'] / r['xla_plus_host_bytes']:.2f}"
              f" | {mib(r['process_growth_bytes'])} | {mib(r['estimate_bytes'])} |")


if __name__ == "__main__":
    main()
