"""Running ensembles: ``simulate`` (either backend), ``trajectory`` (one member's frames), ensemble keys.

:func:`simulate` checks its arguments, places an ensemble of B members on
the devices, and runs it to rest on the dense backend (bool ``(B, *shape)``
lattices, the random stream of :func:`jaxca.engine.step.step_bits`) or the
packed one (:mod:`jaxca.engine.packed`, 32 members per uint32 word).
Member ``i`` of an ensemble seeded ``s`` always uses ``fold_in(key(s), i)``
(:func:`ensemble_keys`), whatever the ensemble size, so one seed gives one
trajectory; :func:`trajectory` replays one member and keeps its frames.
Both stop by the one settle test of :mod:`jaxca.engine.settle`.
"""
from __future__ import annotations

import sys
import time
from dataclasses import dataclass
from typing import Mapping, Optional

import jax
import jax.numpy as jnp
import numpy as np

from jaxca.engine import memory, packed
from jaxca.engine.devices import place
from jaxca.engine.params import check_int, resolve_params
from jaxca.engine.settle import (dense_runner, lattice_occ, quiet_steps, run_chunks, run_to_rest, settled_members,
                                 start_carry, start_lattice)
from jaxca.engine.step import check_shape
from jaxca.rules.base import Rule
from jaxca.scenes import Scene


def ensemble_keys(seed: int, n: int, start: int = 0):
    """Keys of members ``start .. start + n - 1`` of an ensemble: member i uses ``fold_in(key(seed), i)``."""
    base = jax.random.key(seed)
    return jax.vmap(lambda i: jax.random.fold_in(base, i))(jnp.arange(start, start + n, dtype=jnp.uint32))


@dataclass
class Result:
    """Outcome of :func:`simulate` for an ensemble of B members.

    Attributes:
      occ: bool ``(B, *shape)`` final grains.
      steps: steps run (all members advance in lockstep).
      settle_step: int ``(B,)`` steps each member needed (its last move + 1).
      settled: bool ``(B,)`` member made no move in the last step run and its
        geometry was final, i.e. it reached a fixed point.
      edge_hit: bool ``(B,)`` a grain reached a side edge of the domain at
        some step: the domain was too small and the crest is unreliable.
      mass0, mass: grain counts before and after, ``(B,)``.
      params: the run's traced parameters, ``{name: (B,) array}`` (the
        friction rule's ``friction`` a :class:`jaxca.coefficients.Friction` of them).
      wall_s: wall-clock seconds of the run (compile included on first use).
    """

    scene: Scene
    rule: Rule
    occ: np.ndarray
    steps: int
    settle_step: np.ndarray
    settled: np.ndarray
    edge_hit: np.ndarray
    mass0: np.ndarray
    mass: np.ndarray
    params: dict
    wall_s: float

    @property
    def all_settled(self) -> bool:
        return bool(np.all(self.settled))

    @property
    def mass_conserved(self) -> bool:
        return bool(np.all(self.mass == self.mass0))


BACKENDS = ("dense", "packed")


def simulate(
    scene: Scene,
    rule: Rule,
    *,
    seeds: int = 1,
    seed: int = 0,
    keys=None,
    params: Optional[Mapping] = None,
    init=None,
    moving=None,
    max_steps: int = 2000,
    chunk: int = 256,
    progress: bool = False,
    backend: str = "dense",
    devices=None,
    member_offset: int = 0,
    stop_at_edge: bool = False,
    crop: bool = True,
) -> Result:
    """Run an ensemble until every member has settled, or ``max_steps``.

    Args:
      scene, rule: static configuration.
      seeds: ensemble size B (ignored when ``keys`` is given).
      seed: base seed; member i uses ``fold_in(key(seed), i)``.
      keys: optional ``(B,)`` array of PRNG keys instead of ``seed``/``seeds``
        (dense backend only).
      params: traced parameters, each a scalar or a ``(B,)`` array (a sweep).
      init: optional bool ``(B, *shape)`` or ``shape`` initial grains
        (default ``scene.init``).
      moving: optional bool like ``init``: the grains in motion at the start
        (every one of them a grain), for a rule that tracks motion (dynamic
        friction, :attr:`jaxca.rules.Rule.tracks_motion`); default: every
        grain at rest.
      max_steps: step cap (>= 0).
      chunk: steps per compiled call; progress is printed between chunks.
      progress: print progress to stderr.
      backend: ``"dense"`` (any rule; one bool per cell and member; the
        random stream of :func:`jaxca.engine.step.step_bits`) or
        ``"packed"`` (gravity rules only, 32 members per uint32 word, much
        faster on large ensembles, see ``docs/performance.md``; its own
        random stream, see :mod:`jaxca.engine.packed`).
      devices: devices to shard the ensemble over (default: all of this
        process's ``jax.local_devices()``); members (packed: groups of 32) are split over a
        one-axis mesh with ``NamedSharding``.  Results do not depend on it.
      member_offset: the first member's index in a larger ensemble: this
        call runs members ``member_offset .. member_offset + seeds - 1`` of
        the ensemble seeded ``seed``, exactly as one big run would (a
        multiple of 32 on the packed backend).  This is how a sweep is split
        over hosts (``docs/scaling.md``).
      stop_at_edge: dense backend; a member whose grains reached the
        domain's edge (``edge_hit``) no longer keeps the run going, so the
        run ends when every other member has settled.  For searches that
        discard such members anyway (the calibration's grid and CMA-ES).
      crop: dense backend; once the pipe is gone, run only the layers up
        to the highest grain (grains never move up), which gives the same
        result bit for bit (:func:`jaxca.engine.settle.run_to_rest`).
        ``False`` runs every layer to the end.
    """
    check_scene_rule(scene, rule)
    if stop_at_edge and backend != "dense":
        raise ValueError("stop_at_edge applies to the dense backend")
    if backend not in BACKENDS:
        raise ValueError(f"backend must be one of {BACKENDS}, got {backend!r}")
    if backend == "packed":
        if not packed.supports(rule):
            raise ValueError(f"rule {rule.name!r} cannot run on the packed backend (gravity rules only); "
                             "use backend='dense'")
        if keys is not None:
            raise ValueError("the packed backend derives its keys from seed; pass seed and seeds, not keys")
    member_offset = check_int("member_offset", member_offset, 0, 2**32)
    if backend == "packed" and member_offset % 32:
        raise ValueError(f"member_offset must be a multiple of 32 on the packed backend, got {member_offset}")
    if keys is None:
        seeds = check_int("seeds", seeds, 1)
        seed = check_int("seed", seed, 0, 2**32)  # keys are 32-bit: larger seeds would alias
        n = seeds
        if member_offset + n > 2**32:
            raise ValueError("member_offset + seeds must be at most 2**32 (member indices are 32-bit)")
    elif member_offset:
        raise ValueError("member_offset applies to seed and seeds, not to explicit keys")
    else:
        n = check_keys(keys)
    if not isinstance(crop, (bool, np.bool_)):
        raise ValueError(f"crop must be True or False, got {crop!r}")
    max_steps = check_int("max_steps", max_steps, 0, 2**31 - 1)
    chunk = check_int("chunk", chunk, 1)
    # Chunks of members give the one run's result only where a member that made no move (for quiet_steps(rule)
    # steps) has settled for good, and where no member's stop depends on the others': the threshold and gravity
    # rules, without stop_at_edge.
    chunkable = backend == "dense" and not stop_at_edge and getattr(rule, "decide", "threshold") != "random"
    memory.check_fits(scene.shape, rule, n, backend, what=f"an ensemble of {n:,} members", chunked=chunkable)
    occ0 = _check_init(scene, init, n)
    moving0 = _check_moving(rule, moving, occ0)
    p = resolve_params(scene, rule, params, n)

    t0 = time.perf_counter()
    if backend == "packed":
        occ, steps, last_move, edge_hit = packed.simulate_packed(scene, rule, seed, n, occ0, p, max_steps, chunk,
                                                                 progress, devices, member_offset // 32)
    else:
        if keys is None:
            keys = ensemble_keys(seed, n, member_offset)
        size = memory.members_per_chunk(scene.shape, rule, n) if chunkable else n
        if size < n and progress:
            print(f"  {n:,} members do not fit into memory at once: running them {size:,} at a time",
                  file=sys.stderr)
        parts = []
        for a in range(0, n, size):  # members are independent: a chunk runs exactly as it would in one run
            b = min(a + size, n)
            leaves, tree = jax.tree.flatten((occ0, moving0, p))
            keys_, *placed = place([keys[a:b]] + [v[a:b] for v in leaves], b - a, devices)
            occ, mov, p_ = jax.tree.unflatten(tree, placed)
            occ, t, last_move, edge_hit, _ = run_to_rest(scene, rule, stop_at_edge, start_lattice(rule, occ, mov),
                                                         keys_, p_, max_steps, chunk, progress, crop)
            parts.append((occ[:b - a], int(t), np.asarray(last_move)[:b - a], np.asarray(edge_hit)[:b - a]))
        occ = np.concatenate([q[0] for q in parts])
        steps = max(q[1] for q in parts)
        last_move, edge_hit = (np.concatenate([q[i] for q in parts]) for i in (2, 3))
    wall = time.perf_counter() - t0
    spatial = tuple(range(1, scene.ndim + 1))
    settled = settled_members(scene, p, steps, last_move, quiet_steps(rule))
    return Result(
        scene=scene, rule=rule, occ=occ, steps=steps,
        settle_step=last_move + 1, settled=settled,
        edge_hit=edge_hit, mass0=occ0.sum(axis=spatial),
        mass=occ.sum(axis=spatial), params=jax.tree.map(np.asarray, p),
        wall_s=wall,
    )


def check_scene_rule(scene, rule) -> None:
    """``ValueError`` unless ``scene`` is a :class:`Scene` and ``rule`` a rule object of its dimension."""
    if not isinstance(scene, Scene):
        raise ValueError(f"scene must be a jaxca Scene (jaxca.scenes), got {type(scene).__name__}")
    if not isinstance(rule, Rule):
        hint = f" (use jaxca.rules.get_rule({rule!r}))" if isinstance(rule, str) else ""
        raise ValueError(f"rule must be a jaxca rule object, got {type(rule).__name__}{hint}")
    check_shape(scene, rule)


def check_keys(keys) -> int:
    """The ensemble size of ``keys``: a 1-D array of typed PRNG keys (:func:`ensemble_keys`); ``ValueError`` else."""
    dtype = getattr(keys, "dtype", None)
    if dtype is None or not jax.dtypes.issubdtype(dtype, jax.dtypes.prng_key) or np.ndim(keys) != 1 or not len(keys):
        raise ValueError(f"keys must be a non-empty 1-D array of PRNG keys (jaxca.engine.ensemble_keys), got "
                         f"{type(keys).__name__} of dtype {dtype} and shape {getattr(keys, 'shape', None)}")
    return int(keys.shape[0])


def _check_init(scene: Scene, init, n: int) -> np.ndarray:
    """bool ``(n, *shape)`` initial grains: ``scene.init``, or ``init`` if it is bool or holds only 0 and 1.

    Anything else (probabilities, NaN, other values) is refused rather than
    cast: a cast would turn every nonzero value into a grain.
    """
    if init is None:
        occ0 = np.asarray(scene.init, dtype=bool)
    else:
        occ0 = np.asarray(init)
        if occ0.dtype != bool:
            binary = np.issubdtype(occ0.dtype, np.number) and (occ0 == 0) | (occ0 == 1)
            if not (occ0.size and np.all(binary)):
                first = f", e.g. {occ0[~binary].flat[0]!r}" if np.ndim(binary) and not np.all(binary) else ""
                raise ValueError(f"init must be a bool array or hold only 0 and 1 (one grain per cell), got dtype"
                                 f" {occ0.dtype}{first}")
            occ0 = occ0.astype(bool)
    if occ0.shape == scene.shape:
        occ0 = np.broadcast_to(occ0, (n, *scene.shape))
    if occ0.shape != (n, *scene.shape):
        raise ValueError(f"init must have shape {scene.shape} or {(n, *scene.shape)}, got {occ0.shape}")
    if np.any(occ0 & scene.solid) or (scene.pipe is not None and np.any(occ0 & scene.pipe)):
        raise ValueError("initial grains overlap solid cells")
    return occ0


def _check_moving(rule, moving, occ0):
    """``moving`` as bool like ``occ0`` (``None`` stays ``None``), or a ``ValueError``."""
    if moving is None:
        return None
    if not rule.tracks_motion:
        raise ValueError(f"moving applies to rules that track motion (dynamic friction); {rule.name!r} does not")
    m = np.asarray(moving)
    if m.dtype != bool:
        raise ValueError(f"moving must be a bool array, got dtype {m.dtype}")
    if m.shape == occ0.shape[1:]:
        m = np.broadcast_to(m, occ0.shape)
    if m.shape != occ0.shape:
        raise ValueError(f"moving must have shape {occ0.shape[1:]} or {occ0.shape}, got {m.shape}")
    if np.any(m & ~occ0):
        raise ValueError("moving marks cells that hold no grain")
    return m


def trajectory(scene: Scene, rule: Rule, *, seed: int = 0, member: int = 0, params: Optional[Mapping] = None,
               max_steps: int = 2000, every: int = 1) -> list:
    """The states of one ensemble member, step by step, until it has settled (dense backend).

    Member ``member`` of ``simulate(scene, rule, seed=seed, ...)`` follows
    exactly this trajectory (same key, same step).  Returns a list of numpy
    bool arrays ``shape``: the initial grains, then the state after every
    ``every``-th step if that step moved a grain, then the final one.  The
    run stops where :func:`simulate`'s does (the one settle loop of
    :mod:`jaxca.engine.settle`, on this one member): at the first step that
    moves no grain once the scene's lift schedule (if any) is over, or at
    ``max_steps``.  The loop runs ``every`` steps per compiled call and
    brings one frame to the host between calls.
    """
    check_scene_rule(scene, rule)
    max_steps = check_int("max_steps", max_steps)
    every = check_int("every", every, 1)
    member = check_int("member", member)
    p = resolve_params(scene, rule, params, 1)
    keys = ensemble_keys(seed, 1, start=member)
    run = dense_runner(scene, rule)
    frames = [np.asarray(scene.init)]

    def chunk_run(lattice, t, last_move, edge_hit, stop):
        return run(lattice, keys, p, t, last_move, edge_hit, stop)

    def keep(carry):  # every chunk but the last ends at a multiple of ``every``
        lattice, t, last_move, _ = carry
        if int(t) % every == 0 and int(last_move[0]) == int(t) - 1:
            frames.append(np.asarray(lattice_occ(lattice)[0]))

    lattice, *_ = run_chunks(chunk_run, (start_lattice(rule, jnp.asarray(scene.init)[None]), *start_carry(1)),
                             max_steps, every, on_chunk=keep)
    final = np.asarray(lattice_occ(lattice)[0])
    if not np.array_equal(frames[-1], final):
        frames.append(final)
    return frames
