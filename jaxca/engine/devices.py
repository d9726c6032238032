"""Device placement: an ensemble's leading member axis, padded and sharded over devices.

Arrays placed here have a leading member axis (``(B, ...)`` for the dense
backend, ``(G, ...)`` groups of 32 for the packed one).  It is padded to a
multiple of the device count with copies of the first members (dropped
again by the caller) and split over a one-axis mesh named ``"members"``.
Results never depend on the placement.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np


def member_sharding(n: int, devices=None):
    """``NamedSharding`` of a leading member axis of size ``n`` over ``devices``.

    A one-axis :class:`jax.sharding.Mesh` named ``"members"`` over the given
    devices (default: ``jax.local_devices()``).  Returns ``None`` when
    there is one device (nothing to shard) or ``n`` is not a multiple of the
    device count (callers pad first, see :func:`place`).
    """
    devices = list(jax.local_devices() if devices is None else devices)
    if len(devices) < 2 or n % len(devices):
        return None
    mesh = jax.sharding.Mesh(np.array(devices), ("members",))
    return jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec("members"))


def pad_members(a, n_to):
    """Pad a leading member axis to ``n_to`` with copies of the first entries (dropped afterwards)."""
    n = a.shape[0]
    if n_to == n:
        return a
    reps = -(-n_to // n)
    return jnp.concatenate([a] * reps)[:n_to] if isinstance(a, jax.Array) else np.concatenate([a] * reps)[:n_to]


def check_devices(devices) -> list:
    """``devices`` as a non-empty list of this process's devices (default all of them), or a ``ValueError``."""
    local = jax.local_devices()
    if devices is None:
        return list(local)
    try:
        devs = list(devices)
    except TypeError:
        raise ValueError(f"devices must be a list of JAX devices, got {devices!r}") from None
    if not devs:
        raise ValueError("devices must name at least one device")
    for d in devs:
        if not isinstance(d, jax.Device):
            raise ValueError(f"devices must be JAX devices (e.g. jax.local_devices()[:2]), got {d!r}")
        if d not in local:
            raise ValueError(f"device {d} is not one of this process's devices {local}")
    if len(set(devs)) != len(devs):
        raise ValueError("devices lists a device twice")
    return devs


def place(arrays, n, devices):
    """Pad every array's member axis to a multiple of the device count and shard it (or put it on the one device)."""
    devs = check_devices(devices)
    n_to = -(-n // len(devs)) * len(devs)
    sharding = member_sharding(n_to, devs)
    out = []
    for a in arrays:
        a = pad_members(a, n_to)
        out.append(jax.device_put(a, sharding if sharding is not None else devs[0]))
    return out


def commit_like(arrays, ref):
    """Commit ``arrays`` to ``ref``'s devices, as a compiled call's outputs are.

    A chunk runner's first call gets its loop carry (step count, per-member
    flags) freshly made, uncommitted; every later call gets the previous
    call's outputs, committed to the members' devices.  Without this the
    runner would compile twice, once per kind of input.  Per-member arrays
    (leading axis the size of ``ref``'s) follow ``ref``'s sharding; the
    others are replicated over its devices.
    """
    sharding = ref.sharding
    if not isinstance(sharding, jax.sharding.NamedSharding):
        return [jax.device_put(a, sharding) for a in arrays]
    replicated = jax.sharding.NamedSharding(sharding.mesh, jax.sharding.PartitionSpec())
    return [jax.device_put(a, sharding if a.ndim and a.shape[0] == ref.shape[0] else replicated) for a in arrays]
