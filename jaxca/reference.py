"""A slow, obviously-correct NumPy reference of the gravity rules (tests only).

Written cell by cell with Python loops and ``if`` statements that follow the
rows of Tables 1 and 2 literally, independent of the vectorised JAX code.
It consumes the same random bits (drawn with :func:`jaxca.engine.step.step_bits`
and cut with the same :func:`jaxca.engine.step.bit_layout`), so the JAX engine
must match it bit for bit.
"""
from __future__ import annotations

import numpy as np

from jaxca.engine.step import bit_layout, step_bits
from jaxca.scenes import Scene

# Move tables, written out again on purpose (not imported from the rules).
MOVES = {
    "moore": [(-1, 0), (-1, -1), (-1, 1)],
    "neumann": [(-1, 0), (0, -1), (0, 1)],
}
RANKS = {"moore": (0, 1, 1), "neumann": (0, 1, 1)}


def _blocked(occ, solid, z, x):
    nz, nx = occ.shape
    if not (0 <= z < nz and 0 <= x < nx):
        return True
    return bool(occ[z, x] or solid[z, x])


def _propose(rule, occ, solid, z, x, heads):
    """Return the 1-based move index of the grain at (z, x), or 0."""
    b = lambda dz, dx: _blocked(occ, solid, z + dz, x + dx)
    if not b(-1, 0):
        return 1  # Table 1/2 row 1: down
    if rule == "moore":
        dl, dr, left, right = b(-1, -1), b(-1, 1), b(0, -1), b(0, 1)
        if not dl and not dr:
            if left and not right:
                return 3  # row 3
            if right and not left:
                return 2  # row 4
            return 2 if heads else 3  # row 2 (and the L-and-R tie)
        if not dl:
            return 2  # row 5
        if not dr:
            return 3  # row 6
        return 0
    if rule == "neumann":
        left, right = b(0, -1), b(0, 1)
        if not left and not right:
            return 2 if heads else 3  # row 2
        if not left:
            return 2  # row 3
        if not right:
            return 3  # row 4
        return 0
    raise ValueError(rule)


def _field(bits, spec, z, x):
    plane, shift, width = spec
    return (int(bits[plane, z, x]) >> shift) & ((1 << width) - 1)


def reference_step(rule: str, occ: np.ndarray, solid: np.ndarray, bits: np.ndarray) -> np.ndarray:
    """One synchronous step on a 2D lattice with the given random bits."""
    moves, ranks = MOVES[rule], RANKS[rule]
    _, coin_spec, prio_spec = bit_layout(1, ranks)
    nz, nx = occ.shape
    choice = np.zeros((nz, nx), int)
    for z in range(nz):
        for x in range(nx):
            if occ[z, x]:
                choice[z, x] = _propose(rule, occ, solid, z, x, _field(bits, coin_spec, z, x) & 1)
    new = occ.copy()
    for z in range(nz):
        for x in range(nx):
            if occ[z, x] or solid[z, x]:
                continue
            offers = []
            for m, (dz, dx) in enumerate(moves):
                sz, sx = z - dz, x - dx
                if 0 <= sz < nz and 0 <= sx < nx and choice[sz, sx] == m + 1:
                    prio = 0 if prio_spec[m] is None else _field(bits, prio_spec[m], z, x)
                    offers.append((ranks[m], -prio, m, sz, sx))
            if offers:
                _, _, m, sz, sx = min(offers)
                new[sz, sx] = False
                new[z, x] = True
    return new


def reference_run(scene: Scene, rule: str, key, steps: int, params=None, init=None) -> np.ndarray:
    """Run ``steps`` steps of one member with PRNG ``key``; returns final grains."""
    occ = np.array(scene.init if init is None else init, bool)
    params = dict(scene.default_params(), **(params or {}))
    planes, _, _ = bit_layout(1, RANKS[rule])
    rows = np.arange(scene.shape[0])[:, None]
    for t in range(steps):
        solid = scene.solid.copy()
        if scene.pipe is not None:
            solid |= scene.pipe & (rows >= np.float32(params["lift_speed"]) * np.float32(t))
        bits = np.asarray(step_bits(key, t, scene.shape, planes))
        occ = reference_step(rule, occ, solid, bits)
    return occ
