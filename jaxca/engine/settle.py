"""Running to rest: the settle loop, the dense chunk runner, and the host loop that drives chunks.

A run advances every member in lockstep until no member moved in a step
and the scene's solid geometry is final (:meth:`jaxca.scenes.Scene.schedule_done`),
or until its step cap.  That decision is made in one place,
:func:`settle_loop`, for both backends and for :func:`jaxca.engine.trajectory`;
:func:`settled_members` reads the same test back per member when a run ends.

The loop's carry is ``(state, t, last_move, edge_hit)``: the members'
lattices (dense: bool ``(B, *shape)``, or for a rule that tracks motion the
pair ``(occ, moving)`` of such planes, :attr:`jaxca.engine.State.moving`;
packed: uint32 ``(G, *shape)``), the int32 step count, and per member the int32 step of its last move (-1 before
any) and a bool "a grain reached a side edge".  A compiled chunk runner
returns that carry plus ``active``; :func:`run_chunks` calls it on the host,
``chunk`` steps at a time, until it is inactive or at ``max_steps``.

**Only the layers that hold grains** (:func:`run_to_rest`).  No rule moves a
grain up, so once the pipe is gone the ensemble's highest grain never
rises again, and the layers above it stay empty for the rest of the run.
An empty layer hands no load down and proposes no move, and the random
bits of the lower layers are a prefix of the full lattice's (counter-based
threefry), so a step of the lower part of the scene
(:meth:`jaxca.scenes.Scene.lower`) is the full step bit for bit.  The runner
therefore drops the empty top layers, on a fixed ladder: a run of ``H``
layers drops to ``floor(CROP_FRACTION * H)`` once every grain lies below
that, as long as the rung keeps ``CROP_MIN_LAYERS`` layers and
``CROP_MIN_CELLS`` cells.  The 3D rice pipe's 14 layers become 10 at about
step 50 of 115, and no rung follows (7 < 8): one more compilation per
ensemble size, which the command lines' compilation cache keeps
(:mod:`jaxca.compile_cache`).
"""
from __future__ import annotations

import functools
import sys

import jax
import jax.numpy as jnp
import numpy as np

from jaxca.engine.devices import commit_like
from jaxca.engine.step import State, make_step, site_bits, step_bits
from jaxca.lattice import side_edge_mask
from jaxca.rules.base import Rule
from jaxca.scenes import Scene


def start_carry(m: int):
    """``(t, last_move, edge_hit)`` at the start of a run of ``m`` members (the runner's loop state)."""
    return jnp.int32(0), jnp.full((m,), -1, jnp.int32), jnp.zeros((m,), bool)


def quiet_steps(rule: Rule) -> int:
    """How many steps in a row without a move make a member settled: 1, or 2 for a rule that tracks motion.

    A step that moves nothing is a fixed point of a rule whose step depends
    on the grains alone.  With dynamic friction it was run with the grains
    that arrived the step before held by the dynamic coefficients; the next
    step holds every grain by the static ones, and that can start a move
    the first one did not (a train cancelled by an opposite one, squeezed,
    is not cancelled once the opposite one holds).  A second step without a
    move starts from an empty moving plane, and is a fixed point.
    """
    return 2 if rule.tracks_motion else 1


def settle_loop(advance, moved_of, edge_of, schedule_active=None, stop_at_edge=False, quiet=1):
    """The chunk runner's loop, shared by both backends.

    ``loop(state, t, last_move, edge_hit, t_stop)`` applies ``advance(state,
    t) -> state`` until ``t_stop`` or until no member moved in the last
    ``quiet`` steps (:func:`quiet_steps`; and ``schedule_active(t)``, if
    given, is false: the pipe is gone).
    ``moved_of(new, old)`` and ``edge_of(new)`` give one bool per member, in
    the shape of ``last_move`` and ``edge_hit``.  With ``stop_at_edge`` a
    member that has reached the domain's edge no longer keeps the ensemble
    running (its crest is flagged unreliable anyway).  Returns the carry and
    whether the ensemble was still active.
    """

    def loop(state, t, last_move, edge_hit, t_stop):
        def cond(c):
            return (c[1] < t_stop) & c[4]

        def body(c):
            old, t, last_move, edge_hit, _ = c
            new = advance(old, t)
            moved = moved_of(new, old)
            edge_hit = edge_hit | edge_of(new)
            last_move = jnp.where(moved, t, last_move)
            busy = t - last_move < quiet  # moved in one of the last ``quiet`` steps
            active = jnp.any(busy & ~edge_hit) if stop_at_edge else jnp.any(busy)
            if schedule_active is not None:
                active = active | schedule_active(t)
            return new, t + 1, last_move, edge_hit, active

        return jax.lax.while_loop(cond, body, (state, t, last_move, edge_hit, jnp.array(True)))

    return loop


def settled_members(scene: Scene, params, steps: int, last_move, quiet: int = 1) -> np.ndarray:
    """bool ``(B,)``: which members had settled when a run of ``steps`` steps ended.

    A member has settled when it made no move in the last ``quiet`` steps
    run (``last_move < steps - quiet``, :func:`quiet_steps`) and the scene's
    geometry was final at the last step (:meth:`jaxca.scenes.Scene.schedule_done`
    with its own ``params``, float32 ``(B,)``), the same test by which
    :func:`settle_loop` stops.
    """
    last_move = np.asarray(last_move)
    done_fn = scene.schedule_done()
    if done_fn is None:
        done = np.ones(last_move.shape, bool)
    else:
        done = np.asarray(jax.vmap(done_fn, in_axes=(None, 0))(jnp.int32(max(steps - 1, 0)), params))
    return (steps >= quiet) & (last_move < steps - quiet) & done


def lattice_occ(lattice):
    """The grains of a dense runner's lattice state: ``occ`` itself, or the first of ``(occ, moving)``."""
    return lattice[0] if isinstance(lattice, tuple) else lattice


def start_lattice(rule: Rule, occ, moving=None):
    """A dense runner's lattice state for ``occ`` bool ``(B, *shape)``: ``occ``, or ``(occ, moving)``.

    For a rule that tracks motion the second plane is ``moving`` (default:
    every grain at rest); for every other rule ``moving`` must be ``None``.
    """
    if not rule.tracks_motion:
        return occ
    return occ, jnp.zeros_like(occ) if moving is None else moving


def dense_runner(scene: Scene, rule: Rule, stop_at_edge: bool = False):
    """Jitted chunk runner of the dense backend for (scene, rule); everything traced is an argument.

    ``run(lattice, keys, params, t, last_move, edge_hit, t_stop)`` with
    ``lattice`` bool ``(B, *shape)`` (or ``(occ, moving)``, two such planes,
    for a rule that tracks motion: :func:`start_lattice`), ``keys``
    ``(B,)``, each param float32 ``(B,)``; returns the carry and ``active``
    (see :func:`settle_loop`).  One
    compiled runner per ``(scene, rule, stop_at_edge)``, however the flag is
    passed (the cache key is normalised here).
    """
    return _cached_dense_runner(scene, rule, bool(stop_at_edge))


@functools.lru_cache(maxsize=64)
def _cached_dense_runner(scene: Scene, rule: Rule, stop_at_edge: bool):
    step = make_step(scene, rule)
    done_fn = scene.schedule_done()
    edge = jnp.asarray(side_edge_mask(scene.shape) & ~scene.solid)
    spatial = tuple(range(1, scene.ndim + 1))
    motion = rule.tracks_motion
    vstep = jax.vmap(step, in_axes=(State(0, None, 0 if motion else None), 0, 0))

    def run(lattice, keys, params, t, last_move, edge_hit, t_stop):
        schedule = None
        if done_fn is not None:
            schedule = lambda t: ~jnp.all(jax.vmap(done_fn, in_axes=(None, 0))(t, params))  # noqa: E731

        def advance(lat, t):
            if motion:
                new = vstep(State(lat[0], t, lat[1]), keys, params)
                return new.occ, new.moving
            return vstep(State(lat, t), keys, params).occ

        loop = settle_loop(advance, lambda new, old: jnp.any(lattice_occ(new) != lattice_occ(old), axis=spatial),
                           lambda new: jnp.any(lattice_occ(new) & edge, axis=spatial), schedule, stop_at_edge,
                           quiet_steps(rule))
        return loop(lattice, t, last_move, edge_hit, t_stop)

    return jax.jit(run)


CROP_MIN_LAYERS = 8
"""Lattices lower than this are never cropped (little to gain for a compilation)."""

CROP_MIN_CELLS = 16384
"""Lattices of fewer cells are never cropped: a cropped runner is one more compilation (seconds for the 3D
friction rule), which only a large lattice's steps repay (the 3D scenes, not the 2D sections)."""

CROP_FRACTION = 0.75
"""The crop ladder: a run of ``H`` layers drops to ``floor(CROP_FRACTION * H)`` once every grain lies below that.
Fixed rungs, whatever the grains do: one compiled runner per rung and ensemble size (14 -> 10 for the 3D pipe)."""

CROP_EVERY = 16
"""Steps between two looks at the grains' height while a crop may still come."""


def next_rung(scene: Scene, keys=None) -> int:
    """The layer count a run of ``scene`` may drop to next, or 0 if it may not crop (module docstring).

    The rung is ``floor(CROP_FRACTION * nz)``; it must keep at least
    ``CROP_MIN_LAYERS`` layers and ``CROP_MIN_CELLS`` cells, and the random
    bits of ``keys``' generator (default: JAX's default) must be prefixes
    (:func:`bits_are_prefixes`).
    """
    rung = int(CROP_FRACTION * scene.shape[0])
    cells = rung * int(np.prod(scene.shape[1:]))
    return rung if rung >= CROP_MIN_LAYERS and cells >= CROP_MIN_CELLS and bits_are_prefixes(keys) else 0


@functools.lru_cache(maxsize=None)
def _prefix_check(impl: str, partitionable: bool) -> bool:
    key = jax.random.key(12345, impl=impl)
    full, low = (4, 3, 2), (2, 3, 2)
    steps = [np.asarray(step_bits(key, jnp.int32(7), shape, 2)) for shape in (full, low)]
    sites = [np.asarray(site_bits(key, shape)) for shape in (full, low)]
    return bool(np.array_equal(steps[0][:, :2], steps[1]) and np.array_equal(sites[0][:2], sites[1]))


def bits_are_prefixes(keys=None) -> bool:
    """Whether the lower layers' step and site bits equal the first layers of the full lattice's.

    True for JAX's counter-based threefry (``jax_threefry_partitionable``,
    the default), which is what makes a cropped step exact; checked once
    per generator (that of typed ``keys``, else JAX's default) on a small
    lattice with the engine's own :func:`jaxca.engine.step.step_bits` and
    ``site_bits``, so that a generator, or a JAX, that draws bits otherwise
    never crops.
    """
    try:
        impl = str(jax.random.key_impl(keys)) if keys is not None else jax.config.jax_default_prng_impl
    except (TypeError, ValueError):  # raw uint32 keys: the default generator's
        impl = jax.config.jax_default_prng_impl
    return _prefix_check(impl, bool(jax.config.jax_threefry_partitionable))


def _height(occ) -> int:
    """Layers up to the ensemble's highest grain (0 if there is none): ``occ`` bool ``(B, nz, ...)``."""
    rows = np.asarray(jnp.any(occ, axis=(0,) + tuple(range(2, occ.ndim))))
    return int(np.nonzero(rows)[0].max()) + 1 if rows.any() else 0


def run_to_rest(scene: Scene, rule: Rule, stop_at_edge, lattice, keys, params, max_steps, chunk,
                progress=False, crop=True):
    """Run a placed dense ensemble to rest: ``(occ, t, last_move, edge_hit, heights)``, ``occ`` as numpy.

    The dense runner of ``scene`` in calls of ``chunk`` steps (module
    docstring), dropping the empty top layers as the grains sink when
    ``crop`` and :func:`next_rung` allow (then it looks every
    ``CROP_EVERY`` steps).  ``lattice`` bool ``(B, *scene.shape)`` (or
    ``(occ, moving)``, :func:`start_lattice`) and ``keys``, ``params``
    ``(B,)`` placed on the devices; the returned ``occ`` has the full
    height again.  ``heights`` lists the layer counts
    run, the full height first.  The result is the uncropped run's bit for
    bit (``tests/test_crop.py``).
    """
    full = scene.shape[0]
    done_fn = scene.schedule_done()
    heights = [full]
    part, rung = scene, next_rung(scene, keys) if crop else 0
    run = dense_runner(scene, rule, stop_at_edge)
    carry = _committed((lattice, *start_carry(lattice_occ(lattice).shape[0])))
    active = True
    while active and int(carry[1]) < max_steps:
        stop = min(int(carry[1]) + (min(chunk, CROP_EVERY) if rung else chunk), int(max_steps))
        *carry, active = run(carry[0], keys, params, *carry[1:], jnp.int32(stop))
        active = bool(active)
        if progress:
            _show_progress(carry, max_steps, active)
        if rung and active and _height(lattice_occ(carry[0])) <= rung and (done_fn is None or bool(np.all(np.asarray(
                jax.vmap(done_fn, in_axes=(None, 0))(carry[1], params))))):
            part = scene.lower(rung)
            heights.append(rung)
            carry[0] = jax.tree.map(lambda a: a[:, :rung], carry[0])
            run, rung = dense_runner(part, rule, stop_at_edge), next_rung(part, keys)
    if progress:
        print(file=sys.stderr)
    occ = np.asarray(jax.block_until_ready(lattice_occ(carry[0])))
    if occ.shape[1] < full:
        occ = np.concatenate([occ, np.zeros((occ.shape[0], full - occ.shape[1]) + occ.shape[2:], bool)], axis=1)
    return (occ, *carry[1:], heights)


def _committed(carry):
    """A runner's carry committed to its lattice's devices (:func:`jaxca.engine.devices.commit_like`).

    The first chunk's step count and flags are made fresh, later chunks get
    the previous call's outputs: committing both alike keeps one compilation
    for every call.  The lattice may be a pair of planes (:func:`start_lattice`).
    """
    leaves, tree = jax.tree.flatten(carry)
    return tuple(jax.tree.unflatten(tree, commit_like(leaves, lattice_occ(carry[0]))))


def _show_progress(carry, max_steps, active):
    print(f"\r  step {int(carry[1])}/{max_steps}{'' if active else ' (settled)'}", end="", file=sys.stderr, flush=True)


def run_chunks(run, carry, max_steps, chunk, progress=False, on_chunk=None):
    """Call a chunk runner until it reports no activity or ``max_steps``; returns the final carry.

    ``run(state, t, last_move, edge_hit, t_stop)`` is a compiled chunk of
    :func:`settle_loop`; each call runs at most ``chunk`` more steps (and
    not past ``max_steps``).  ``on_chunk(carry)``, if given, sees the carry
    after every call (:func:`jaxca.engine.trajectory` takes its frames
    there).  With ``progress`` the step count is printed to stderr.
    """
    carry = _committed(carry)
    active = True
    while active and int(carry[1]) < max_steps:
        stop = min(int(carry[1]) + chunk, int(max_steps))
        *carry, active = run(*carry, jnp.int32(stop))
        active = bool(active)
        if on_chunk is not None:
            on_chunk(carry)
        if progress:
            _show_progress(carry, max_steps, active)
    if progress:
        print(file=sys.stderr)
    return tuple(carry)
