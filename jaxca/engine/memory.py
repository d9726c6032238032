"""The memory model of a run: bytes estimated from the shapes before anything is allocated.

A dense ensemble of ``B`` members on a lattice of ``C`` cells holds, in the
compiled chunk runner (XLA's arguments, outputs and temporaries, read from
``compiled.memory_analysis()``), very nearly ``B * C * k`` bytes, with
``k`` set by the rule: the friction rule keeps loads, pushes, carries and
line views per cell in float32, a gravity rule only a few bool planes.
The constants below were measured on the cylinder (14 x 105), the
hourglass (40 x 47) and the 3D rice pipe (14 x 55 x 55) at 1, 8 and 64
members, rounded up; the per-member part is 2 to 7 % above the
measurement (``docs/reliability.md`` gives the table).  The host adds the
initial and final grains, 2 bytes per member and cell; the estimate of a
whole run adds a fixed allowance for the Python process, JAX and the
compiled code, which is not asked of the memory available (the running
process already holds it).

:func:`check_fits` refuses, with one line, a run whose single member does
not fit into the memory available now (``MemAvailable``, a cgroup's
limit, an accelerator's free memory); :func:`members_per_chunk` says how
many members fit at once, and :func:`jaxca.engine.simulate` runs larger
ensembles in chunks of that many members where that gives the same result
(member i always uses ``fold_in(key(seed), i)``, and a member that made no
move in a step has reached its fixed point).
"""
from __future__ import annotations

import os

DEVICE_BYTES_PER_MEMBER_CELL = {"gravity": 26, "friction": 135, "gravity3d": 70, "friction3d": 260}
"""Bytes per member and cell of the dense chunk runner, per kind of rule (measured, rounded up)."""
PACKED_BYTES_PER_GROUP_CELL = 52
"""Bytes per group of 32 members and cell of the packed runner (uint32 words, their coins and moves)."""
HOST_BYTES_PER_MEMBER_CELL = 2
"""The host's copies: the initial grains and the final grains, one bool each per member and cell."""
FIXED_BYTES = 512 * 2**20
"""The process itself: Python, NumPy, JAX, XLA and the compiled code (an allowance, not a measurement)."""
USABLE_FRACTION = 0.7
"""Of the memory available when a run starts, the part a run may plan to use."""


def _kind(rule) -> str:
    """The rule's row of :data:`DEVICE_BYTES_PER_MEMBER_CELL` (a rule object, or the row's name itself)."""
    if isinstance(rule, str):
        return rule
    friction = hasattr(rule, "forces")
    return ("friction" if friction else "gravity") + ("3d" if rule.ndim == 3 else "")


def _device_bytes(shape, rule, members: int, backend: str = "dense") -> int:
    """Bytes of the compiled chunk runner for ``members`` members (the packed backend in groups of 32)."""
    if backend == "packed":
        return -(-members // 32) * _cells(shape) * PACKED_BYTES_PER_GROUP_CELL
    return members * _cells(shape) * DEVICE_BYTES_PER_MEMBER_CELL[_kind(rule)]


def _host_bytes(shape, members: int) -> int:
    """Bytes of the host's copies of ``members`` members' grains (initial and final)."""
    return members * _cells(shape) * HOST_BYTES_PER_MEMBER_CELL


def estimate_bytes(shape, rule, members: int, backend: str = "dense") -> int:
    """Estimated peak bytes of a run of ``members`` members of ``rule`` on a lattice of ``shape``."""
    return int(_device_bytes(shape, rule, members, backend) + _host_bytes(shape, members) + FIXED_BYTES)


def _read_int(path):
    try:
        with open(path) as fh:
            text = fh.read().strip()
        return None if text in ("", "max") else int(text)
    except (OSError, ValueError):
        return None


def _host_available() -> int:
    """``MemAvailable`` of ``/proc/meminfo`` (else free physical pages), capped by a cgroup's memory limit."""
    avail = None
    try:
        with open("/proc/meminfo") as fh:
            for line in fh:
                if line.startswith("MemAvailable:"):
                    avail = int(line.split()[1]) * 1024
    except (OSError, ValueError):
        pass
    if avail is None:
        try:
            avail = os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
        except (ValueError, OSError, AttributeError):
            avail = 2**62  # unknown: no limit is enforced
    for limit, usage in (("/sys/fs/cgroup/memory.max", "/sys/fs/cgroup/memory.current"),  # cgroup v2, then v1
                         ("/sys/fs/cgroup/memory/memory.limit_in_bytes", "/sys/fs/cgroup/memory/memory.usage_in_bytes")):
        cap, used = _read_int(limit), _read_int(usage)
        if cap is not None and used is not None and cap < 2**60:
            avail = min(avail, max(cap - used, 0))
    return avail


def _device_available():
    """Free memory of the first accelerator (``memory_stats``), or ``None`` on the CPU."""
    try:
        import jax

        dev = jax.local_devices()[0]
        stats = dev.memory_stats() if dev.platform != "cpu" else None
    except Exception:  # no backend, or one that keeps no statistics
        return None
    if not stats or "bytes_limit" not in stats:
        return None
    return int(stats["bytes_limit"]) - int(stats.get("bytes_in_use", 0))


def available_bytes() -> int:
    """Memory available now: the host's (:func:`_host_available`), and an accelerator's free memory if smaller."""
    host = _host_available()
    device = _device_available()
    return host if device is None else min(host, device)


def budget_bytes() -> int:
    """What a run may plan to use: :data:`USABLE_FRACTION` of :func:`available_bytes`."""
    return int(USABLE_FRACTION * available_bytes())


def gib(n) -> str:
    return f"{n / 2**30:.3g} GiB"


def members_per_chunk(shape, rule, members: int, backend: str = "dense", budget=None) -> int:
    """How many of ``members`` fit into ``budget`` (default :func:`budget_bytes`) at once (at least 1).

    The fixed part of :func:`estimate_bytes` is not asked for: the running
    process already holds it.
    """
    budget = budget_bytes() if budget is None else budget
    step = 32 if backend == "packed" else 1
    per = max(_device_bytes(shape, rule, step, backend) + _host_bytes(shape, step), 1)  # one member or group
    return members if -(-members // step) * per <= budget else max(step, int(budget // per) * step)


def check_fits(shape, rule, members: int, backend: str = "dense", what: str = "this run", budget=None,
               chunked: bool = True) -> None:
    """``ValueError`` (one line, with the estimate and the limit) unless the run can fit into memory.

    With ``chunked`` only one member (a packed group) and the host's copies
    of every member must fit, since :func:`jaxca.engine.simulate` splits
    the rest into chunks; without, the whole ensemble must fit at once.
    The fixed part of :func:`estimate_bytes` is not asked for (the running
    process already holds it).
    """
    budget = budget_bytes() if budget is None else budget
    unit = 32 if backend == "packed" else 1
    device = _device_bytes(shape, rule, unit if chunked else members, backend)
    need = device + _host_bytes(shape, members)
    if need > budget:
        rule_name = rule if isinstance(rule, str) else rule.name
        raise ValueError(f"{what} needs about {gib(need)} ({members:,} member{'s' if members != 1 else ''} of"
                         f" {_cells(shape):,} cells, rule {rule_name}); only {gib(budget)} can be used now"
                         f" ({USABLE_FRACTION:.0%} of {gib(budget / USABLE_FRACTION)} available): use fewer"
                         " members or a smaller lattice")


def _cells(shape) -> int:
    n = 1
    for s in shape:
        n *= int(s)
    return n
