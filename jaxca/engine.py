"""The synchronous update: propose, accept, commit (mass-exact by construction).

One step of the CA, for any rule and any lattice dimension:

1. **Propose.**  Every grain computes one proposed move from the *old*
   state (:meth:`jaxca.rules.GravityRule.propose`).  Rules only propose
   moves into vacant, non-solid cells.
2. **Accept.**  Every vacant cell accepts at most one proposer: the lowest
   acceptance rank first (a grain from straight above beats the diagonal or
   sideways ones); within a rank the proposer whose random priority drawn
   *at the target cell for that move direction* is largest wins; an exact
   tie of the 32-bit priorities goes to the lower move index.
3. **Commit.**  Each accepted grain leaves its source and fills its target.

Each target takes at most one grain and each grain makes at most one move,
so the grain count is exact.

Randomness: step ``t`` of a run with key ``k`` draws
one uint32 plane per cell from ``fold_in(fold_in(k, t), p)`` (see
:func:`step_bits`), usually a single 32-bit word per cell.  The word is cut
into fields by :func:`bit_layout`: first the grain's own coin
(``rule.coin_bits`` wide), then one 15-bit acceptance priority for each move
that shares its rank with another move.  A tie of two 15-bit priorities
(probability 2**-15 per contested cell) goes to the lower move index; that
is the only bias in the tie-break.  A run is therefore a pure function of
its key, and member ``i`` of an ensemble seeded ``s`` always uses
``fold_in(key(s), i)``, whatever the ensemble size.

The pure step is ``step(state, key, params) -> state`` from
:func:`make_step`; :func:`simulate` runs an ensemble (``vmap`` over keys and
parameters) until it has settled or hit its step cap.
"""
from __future__ import annotations

import functools
import sys
import time
from dataclasses import dataclass
from typing import Mapping, NamedTuple, Optional

import jax
import jax.numpy as jnp
import numpy as np

from jaxca.lattice import neighbour, row_index, side_edge_mask
from jaxca.rules.base import Context, GravityRule
from jaxca.scenes import Scene, check_scene_param


class State(NamedTuple):
    """CA state: ``occ`` bool ``(nz, nx[, ny])`` grains, ``t`` int32 step count."""

    occ: jnp.ndarray
    t: jnp.ndarray


PRIO_BITS = 15
"""Width of one acceptance-priority field."""


def step_bits(key, t, shape, planes):
    """The random bits of step ``t``: uint32 ``(planes, *shape)``.

    Plane ``p`` is drawn from ``fold_in(fold_in(key, t), p)`` on its own, so
    a rule with more planes sees the same first planes as one with fewer:
    the friction rule and the Moore rule share their Moore bits.
    """
    k = jax.random.fold_in(key, t)
    return jnp.stack([jax.random.bits(jax.random.fold_in(k, p), shape, jnp.uint32) for p in range(planes)])


@functools.lru_cache(maxsize=None)
def bit_layout(coin_bits: int, ranks: tuple[int, ...]):
    """Where each random field lives in a cell's words.

    Returns ``(planes, coin, prio)`` where ``coin = (plane, shift, width)``
    and ``prio[m]`` is ``(plane, shift, width)`` for a move whose rank class
    has other members, or ``None`` for a move alone in its class (it never
    needs a tie-break).  Fields never straddle two words.
    """
    fields = []
    plane, shift = 0, 0

    def alloc(width):
        nonlocal plane, shift
        if shift + width > 32:
            plane, shift = plane + 1, 0
        spec = (plane, shift, width)
        shift += width
        return spec

    coin = alloc(coin_bits)
    for r in ranks:
        fields.append(alloc(PRIO_BITS) if ranks.count(r) > 1 else None)
    return plane + 1, coin, tuple(fields)


def bit_field(bits, spec):
    """Extract ``(plane, shift, width)`` from uint32 ``bits (planes, *shape)``."""
    plane, shift, width = spec
    word = bits[plane] >> shift if shift else bits[plane]
    return word if shift + width == 32 else word & ((1 << width) - 1)


def accept(choice, moves, ranks, prio):
    """Step 2 of the update, for any dimension.

    Args:
      choice: int8 ``shape``, proposals (0 stay, m = ``moves[m-1]``).
      moves: static tuple of offsets.
      ranks: static tuple, acceptance class per move (0 served first).
      prio: per move, uint32 ``shape`` priority of move m at the target, or
        ``None`` for a move alone in its rank class.

    Returns:
      list over moves of bool ``shape`` masks: the *sources* whose proposal
      was accepted.
    """
    # incoming[m][c]: the grain at c - moves[m] proposes to move into c.
    incoming = [neighbour(choice == m + 1, tuple(-o for o in d), False) for m, d in enumerate(moves)]
    best_rank = functools.reduce(
        jnp.minimum, [jnp.where(inc, r, len(moves)) for inc, r in zip(incoming, ranks)]
    )
    eligible = [inc & (best_rank == r) for inc, r in zip(incoming, ranks)]
    best_prio = functools.reduce(
        jnp.maximum,
        [jnp.where(e, prio[m], jnp.uint32(0)) for m, e in enumerate(eligible) if prio[m] is not None],
        jnp.uint32(0),
    )
    taken = jnp.zeros_like(choice, dtype=bool)
    accepted = []
    for m, (d, e) in enumerate(zip(moves, eligible)):
        win = e & ~taken if prio[m] is None else e & (prio[m] == best_prio) & ~taken
        taken = taken | win
        accepted.append(neighbour(win, d, False))
    return accepted


def commit(occ, movers, moves):
    """Step 3: every grain in ``movers[m]`` moves by ``moves[m]``.

    ``movers`` are source masks (accepted proposers plus, for the friction
    rule, the grains of a train that follow its accepted head).  Sources are
    emptied first, then targets filled, so a train may move into cells that
    its own members vacate.
    """
    leaving = functools.reduce(jnp.logical_or, movers)
    arriving = functools.reduce(
        jnp.logical_or, [neighbour(mv, tuple(-o for o in d), False) for mv, d in zip(movers, moves)]
    )
    return (occ & ~leaving) | arriving


def _check_shape(scene: Scene, rule: GravityRule):
    if scene.ndim != rule.ndim:
        raise ValueError(f"rule {rule.name!r} is {rule.ndim}-D but scene {scene.name!r} is {scene.ndim}-D")


def make_solid_fn(scene: Scene):
    """``solid_at(t, params) -> bool array or None`` for the scene.

    ``None`` means the scene has no solid cells at all, so no solid term is
    compiled.  Only scenes with a pipe compile a lift schedule.
    """
    static = jnp.asarray(scene.solid) if scene.solid.any() else None
    if scene.pipe is None:
        return lambda t, params: static
    pipe = jnp.asarray(scene.pipe)
    rows = jnp.asarray(row_index(scene.shape), jnp.float32)

    def solid_at(t, params):
        wall = pipe & (rows >= params["lift_speed"] * t.astype(jnp.float32))
        return wall if static is None else static | wall

    return solid_at


def make_schedule_done(scene: Scene):
    """``done(t, params) -> bool``: is the solid geometry final at step t?"""
    if scene.pipe is None:
        return None
    top = float(scene.pipe_top)
    return lambda t, params: params["lift_speed"] * t.astype(jnp.float32) >= top


def make_step(scene: Scene, rule: GravityRule, with_aux: bool = False):
    """Build the pure one-step update of ``rule`` on ``scene``.

    Returns:
      ``step(state, key, params) -> state`` for one lattice; ``params`` is a
      dict of scalar arrays named by ``scene.param_names + rule.param_names``.
      ``vmap`` it over keys (an ensemble) and over params (a sweep).  With
      ``with_aux`` the step returns ``(state, aux)``, the rule's proposal
      by-products (the score-function estimator reads its log-probabilities).

    A rule with ``extra_bits > 0`` gets that many more random bits per cell
    in a plane of their own, after all others (``Context.extra``), so the
    bits of every other field are unchanged.
    """
    _check_shape(scene, rule)
    solid_at = make_solid_fn(scene)
    planes, coin_spec, prio_spec = bit_layout(rule.coin_bits, rule.ranks)
    extra_spec = None
    if getattr(rule, "extra_bits", 0):
        extra_spec = (planes, 0, rule.extra_bits)
        planes += 1
    glued = None if scene.glued is None else jnp.asarray(scene.glued)

    def step(state: State, key, params):
        occ, t = state
        bits = step_bits(key, t, occ.shape, planes)
        solid = solid_at(t, params)
        blocked = occ if solid is None else occ | solid
        extra = None if extra_spec is None else bit_field(bits, extra_spec)
        ctx = Context(occ, solid, lambda o: neighbour(blocked, o, True), bit_field(bits, coin_spec), params, glued,
                      extra)
        choice, aux = rule.propose(ctx)
        prio = [None if p is None else bit_field(bits, p) for p in prio_spec]
        movers = rule.followers(ctx, aux, accept(choice, rule.moves, rule.ranks, prio))
        new = State(commit(occ, movers, rule.moves), t + 1)
        return (new, aux) if with_aux else new

    return step


def ensemble_keys(seed: int, n: int, start: int = 0):
    """Keys of members ``start .. start + n - 1`` of an ensemble: member i uses ``fold_in(key(seed), i)``."""
    base = jax.random.key(seed)
    return jax.vmap(lambda i: jax.random.fold_in(base, i))(jnp.arange(start, start + n, dtype=jnp.uint32))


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


def _runner(scene: Scene, rule: GravityRule, stop_at_edge: bool = False):
    """Jitted chunk runner for (scene, rule); everything traced is an argument.

    One compiled runner per ``(scene, rule, stop_at_edge)``, however the
    flag is passed (the cache key is normalised here).
    """
    return _cached_runner(scene, rule, bool(stop_at_edge))


@functools.lru_cache(maxsize=64)
def _cached_runner(scene: Scene, rule: GravityRule, stop_at_edge: bool):
    step = make_step(scene, rule)
    done_fn = make_schedule_done(scene)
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
      wall_s: wall-clock seconds of the run (compile included on first use).
    """

    scene: Scene
    rule: GravityRule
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


def resolve_params(scene: Scene, rule: GravityRule, params: Optional[Mapping], n: int) -> dict:
    """Fill defaults, validate outside jit, and broadcast each param to ``(n,)``."""
    names = scene.param_names + rule.param_names
    merged = dict(scene.default_params())
    if hasattr(rule, "default_params"):
        merged.update(rule.default_params())
    for k, v in (params or {}).items():
        if k not in names:
            raise ValueError(f"unknown parameter {k!r} for scene {scene.name!r} and rule {rule.name!r}; expected {names}")
        merged[k] = v
    out = {}
    for k in names:
        try:
            v = np.asarray(merged[k], dtype=np.float64)
        except (TypeError, ValueError):
            raise ValueError(f"parameter {k!r} must be a number or an array of numbers, got {merged[k]!r}") from None
        if v.ndim > 1 or (v.ndim == 1 and v.shape[0] != n):
            raise ValueError(f"parameter {k!r} must be a scalar or have shape ({n},), got {v.shape}")
        if k in scene.param_names:
            check_scene_param(k, v)
        else:
            rule.check_param(k, v)
        if np.any(np.abs(v) > np.finfo(np.float32).max):
            raise ValueError(f"parameter {k!r} = {v} is beyond float32 range")
        out[k] = jnp.broadcast_to(jnp.asarray(v, jnp.float32), (n,))
    return out


def _as_int(name, value, minimum=0, maximum=None):
    """``value`` as an int in [minimum, maximum), or a ``ValueError``."""
    ok = isinstance(value, (int, np.integer)) and not isinstance(value, bool)
    if not ok and isinstance(value, float) and value.is_integer():
        value, ok = int(value), True
    if not ok or value < minimum or (maximum is not None and value >= maximum):
        bound = f" and < {maximum}" if maximum is not None else ""
        raise ValueError(f"{name} must be an integer >= {minimum}{bound}, got {value!r}")
    return int(value)


def member_sharding(n: int, devices=None):
    """``NamedSharding`` of a leading member axis of size ``n`` over ``devices``.

    A one-axis :class:`jax.sharding.Mesh` named ``"members"`` over the given
    devices (default: ``jax.local_devices()``).  Returns ``None`` when
    there is one device (nothing to shard) or ``n`` is not a multiple of the
    device count (callers pad first, see :func:`simulate`).
    """
    devices = list(jax.local_devices() if devices is None else devices)
    if len(devices) < 2 or n % len(devices):
        return None
    mesh = jax.sharding.Mesh(np.array(devices), ("members",))
    return jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec("members"))


def _pad_members(a, n_to):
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


def _place(arrays, n, devices):
    """Pad every array's member axis to a multiple of the device count and shard it (or put it on the one device)."""
    devs = check_devices(devices)
    n_to = -(-n // len(devs)) * len(devs)
    sharding = member_sharding(n_to, devs)
    out = []
    for a in arrays:
        a = _pad_members(a, n_to)
        out.append(jax.device_put(a, sharding if sharding is not None else devs[0]))
    return out


def _loop(run, carry, max_steps, chunk, progress, t_index=1, active_index=4):
    """Call a chunk runner until it reports no activity or ``max_steps``."""
    active = True
    while active and int(carry[t_index]) < max_steps:
        stop = min(int(carry[t_index]) + chunk, int(max_steps))
        carry = run(*carry, jnp.int32(stop))
        active = bool(carry[active_index])
        carry = carry[:active_index]
        if progress:
            print(f"\r  step {int(carry[t_index])}/{max_steps}{'' if active else ' (settled)'}", end="",
                  file=sys.stderr, flush=True)
    if progress:
        print(file=sys.stderr)
    return carry


BACKENDS = ("dense", "packed")


def simulate(
    scene: Scene,
    rule: GravityRule,
    *,
    seeds: int = 1,
    seed: int = 0,
    keys=None,
    params: Optional[Mapping] = None,
    init=None,
    max_steps: int = 2000,
    chunk: int = 256,
    progress: bool = False,
    backend: str = "dense",
    devices=None,
    member_offset: int = 0,
    stop_at_edge: bool = False,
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
      max_steps: step cap (>= 0).
      chunk: steps per compiled call; progress is printed between chunks.
      progress: print progress to stderr.
      backend: ``"dense"`` (any rule; one bool per cell and member; the
        random stream of :func:`step_bits`) or ``"packed"`` (gravity rules
        only, 32 members per uint32 word, much faster on large
        ensembles: 30x the dense backend and 16x batched NumPy at 1024
        seeds on this CPU; its own random stream, see :mod:`jaxca.packed`).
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
    """
    _check_shape(scene, rule)
    if stop_at_edge and backend != "dense":
        raise ValueError("stop_at_edge applies to the dense backend")
    if backend not in BACKENDS:
        raise ValueError(f"backend must be one of {BACKENDS}, got {backend!r}")
    if backend == "packed":
        from jaxca import packed

        if not packed.supports(rule):
            raise ValueError(f"rule {rule.name!r} cannot run on the packed backend (gravity rules only); "
                             "use backend='dense'")
        if keys is not None:
            raise ValueError("the packed backend derives its keys from seed; pass seed and seeds, not keys")
    member_offset = _as_int("member_offset", member_offset, 0, 2**32)
    if backend == "packed" and member_offset % 32:
        raise ValueError(f"member_offset must be a multiple of 32 on the packed backend, got {member_offset}")
    if keys is None:
        seeds = _as_int("seeds", seeds, 1)
        seed = _as_int("seed", seed, 0, 2**32)  # keys are 32-bit: larger seeds would alias
        n = seeds
        if member_offset + n > 2**32:
            raise ValueError("member_offset + seeds must be at most 2**32 (member indices are 32-bit)")
    elif member_offset:
        raise ValueError("member_offset applies to seed and seeds, not to explicit keys")
    else:
        n = keys.shape[0]
    max_steps = _as_int("max_steps", max_steps, 0, 2**31 - 1)
    chunk = _as_int("chunk", chunk, 1)
    occ0 = np.asarray(scene.init if init is None else init, dtype=bool)
    if occ0.shape == scene.shape:
        occ0 = np.broadcast_to(occ0, (n, *scene.shape))
    if occ0.shape != (n, *scene.shape):
        raise ValueError(f"init must have shape {scene.shape} or {(n, *scene.shape)}, got {occ0.shape}")
    if np.any(occ0 & scene.solid) or (scene.pipe is not None and np.any(occ0 & scene.pipe)):
        raise ValueError("initial grains overlap solid cells")
    p = resolve_params(scene, rule, params, n)

    t0 = time.perf_counter()
    if backend == "packed":
        occ, steps, last_move, edge_hit = _simulate_packed(scene, rule, seed, n, occ0, p, max_steps, chunk,
                                                           progress, devices, member_offset // 32)
    else:
        if keys is None:
            keys = ensemble_keys(seed, n, member_offset)
        occ, keys_, *pp = _place([occ0, keys] + [p[k] for k in sorted(p)], n, devices)
        p_ = dict(zip(sorted(p), pp))
        m = occ.shape[0]
        carry = (occ, *start_carry(m))
        run = _runner(scene, rule, stop_at_edge)

        def chunk_run(occ, t, last_move, edge_hit, stop):
            return run(occ, keys_, p_, t, last_move, edge_hit, stop)

        occ, t, last_move, edge_hit = _loop(chunk_run, carry, max_steps, chunk, progress, active_index=4)
        occ = np.asarray(jax.block_until_ready(occ))[:n]
        steps, last_move, edge_hit = int(t), np.asarray(last_move)[:n], np.asarray(edge_hit)[:n]
    wall = time.perf_counter() - t0
    spatial = tuple(range(1, scene.ndim + 1))
    if scene.pipe is not None:
        done = np.asarray(p["lift_speed"]) * np.float32(max(steps - 1, 0)) >= scene.pipe_top
    else:
        done = np.ones(n, bool)
    settled = (steps > 0) & (last_move < steps - 1) & done
    return Result(
        scene=scene, rule=rule, occ=occ, steps=steps,
        settle_step=last_move + 1, settled=settled,
        edge_hit=edge_hit, mass0=occ0.sum(axis=spatial),
        mass=occ.sum(axis=spatial), params={k: np.asarray(v) for k, v in p.items()},
        wall_s=wall,
    )


def trajectory(scene: Scene, rule: GravityRule, *, seed: int = 0, member: int = 0, params: Optional[Mapping] = None,
               max_steps: int = 2000, every: int = 1) -> list:
    """The states of one ensemble member, step by step, until it has settled (dense backend).

    Member ``member`` of ``simulate(scene, rule, seed=seed, ...)`` follows
    exactly this trajectory (same key, same step).  Returns a list of numpy
    bool arrays ``shape``: the initial grains, then every ``every``-th state,
    then the final one.  The run stops at the first step that moves no grain
    once the scene's lift schedule (if any) is over, or at ``max_steps``.
    """
    _check_shape(scene, rule)
    max_steps = _as_int("max_steps", max_steps)
    every = _as_int("every", every, 1)
    member = _as_int("member", member)
    p = {k: v[0] for k, v in resolve_params(scene, rule, params, 1).items()}
    key = ensemble_keys(seed, 1, start=member)[0]
    step = jax.jit(make_step(scene, rule))
    done = make_schedule_done(scene)
    state = State(jnp.asarray(scene.init), jnp.int32(0))
    frames = [np.asarray(scene.init)]
    for t in range(max_steps):
        new = step(state, key, p)
        moved = bool(jnp.any(new.occ != state.occ))
        state = new
        if moved and (t + 1) % every == 0:
            frames.append(np.asarray(state.occ))
        if not moved and (done is None or bool(done(state.t, p))):
            break
    if not np.array_equal(frames[-1], np.asarray(state.occ)):
        frames.append(np.asarray(state.occ))
    return frames


def _simulate_packed(scene, rule, seed, n, occ0, p, max_steps, chunk, progress, devices, first_group=0):
    """The packed backend of :func:`simulate`: returns ``(occ, steps, last_move, edge_hit)`` per member."""
    from jaxca import packed

    scalar = {}
    for k, v in p.items():
        v = np.asarray(v)
        if not np.all(v == v[0]):
            raise ValueError(f"the packed backend needs one value of {k!r} for the whole ensemble "
                             "(its 32 members per word share the geometry); use backend='dense' for a sweep")
        scalar[k] = jnp.float32(v[0])
    g = packed.n_groups(n)
    words, gkeys = _place([packed.pack(occ0), packed.group_keys(seed, g, first_group)], g, devices)
    m = words.shape[0]
    run = packed.packed_runner(scene, rule)
    carry = (words, *packed.start_carry(m))

    def chunk_run(words, t, last_move, edge_hit, stop):
        return run(words, gkeys, scalar, t, last_move, edge_hit, stop)

    words, t, last_move, edge_hit = _loop(chunk_run, carry, max_steps, chunk, progress)
    words = np.asarray(jax.block_until_ready(words))[:g]
    occ = packed.unpack(words, n)
    last_move = np.asarray(last_move)[:g].reshape(-1)[:n]
    edge_hit = np.asarray(edge_hit)[:g].reshape(-1)[:n]
    return occ, int(t), last_move, edge_hit
