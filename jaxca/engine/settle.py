"""Running to rest: the settle loop, the dense chunk runner, and the host loop that drives chunks.

A run advances every member in lockstep until no member moved in a step
and the scene's solid geometry is final (:meth:`jaxca.scenes.Scene.schedule_done`),
or until its step cap.  That decision is made in one place,
:func:`settle_loop`, for both backends and for :func:`jaxca.engine.trajectory`;
:func:`settled_members` reads the same test back per member when a run ends.

The loop's carry is ``(state, t, last_move, edge_hit)``: the members'
lattices (dense: bool ``(B, *shape)``; packed: uint32 ``(G, *shape)``), the
int32 step count, and per member the int32 step of its last move (-1 before
any) and a bool "a grain reached a side edge".  A compiled chunk runner
returns that carry plus ``active``; :func:`run_chunks` calls it on the host,
``chunk`` steps at a time, until it is inactive or at ``max_steps``.
"""
from __future__ import annotations

import functools
import sys

import jax
import jax.numpy as jnp
import numpy as np

from jaxca.engine.devices import commit_like
from jaxca.engine.step import State, make_step
from jaxca.lattice import side_edge_mask
from jaxca.rules.base import GravityRule
from jaxca.scenes import Scene


def start_carry(m: int):
    """``(t, last_move, edge_hit)`` at the start of a run of ``m`` members (the runner's loop state)."""
    return jnp.int32(0), jnp.full((m,), -1, jnp.int32), jnp.zeros((m,), bool)


def settle_loop(advance, moved_of, edge_of, schedule_active=None, stop_at_edge=False):
    """The chunk runner's loop, shared by both backends.

    ``loop(state, t, last_move, edge_hit, t_stop)`` applies ``advance(state,
    t) -> state`` until ``t_stop`` or until no member moved in a step (and
    ``schedule_active(t)``, if given, is false: the pipe is gone).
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
            active = jnp.any(moved & ~edge_hit) if stop_at_edge else jnp.any(moved)
            if schedule_active is not None:
                active = active | schedule_active(t)
            return new, t + 1, jnp.where(moved, t, last_move), edge_hit, active

        return jax.lax.while_loop(cond, body, (state, t, last_move, edge_hit, jnp.array(True)))

    return loop


def settled_members(scene: Scene, params, steps: int, last_move) -> np.ndarray:
    """bool ``(B,)``: which members had settled when a run of ``steps`` steps ended.

    A member has settled when it made no move in the last step run
    (``last_move < steps - 1``) and the scene's geometry was final at that
    step (:meth:`jaxca.scenes.Scene.schedule_done` with its own ``params``,
    float32 ``(B,)``), the same test by which :func:`settle_loop` stops.
    """
    last_move = np.asarray(last_move)
    done_fn = scene.schedule_done()
    if done_fn is None:
        done = np.ones(last_move.shape, bool)
    else:
        done = np.asarray(jax.vmap(done_fn, in_axes=(None, 0))(jnp.int32(max(steps - 1, 0)), params))
    return (steps > 0) & (last_move < steps - 1) & done


def dense_runner(scene: Scene, rule: GravityRule, stop_at_edge: bool = False):
    """Jitted chunk runner of the dense backend for (scene, rule); everything traced is an argument.

    ``run(occ, keys, params, t, last_move, edge_hit, t_stop)`` with ``occ``
    bool ``(B, *shape)``, ``keys`` ``(B,)``, each param float32 ``(B,)``;
    returns the carry and ``active`` (see :func:`settle_loop`).  One
    compiled runner per ``(scene, rule, stop_at_edge)``, however the flag is
    passed (the cache key is normalised here).
    """
    return _cached_dense_runner(scene, rule, bool(stop_at_edge))


@functools.lru_cache(maxsize=64)
def _cached_dense_runner(scene: Scene, rule: GravityRule, stop_at_edge: bool):
    step = make_step(scene, rule)
    done_fn = scene.schedule_done()
    edge = jnp.asarray(side_edge_mask(scene.shape) & ~scene.solid)
    spatial = tuple(range(1, scene.ndim + 1))
    vstep = jax.vmap(step, in_axes=(State(0, None), 0, 0))

    def run(occ, keys, params, t, last_move, edge_hit, t_stop):
        schedule = None
        if done_fn is not None:
            schedule = lambda t: ~jnp.all(jax.vmap(done_fn, in_axes=(None, 0))(t, params))  # noqa: E731
        loop = settle_loop(lambda occ, t: vstep(State(occ, t), keys, params).occ,
                           lambda new, old: jnp.any(new != old, axis=spatial),
                           lambda new: jnp.any(new & edge, axis=spatial), schedule, stop_at_edge)
        return loop(occ, t, last_move, edge_hit, t_stop)

    return jax.jit(run)


def run_chunks(run, carry, max_steps, chunk, progress=False, on_chunk=None):
    """Call a chunk runner until it reports no activity or ``max_steps``; returns the final carry.

    ``run(state, t, last_move, edge_hit, t_stop)`` is a compiled chunk of
    :func:`settle_loop`; each call runs at most ``chunk`` more steps (and
    not past ``max_steps``).  ``on_chunk(carry)``, if given, sees the carry
    after every call (:func:`jaxca.engine.trajectory` takes its frames
    there).  With ``progress`` the step count is printed to stderr.
    """
    carry = tuple(commit_like(carry, carry[0]))  # one compilation for the first and later chunks
    active = True
    while active and int(carry[1]) < max_steps:
        stop = min(int(carry[1]) + chunk, int(max_steps))
        *carry, active = run(*carry, jnp.int32(stop))
        active = bool(active)
        if on_chunk is not None:
            on_chunk(carry)
        if progress:
            print(f"\r  step {int(carry[1])}/{max_steps}{'' if active else ' (settled)'}", end="",
                  file=sys.stderr, flush=True)
    if progress:
        print(file=sys.stderr)
    return tuple(carry)
