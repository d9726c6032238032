"""NumPy implementations batched over seeds: the benchmark's baselines.

What a careful NumPy user would write without jaxca: bool arrays
``(B, nz, nx)``, one vectorised expression per rule row, all members of an
ensemble in one array (docs/performance.md compares it with a loop over
seeds and with jaxca).
:mod:`jaxca.bench` times jaxca against these, in the same run.

They are also independent implementations for the tests:

* :func:`moore_step` follows Table 2 with the packed backend's coin
  convention (:mod:`jaxca.engine.packed`), so from the same coins it must equal a
  packed step bit for bit;
* :func:`friction_step` is the friction rule (:mod:`jaxca.rules.friction`,
  :mod:`jaxca.forces`) written again in NumPy, row by row, from the same
  random bit planes as the dense engine, so it must equal
  ``make_step(scene, FRICTION)`` bit for bit;
* :func:`moore3d_step` and :func:`friction3d_step` are the 3D Moore and
  friction rules (:mod:`jaxca.rules.moore3d`, :mod:`jaxca.rules.friction`,
  :mod:`jaxca.forces`) on bool ``(B, nz, nx, ny)``: the 2D helpers run
  unchanged on every x-line and y-line of a layer (reshaped into rows; the
  carries' input D - mu N is rounded once, as XLA's fused multiply-add
  rounds it, see :func:`_fms`), so
  from the engine's bit planes they equal ``make_step(scene, MOORE3D)`` and
  ``make_step(scene, FRICTION3D)`` bit for bit.

Shapes: ``occ`` bool ``(B, nz, nx)``; ``solid`` bool ``(nz, nx)`` shared by
the ensemble; axis 1 counts rows up from the floor (3D: ``(B, nz, nx, ny)``
and ``(nz, nx, ny)``).
"""
from __future__ import annotations

import functools

import numpy as np

from jaxca.forces import PUSH_K
from jaxca.rules.friction import CARRY_TOL, FRICTION


def _shift_nd(a, offset, fill):
    """``b[..., c] = a[..., c + offset]`` over the last ``len(offset)`` axes, ``fill`` outside (batched)."""
    out = np.full_like(a, fill)
    src, dst = [], []
    for o, n in zip(offset, a.shape[a.ndim - len(offset):]):
        src.append(slice(o, n) if o >= 0 else slice(0, n + o))
        dst.append(slice(0, n - o) if o >= 0 else slice(-o, n))
    out[(Ellipsis, *dst)] = a[(Ellipsis, *src)]
    return out


def _shift(a, dz, dx, fill):
    """``b[..., z, x] = a[..., z + dz, x + dx]``, ``fill`` outside (2D lattice, batched)."""
    return _shift_nd(a, (dz, dx), fill)


def _accept(choice, moves, ranks, prio):
    """Engine step 2 (:func:`jaxca.engine.accept`) for B lattices: accepted source masks per move.

    Lowest rank first, then the largest priority drawn at the target, then the lower move index.
    """
    incoming = [_shift_nd(choice == m + 1, tuple(-o for o in d), False) for m, d in enumerate(moves)]
    best_rank = np.full(choice.shape, len(moves))
    for inc, r in zip(incoming, ranks):
        best_rank = np.minimum(best_rank, np.where(inc, r, len(moves)))
    eligible = [inc & (best_rank == r) for inc, r in zip(incoming, ranks)]
    best_prio = np.zeros(choice.shape, np.uint32)
    for e, pr in zip(eligible, prio):
        if pr is not None:
            best_prio = np.maximum(best_prio, np.where(e, pr, np.uint32(0)))
    taken = np.zeros(choice.shape, bool)
    accepted = []
    for m, (d, e) in enumerate(zip(moves, eligible)):
        win = e & ~taken if prio[m] is None else e & (prio[m] == best_prio) & ~taken
        taken |= win
        accepted.append(_shift_nd(win, d, False))
    return accepted


def _commit(occ, movers, moves):
    """The new grains and the cells a grain arrived in (the next step's moving grains)."""
    leaving = np.zeros(occ.shape, bool)
    arriving = np.zeros(occ.shape, bool)
    for mv, d in zip(movers, moves):
        leaving |= mv
        arriving |= _shift_nd(mv, tuple(-o for o in d), False)
    return (occ & ~leaving) | arriving, arriving


def _coefficient(static, dynamic, moving, z, axes):
    """A contact's coefficient at layer ``z``: per member ``(B, 1...)``, or per cell where grains are in motion.

    ``static``, ``dynamic``: float ``(B,)`` (``dynamic`` ``None``: static friction only); ``moving``: bool
    ``(B, nz, ...)`` or ``None``; ``axes``: the number of horizontal axes.
    """
    f32 = np.float32
    s = f32(static).reshape((-1,) + (1,) * axes)
    if moving is None or dynamic is None:
        return s
    return np.where(moving[:, z], f32(dynamic).reshape((-1,) + (1,) * axes), s)


# --------------------------------------------------------------------------- Moore (Table 2)


def _moore_masks(occ, blocked, coin):
    """Table 2 rows as bool masks ``(down, lower_left, lower_right)`` of B lattices."""
    below, dl, dr = _shift(blocked, -1, 0, True), _shift(blocked, -1, -1, True), _shift(blocked, -1, 1, True)
    left, right = _shift(blocked, 0, -1, True), _shift(blocked, 0, 1, True)
    side = occ & below
    prefer_left = (right & ~left) | ((left == right) & coin)
    return occ & ~below, side & ~dl & (dr | prefer_left), side & ~dr & (dl | ~prefer_left)


def moore_step(occ, solid, coin):
    """One synchronous Moore step of B members.

    Args:
      occ: bool ``(B, nz, nx)``.
      solid: bool ``(nz, nx)`` or ``None``.
      coin: bool ``(B, nz, nx)``: a grain's row-2 coin, and at a vacant cell
        the tie-break between its lower-left (heads) and lower-right movers.
    """
    down, go_left, go_right = _moore_masks(occ, occ if solid is None else occ | solid, coin)
    in_down = _shift(down, 1, 0, False)
    in_left = _shift(go_left, 1, 1, False) & ~in_down
    in_right = _shift(go_right, 1, -1, False) & ~in_down
    win_left = in_left & (~in_right | coin)
    win_right = in_right & (~in_left | ~coin)
    leaving = down | _shift(win_left, -1, -1, False) | _shift(win_right, -1, 1, False)
    return (occ & ~leaving) | in_down | win_left | win_right


def moore_run(init, solid, steps, rng):
    """``steps`` Moore steps of the ensemble ``init`` (bool ``(B, nz, nx)``), coins from ``rng``.

    Stops early once no member moved in a step, as jaxca does.  Returns
    ``(occ, steps_run)``.
    """
    occ = np.array(init, bool)
    for t in range(steps):
        coin = rng.integers(0, 2, size=occ.shape, dtype=np.uint8).view(bool)
        new = moore_step(occ, solid, coin)
        if np.array_equal(new, occ):
            return new, t + 1
        occ = new
    return occ, steps


# --------------------------------------------------------------------------- friction (Section 4)


def _lindley(a, member):
    """c(x) = max(0, c(x-1) + a(x)) along the last axis, 0 where ~member (loop over x)."""
    out = np.zeros_like(a)
    c = np.zeros(a.shape[:-1], a.dtype)
    for x in range(a.shape[-1]):
        c = np.where(member[..., x], np.maximum(c + a[..., x], 0), 0)
        out[..., x] = c
    return out


def _sx(a, d, fill):
    """``b[..., x] = a[..., x + d]`` along the last axis."""
    return _shift(a[..., None, :], 0, d, fill)[..., 0, :]


def step_slope(blocked_row, grain_below, blocked_below):
    """tan(beta) of the step under each grain of a row, ``(B, nx)``: :func:`jaxca.forces.step_slopes` along one axis."""
    b, nx = blocked_row.shape
    idx = np.broadcast_to(np.arange(nx), (b, nx))
    nf_r = np.minimum.accumulate(np.where(grain_below, nx, idx)[:, ::-1], axis=1)[:, ::-1]
    vac = np.concatenate([~blocked_below, np.zeros((b, 1), bool)], axis=1)
    drop_r = np.take_along_axis(vac, nf_r, axis=1)
    nf_l = np.maximum.accumulate(np.where(grain_below, -1, idx), axis=1)
    vac_l = np.concatenate([np.zeros((b, 1), bool), ~blocked_below], axis=1)
    drop_l = np.take_along_axis(vac_l, nf_l + 1, axis=1)
    m_r = _sx(np.where(drop_r, nf_r - idx, 0), 1, 0)
    m_l = _sx(np.where(drop_l, idx - nf_l, 0), -1, 0)
    open_r = ~_sx(blocked_row, 1, True)
    open_l = ~_sx(blocked_row, -1, True)
    t_r = np.where(open_r & (m_r > 0), np.float32(1) / np.maximum(m_r, 1).astype(np.float32), np.float32(0))
    t_l = np.where(open_l & (m_l > 0), np.float32(1) / np.maximum(m_l, 1).astype(np.float32), np.float32(0))
    return t_r - t_l


def force_pass(occ, solid, mu_grain, mu_floor, mu_wall, k=PUSH_K, moving=None, dynamic=(None, None, None)):
    """Loads, pushes and carries of B lattices, level floor (see :func:`jaxca.forces.force_pass`).

    Returns a dict of float32 ``(B, nz, nx)`` arrays ``load``, ``push``,
    ``resist``, ``carry_right``, ``carry_left``, ``contact_mu`` and bool
    ``at_rest``; the push includes the step thrust (as the friction rule uses it).
    With ``moving`` (bool ``(B, nz, nx)``, the grains in motion) a moving
    grain's contacts take the ``dynamic`` coefficients (grain, floor, wall;
    float ``(B,)``).
    """
    f32 = np.float32
    b, nz, nx = occ.shape
    has_solid = solid is not None
    sol = np.broadcast_to(solid if has_solid else np.zeros((nz, nx), bool), occ.shape)
    blocked = occ | sol
    out = {name: np.zeros(occ.shape, f32) for name in ("load", "push", "resist", "carry_right", "carry_left",
                                                        "contact_mu", "thrust")}
    out["at_rest"] = np.zeros(occ.shape, bool)
    v_in = np.zeros((b, nx), f32)
    h_in = np.zeros((b, nx), f32)
    for z in range(nz - 1, -1, -1):
        o, s = occ[:, z], sol[:, z]
        if z == 0:
            bb, bs, bgr = np.ones((b, nx), bool), np.ones((b, nx), bool), np.zeros((b, nx), bool)
        else:
            bb, bs, bgr = blocked[:, z - 1], sol[:, z - 1], occ[:, z - 1]
        at_rest = o & bb & _sx(bb, -1, True) & _sx(bb, 1, True)
        lies = o & bb & ~at_rest
        n = np.where(o, f32(1) + v_in, f32(0))
        d = np.where(at_rest, h_in, f32(0))
        thrust = np.where(at_rest, step_slope(o | s, bgr, bb), f32(0))
        mu_g, mu_f, mu_w = (_coefficient(st, dy, moving, z, 1) for st, dy in zip((mu_grain, mu_floor, mu_wall),
                                                                                 dynamic))
        mu = np.where(bs, mu_f, mu_g)
        c = np.where(at_rest, mu * n, f32(0))
        c_r = _lindley(d - c, at_rest)
        c_l = _lindley((-d - c)[:, ::-1], at_rest[:, ::-1])[:, ::-1]
        shear = np.where(at_rest, d + _sx(c_r, -1, 0) - _sx(c_l, 1, 0) - c_r + c_l, f32(0))
        if has_solid:
            e = np.where(_sx(s, 1, False), c_r, f32(0)) + np.where(_sx(s, -1, False), c_l, f32(0))
            held = np.minimum(mu_w * e, n)
        else:
            held = np.zeros_like(n)
        n_down = n - held
        rest_n = np.where(at_rest, n_down, f32(0))
        v_b = np.where(lies, n_down, rest_n / 2)
        v_side = rest_n / 4
        h_b = shear / 2
        h_dl = -f32(k) * v_side + shear / 4
        h_dr = f32(k) * v_side + shear / 4
        v_at = v_b + _sx(v_side, 1, 0) + _sx(v_side, -1, 0)
        h_at = h_b + _sx(h_dl, 1, 0) + _sx(h_dr, -1, 0)
        v_in = np.where(bgr, v_at, f32(0))
        h_in = np.where(bgr, h_at, f32(0))
        for name, val in (("load", n), ("push", d), ("resist", c), ("carry_right", c_r), ("carry_left", c_l),
                          ("contact_mu", mu), ("thrust", thrust), ("at_rest", at_rest)):
            out[name][:, z] = val
    out["push"] = out["push"] + out.pop("thrust")
    return out


def _bodies(excess, pushed, vacant_next, load):
    """Sliding bodies towards +x: ``(end, member)`` (see :func:`jaxca.rules.friction._sliding_bodies`)."""
    nx = excess.shape[-1]
    idx = np.broadcast_to(np.arange(nx), excess.shape)
    prev = np.concatenate([np.zeros_like(pushed[..., :1]), pushed[..., :-1]], axis=-1)
    start = pushed & ~prev
    a = np.where(pushed, excess, np.float32(0))
    # P accumulated from each run's start, and its running minimum (restarted at starts), loop over x.
    p = np.zeros_like(a)
    m = np.zeros_like(a)
    acc = np.zeros(a.shape[:-1], a.dtype)
    low = np.zeros(a.shape[:-1], a.dtype)
    for x in range(nx):
        acc = np.where(start[..., x], a[..., x], acc + a[..., x])
        low = np.where(start[..., x], acc, np.minimum(low, acc))
        p[..., x], m[..., x] = acc, low
    m_before = np.concatenate([np.zeros_like(m[..., :1]), m[..., :-1]], axis=-1)
    q = np.where(start, np.float32(0), np.minimum(m_before, np.float32(0)))
    nxt = np.concatenate([pushed[..., 1:], np.zeros_like(pushed[..., :1])], axis=-1)
    end = idx.copy()  # outside runs: the cell itself
    for x in range(nx - 2, -1, -1):
        end[..., x] = np.where(pushed[..., x] & nxt[..., x], end[..., x + 1], x)
    p_end = np.take_along_axis(p, end, axis=-1)
    head_ok = np.take_along_axis(pushed & vacant_next, end, axis=-1)
    tol = np.float32(CARRY_TOL) * (np.float32(1) + np.take_along_axis(load, end, axis=-1))
    return end, pushed & head_ok & (q < p_end - tol)


def _no_squeezed(member, end, squeezed):
    nx = member.shape[-1]
    counts = np.zeros(member.shape, np.int32)
    b, z = np.meshgrid(np.arange(member.shape[0]), np.arange(member.shape[1]), indexing="ij")
    np.add.at(counts, (b[..., None], z[..., None], np.where(member, end, nx - 1)), (squeezed & member).astype(np.int32))
    return np.take_along_axis(counts, end, axis=-1) == 0


FRICTION_MOVES = FRICTION.moves  # 1 down, 2 lower left, 3 lower right, 4 slide +x, 5 slide -x
FRICTION_RANKS = FRICTION.ranks


def _field(bits, spec):
    plane, shift, width = spec
    return (bits[plane] >> np.uint32(shift)) & np.uint32((1 << width) - 1) if width < 32 else bits[plane]


def friction_step(occ, solid, bits, mu_grain, mu_floor, mu_wall, layout, moving=None, dynamic=(None, None, None)):
    """One step of the friction rule for B members on a level floor without glued cells.

    Args:
      occ: bool ``(B, nz, nx)``; solid: bool ``(nz, nx)`` or ``None``.
      bits: uint32 ``(planes, B, nz, nx)`` random planes in the layout of
        :func:`jaxca.engine.bit_layout` (``layout`` is its result).
      mu_grain, mu_floor, mu_wall: float ``(B,)``.
      moving: bool like ``occ``, the grains that arrived in their cell in the
        previous step, for dynamic friction (their contacts take the
        ``dynamic`` coefficients, grain, floor and wall, float ``(B,)``);
        ``None``: static friction only.

    Returns:
      the new grains, and with ``moving`` also the cells a grain arrived in.
    """
    b, nz, nx = occ.shape
    _, coin_spec, prio_spec = layout
    blocked = occ if solid is None else occ | solid

    def at(dz, dx):
        return _shift(blocked, dz, dx, True)

    coin = (_field(bits, coin_spec) & np.uint32(1)).astype(bool)
    left, right = at(0, -1), at(0, 1)
    down, go_left, go_right = _moore_masks(occ, blocked, coin)
    gravity = np.where(down, 1, np.where(go_left, 2, np.where(go_right, 3, 0)))
    f = force_pass(occ, solid, mu_grain, mu_floor, mu_wall, moving=moving, dynamic=dynamic)
    push_r = f["at_rest"] & ((f["carry_right"] > 0) | (f["push"] > 0))
    push_l = f["at_rest"] & ((f["carry_left"] > 0) | (f["push"] < 0))
    end_r, in_r = _bodies(f["push"] - f["resist"], push_r, ~right, f["load"])
    flip = (slice(None), slice(None), slice(None, None, -1))
    end_l, in_l = _bodies((-f["push"] - f["resist"])[flip], push_l[flip], (~left)[flip], f["load"][flip])
    squeezed = in_r & in_l[flip]
    ok_r = _no_squeezed(in_r, end_r, squeezed)
    ok_l = _no_squeezed(in_l, end_l, squeezed[flip])
    idx = np.arange(nx)
    head_r = in_r & (end_r == idx) & ok_r
    head_l = (in_l & (end_l == idx) & ok_l)[flip]
    choice = np.where(gravity > 0, gravity, np.where(head_r, 4, np.where(head_l, 5, 0)))
    prio = [None if sp is None else _field(bits, sp) for sp in prio_spec]
    accepted = _accept(choice, FRICTION_MOVES, FRICTION_RANKS, prio)
    # Trains follow their accepted head; stacks ride on sliding grains.
    keep_r, keep_l = in_r & ok_r, in_l & ok_l
    go_r = keep_r & np.take_along_axis(accepted[3], end_r, axis=-1)
    go_l = (keep_l & np.take_along_axis(accepted[4][flip], end_l, axis=-1))[flip]
    go_r, go_l = _carry_stacks(occ, solid, accepted, go_r, go_l, f["contact_mu"],
                               _grain_mu(occ, mu_grain, dynamic[0], moving, 1))
    new, arriving = _commit(occ, accepted[:3] + [go_r, go_l], FRICTION_MOVES)
    return new if moving is None else (new, arriving)


def _grain_mu(occ, mu_grain, mu_grain_dynamic, moving, axes):
    """Each cell's grain-on-grain coefficient, float32 ``(B, nz, ...)``: dynamic where the grain is in motion."""
    per = np.broadcast_to(np.float32(mu_grain).reshape((-1,) + (1,) * (axes + 1)), occ.shape)
    if moving is None or mu_grain_dynamic is None:
        return per
    return np.where(moving, np.float32(mu_grain_dynamic).reshape((-1,) + (1,) * (axes + 1)), per)


def _run_claims(cand, train, free):
    """One row of B members moving towards +x (:func:`jaxca.rules.friction._carry_stacks`'s runs and claims)."""
    b, nx = cand.shape
    idx = np.broadcast_to(np.arange(nx), (b, nx))
    member = cand | train
    end = np.minimum.accumulate(np.where(member, nx, idx)[:, ::-1], axis=1)[:, ::-1]
    head_target = np.concatenate([np.zeros((b, 1), bool), train[:, :-1]], axis=1)
    end_ok = np.concatenate([free | head_target, np.zeros((b, 1), bool)], axis=1)
    ok = member & np.take_along_axis(end_ok, end, axis=1)
    claims = np.zeros((b, nx + 1), bool)
    rows = np.broadcast_to(np.arange(b)[:, None], (b, nx))
    claims[rows, np.where(cand & ok, end, nx)] = True
    return ok, claims[:, :nx] & free, end


def _carry_stacks(occ, solid, accepted, go_r, go_l, contact_mu, mu_grain):
    """Stacks riding on sliding grains (2D); ``mu_grain`` float32 ``(B, nz, nx)``, each candidate's own."""
    b, nz, nx = occ.shape
    taken = np.zeros(occ.shape, bool)
    busy = go_r | go_l
    for a, (dz, dx) in zip(accepted, FRICTION_MOVES):
        taken |= _shift(a, -dz, -dx, False)
        busy |= a
    free = ~occ & ~taken
    if solid is not None:
        free &= ~solid
    below_r = np.zeros((b, nx), bool)
    below_l = np.zeros((b, nx), bool)
    body_r = np.zeros((b, nx), np.float32)
    body_l = np.zeros((b, nx), np.float32)
    out_r = np.zeros(occ.shape, bool)
    out_l = np.zeros(occ.shape, bool)
    for z in range(nz):
        o, bz, fr, tr, tl, cmu = occ[:, z], busy[:, z], free[:, z], go_r[:, z], go_l[:, z], contact_mu[:, z]
        cand_r = o & below_r & ~bz & (mu_grain[:, z] >= body_r)
        cand_l = o & below_l & ~bz & (mu_grain[:, z] >= body_l)
        ok_r, claim_r, end_r = _run_claims(cand_r, tr, fr)
        ok_l, claim_l, end_l = _run_claims(cand_l[:, ::-1], tl[:, ::-1], fr[:, ::-1])
        ok_l, claim_l = ok_l[:, ::-1], claim_l[:, ::-1]
        end_l = nx - 1 - end_l[:, ::-1]
        clash = claim_r & claim_l
        clash_r = np.concatenate([clash, np.zeros((b, 1), bool)], axis=1)
        clash_l = np.concatenate([np.zeros((b, 1), bool), clash], axis=1)
        mv_r = tr | (cand_r & ok_r & ~np.take_along_axis(clash_r, end_r, axis=1))
        mv_l = tl | (cand_l & ok_l & ~np.take_along_axis(clash_l, end_l + 1, axis=1))
        body_r = np.where(tr, cmu, body_r)
        body_l = np.where(tl, cmu, body_l)
        below_r, below_l = mv_r, mv_l
        out_r[:, z], out_l[:, z] = mv_r, mv_l
    return out_r, out_l


def friction_run(init, solid, steps, rng, mu_grain, mu_floor, mu_wall, layout):
    """``steps`` friction steps of ``init`` (bool ``(B, nz, nx)``) with random planes from ``rng``.

    Stops once no member moved in a step.  Returns ``(occ, steps_run)``.
    """
    occ = np.array(init, bool)
    planes = layout[0]
    for t in range(steps):
        bits = rng.integers(0, 2**32, size=(planes, *occ.shape), dtype=np.uint32)
        new = friction_step(occ, solid, bits, mu_grain, mu_floor, mu_wall, layout)
        if np.array_equal(new, occ):
            return new, t + 1
        occ = new
    return occ, steps


# --------------------------------------------------------------------------- Moore on a cubic lattice (3D)

EDGES_3D = ((-1, -1, 0), (-1, 1, 0), (-1, 0, -1), (-1, 0, 1))
CORNERS_3D = ((-1, -1, -1), (-1, -1, 1), (-1, 1, -1), (-1, 1, 1))
MOVES_3D = ((-1, 0, 0),) + EDGES_3D + CORNERS_3D
RANKS_3D = (0, 1, 1, 1, 1, 2, 2, 2, 2)


def _pick(eligible, u):
    k = sum(e.astype(np.uint32) for e in eligible)
    r = (u * k) >> np.uint32(16)
    out, before = [], np.zeros_like(k)
    for e in eligible:
        out.append(e & (before == r))
        before = before + e.astype(np.uint32)
    return out


def moore3d_step(occ, solid, bits, layout):
    """One step of the 3D Moore rule (:mod:`jaxca.rules.moore3d`) for B lattices ``(B, nz, nx, ny)``.

    ``bits``: uint32 ``(planes, B, nz, nx, ny)`` in the layout of
    :func:`jaxca.engine.bit_layout` (``layout``): a 16-bit ``u`` per cell for
    the grain's own choice, then the acceptance priorities.
    """
    _, coin_spec, prio_spec = layout
    blocked = occ if solid is None else occ | solid
    choice = _moore3d_choice(occ, blocked, _field(bits, coin_spec))
    prio = [None if sp is None else _field(bits, sp) for sp in prio_spec]
    return _commit(occ, _accept(choice, MOVES_3D, RANKS_3D, prio), MOVES_3D)[0]


def _moore3d_choice(occ, blocked, u):
    """The 3D Moore proposals of B lattices: int ``(B, nz, nx, ny)``, 0 stay, else the move index (1-9)."""

    def at(d):
        return _shift_nd(blocked, d, True)

    down = occ & ~at((-1, 0, 0))
    rest = occ & ~down
    vac = [~at(d) for d in EDGES_3D]
    side = {d: at((0, d[1], d[2])) for d in EDGES_3D}
    pushed = [v & side[(-1, -d[1], -d[2])] & ~side[d] for v, d in zip(vac, EDGES_3D)]
    any_pushed = pushed[0] | pushed[1] | pushed[2] | pushed[3]
    any_edge = vac[0] | vac[1] | vac[2] | vac[3]
    picks = _pick([rest & np.where(any_pushed, p, v) for p, v in zip(pushed, vac)], u)
    picks += _pick([rest & ~at(d) & ~any_edge for d in CORNERS_3D], u)
    choice = np.where(down, 1, 0)
    for m, mask in enumerate(picks):
        choice = np.where(mask, m + 2, choice)
    return choice


def moore3d_run(init, solid, steps, rng, layout):
    """``steps`` 3D Moore steps of ``init`` (bool ``(B, nz, nx, ny)``), random planes from ``rng``.

    Stops once no member moved in a step.  Returns ``(occ, steps_run)``.
    """
    occ = np.array(init, bool)
    for t in range(steps):
        bits = rng.integers(0, 2**32, size=(layout[0], *occ.shape), dtype=np.uint32)
        new = moore3d_step(occ, solid, bits, layout)
        if np.array_equal(new, occ):
            return new, t + 1
        occ = new
    return occ, steps


# --------------------------------------------------------------------------- friction on a cubic lattice (3D)

AROUND_3D = ((-1, -1), (-1, 0), (-1, 1), (0, -1), (0, 1), (1, -1), (1, 0), (1, 1))
EDGE_DIRS_3D = ((1, 0), (-1, 0), (0, 1), (0, -1))  # +x, -x, +y, -y: edge diagonals and slide directions
FRICTION3D_MOVES = MOVES_3D + tuple((0,) + d for d in EDGE_DIRS_3D)  # 1-9 Moore, 10 +x, 11 -x, 12 +y, 13 -y
FRICTION3D_RANKS = RANKS_3D + (3, 3, 3, 3)


def _rows(a, axis):
    """Every line along ``axis`` of an array as a row of 2D ``(rows, n)`` (layers ``(B, nx, ny)``: 1 = x, 2 = y)."""
    a = np.moveaxis(a, axis, -1)
    return a.reshape(-1, a.shape[-1])


def _unrows(a, shape, axis):
    """Inverse of :func:`_rows` (and of :func:`_lines3` with ``axis + 1``) for an array of ``shape``."""
    moved = list(shape)
    moved.append(moved.pop(axis))
    return np.moveaxis(a.reshape(moved), -1, axis)


def _lines3(a, axis):
    """``(B, nz, nx, ny)`` -> ``(B, lines, n)``: the lines along ``axis`` (1 = x, 2 = y) of each member as rows."""
    return _rows(a, axis + 1).reshape(a.shape[0], -1, a.shape[axis + 1])


def _flip(a):
    return a[..., ::-1]


def _along(fn, a, axis, reverse, member):
    """``fn(a, member)``, a recursion along the last axis, applied along ``axis`` of layers ``(B, nx, ny)``."""
    view = lambda x: _flip(np.moveaxis(x, axis, -1)) if reverse else np.moveaxis(x, axis, -1)
    out = fn(view(a), view(member))
    return np.moveaxis(_flip(out) if reverse else out, -1, axis)


def _fms(d, mu, n):
    """``d - mu * n`` in float32 with one rounding, as a fused multiply-add computes it.

    The JAX force pass rounds the cubic lattice's Lindley input ``D - mu N``
    once (XLA's CPU backend contracts the multiply and the subtraction into
    one FMA) and the 2D one twice, on purpose (:mod:`jaxca.forces`,
    "Rounding of D - mu N"; docs/friction-model.md section 10), so the
    carries differ in the last bit otherwise.  ``mu N`` of two float32 is exact in float64, so one float64
    subtraction and a cast give the fused result (up to a double rounding,
    which needs the exact result within 2**-53 of a float32 midpoint).
    XLA also contracts ``P(b) - CARRY_TOL (1 + N)`` of the body test when
    it compiles :func:`jaxca.rules.friction._sliding_bodies` on its own;
    :func:`_bodies` keeps two roundings there (the tests pass either way:
    it can only matter for a body whose excess is within one float32 step
    of the tolerance).
    """
    return (d.astype(np.float64) - mu.astype(np.float64) * n.astype(np.float64)).astype(np.float32)


def force_pass3d(occ, solid, mu_grain, mu_floor, mu_wall, k=PUSH_K, moving=None, dynamic=(None, None, None)):
    """Loads, pushes and carries of B cubic lattices, level floor (see :func:`jaxca.forces.force_pass`).

    Returns a dict of float32 ``(B, nz, nx, ny)`` arrays ``load``, ``resist``,
    ``contact_mu``, ``held`` (load held by wall friction), ``push``
    ``(2, B, nz, nx, ny)`` (D_x, D_y with the step thrust added, as the
    rule uses it), ``carry`` ``(4, B, nz, nx, ny)``
    (c_+x, c_-x, c_+y, c_-y) and bool ``at_rest``.  One loop over layers
    from the top; the carries are the 2D :func:`_lindley` along every x-line
    and y-line of a layer, the step thrust the 2D :func:`step_slope`.
    ``moving`` and ``dynamic`` as in :func:`force_pass`.
    """
    f32 = np.float32
    b, nz, nx, ny = occ.shape
    has_solid = solid is not None
    sol = np.broadcast_to(solid if has_solid else np.zeros((nz, nx, ny), bool), occ.shape)
    blocked = occ | sol
    out = {name: np.zeros(occ.shape, f32) for name in ("load", "resist", "contact_mu", "held")}
    out["push"] = np.zeros((2, *occ.shape), f32)
    out["carry"] = np.zeros((4, *occ.shape), f32)
    out["at_rest"] = np.zeros(occ.shape, bool)
    v_in = np.zeros((b, nx, ny), f32)
    h_in = [np.zeros((b, nx, ny), f32), np.zeros((b, nx, ny), f32)]
    ones = np.ones((b, nx, ny), bool)
    for z in range(nz - 1, -1, -1):
        o, s = occ[:, z], sol[:, z]
        bb, bs, bgr = (ones, ones, ~ones) if z == 0 else (blocked[:, z - 1], sol[:, z - 1], occ[:, z - 1])
        rest9 = bb.copy()
        for d in AROUND_3D:
            rest9 &= _shift_nd(bb, d, True)
        at_rest = o & rest9
        lies = o & bb & ~at_rest
        n = np.where(o, f32(1) + v_in, f32(0))
        d = [np.where(at_rest, h, f32(0)) for h in h_in]
        mu_g, mu_f = (_coefficient(st, dy, moving, z, 2) for st, dy in zip((mu_grain, mu_floor), dynamic[:2]))
        mu = np.where(bs, mu_f, mu_g)
        c = np.where(at_rest, mu * n, f32(0))
        carries, shear = [], []
        for a in (0, 1):
            c_p = _along(_lindley, np.where(at_rest, _fms(d[a], mu, n), f32(0)), a + 1, False, at_rest)
            c_m = _along(_lindley, np.where(at_rest, _fms(-d[a], mu, n), f32(0)), a + 1, True, at_rest)
            back = (-1, 0) if a == 0 else (0, -1)
            fwd = (-back[0], -back[1])
            shear.append(np.where(at_rest, d[a] + _shift_nd(c_p, back, 0) - _shift_nd(c_m, fwd, 0) - c_p + c_m,
                                  f32(0)))
            carries += [c_p, c_m]
        if has_solid and mu_wall is not None:
            e = sum(np.where(_shift_nd(s, dd, False), cc, f32(0)) for dd, cc in zip(EDGE_DIRS_3D, carries))
            held = np.minimum(_coefficient(mu_wall, dynamic[2], moving, z, 2) * e, n)
        else:
            held = np.zeros_like(n)
        n_down = n - held
        rest_n = np.where(at_rest, n_down, f32(0))
        v_side = rest_n / f32(8)
        v_at = np.where(lies, n_down, rest_n / f32(2))
        h_at = [sh / f32(2) for sh in shear]
        for dd in EDGE_DIRS_3D:
            src = (-dd[0], -dd[1])  # the grain handing this share down sits at c - dd
            v_at = v_at + _shift_nd(v_side, src, 0)
            for a in (0, 1):
                h_at[a] = h_at[a] + _shift_nd(shear[a] / f32(8) + f32(k * dd[a]) * v_side, src, 0)
        v_in = np.where(bgr, v_at, f32(0))
        h_in = [np.where(bgr, h, f32(0)) for h in h_at]
        # Step thrust along every x-line and y-line of the layer (added to the push, as the rule does).
        for a in (0, 1):
            ax = a + 1
            lines = [_rows(x, ax) for x in (o | s, bgr, bb)]
            thrust = _unrows(step_slope(*lines), o.shape, ax)
            out["push"][a, :, z] = d[a] + np.where(at_rest, thrust, f32(0))
        for j in range(4):
            out["carry"][j, :, z] = carries[j]
        for name, val in (("load", n), ("resist", c), ("contact_mu", mu), ("held", held), ("at_rest", at_rest)):
            out[name][:, z] = val
    return out


def _trains3d(f, blocked, axis):
    """Trains along axis 1 (x) or 2 (y), in the line view ``(B, lines, n)``: ``(in_p, end_p, in_m, end_m)``.

    The 2D construction on every line: :func:`_bodies` towards +a, and
    towards -a on flipped lines; squeezed grains cancel both trains.
    """
    a = axis - 1
    L = lambda x: _lines3(x, axis)
    push, resist, load, rest = L(f["push"][a]), L(f["resist"]), L(f["load"]), L(f["at_rest"])
    c_p, c_m = L(f["carry"][2 * a]), L(f["carry"][2 * a + 1])
    off = [0, 0, 0]
    off[axis] = 1
    vac_p = L(~_shift_nd(blocked, tuple(off), True))
    vac_m = L(~_shift_nd(blocked, tuple(-o for o in off), True))
    push_p = rest & ((c_p > 0) | (push > 0))
    push_m = rest & ((c_m > 0) | (push < 0))
    end_p, in_p = _bodies(push - resist, push_p, vac_p, load)
    end_m, in_m = _bodies(_flip(-push - resist), _flip(push_m), _flip(vac_m), _flip(load))
    squeezed = in_p & _flip(in_m)
    in_p = in_p & _no_squeezed(in_p, end_p, squeezed)
    in_m = in_m & _no_squeezed(in_m, end_m, _flip(squeezed))
    return in_p, end_p, in_m, end_m


def friction3d_step(occ, solid, bits, mu_grain, mu_floor, mu_wall, layout, counts=None, moving=None,
                    dynamic=(None, None, None)):
    """One step of the 3D friction rule (:data:`jaxca.rules.friction.FRICTION3D`), B members, level floor, no glue.

    Args:
      occ: bool ``(B, nz, nx, ny)``; solid: bool ``(nz, nx, ny)`` or ``None``.
      bits: uint32 ``(planes, B, nz, nx, ny)`` random planes in the layout of
        :func:`jaxca.engine.bit_layout` (``layout`` is its result).
      mu_grain, mu_floor, mu_wall: float ``(B,)`` (``mu_wall`` is used only with solid cells).
      counts: optional dict; the step adds to it how many grains ``"slid"``
        (moves 10-13), of which ``"in_trains"`` (trains behind an accepted
        head, the heads included) and ``"carried"`` (stacks riding on a
        sliding grain), and ``"cross"``, grains in an x-train and a y-train
        at once before the axis choice, and ``"wall"``, grains whose load
        wall friction holds in part (the tests read them).
      moving, dynamic: dynamic friction, as in :func:`friction_step` (and so is the return value).
    """
    shape = occ.shape
    _, coin_spec, prio_spec = layout
    blocked = occ if solid is None else occ | solid
    u = _field(bits, coin_spec)
    gravity = _moore3d_choice(occ, blocked, u)
    f = force_pass3d(occ, solid, mu_grain, mu_floor, mu_wall, moving=moving, dynamic=dynamic)
    trains = [_trains3d(f, blocked, axis) for axis in (1, 2)]
    # A grain in an x-train and a y-train slides along the axis with the larger |D_a| + c_+a + c_-a
    # (a tie goes to x on the low coin bit); the train along the other axis is cancelled.
    member = [_unrows(t[0], shape, ax + 1) | _unrows(_flip(t[2]), shape, ax + 1) for t, ax in zip(trains, (1, 2))]
    score = [np.abs(f["push"][a]) + f["carry"][2 * a] + f["carry"][2 * a + 1] for a in (0, 1)]
    prefer_x = (score[0] > score[1]) | ((score[0] == score[1]) & ((u & np.uint32(1)) == 1))
    both = member[0] & member[1]
    lose = [both & ~prefer_x, both & prefer_x]
    choice = gravity
    kept = []
    for a, (axis, (in_p, end_p, in_m, end_m)) in enumerate(zip((1, 2), trains)):
        lost = _lines3(lose[a], axis)
        in_p = in_p & _no_squeezed(in_p, end_p, lost)
        in_m = in_m & _no_squeezed(in_m, end_m, _flip(lost))
        idx = np.arange(in_p.shape[-1])
        head_p = _unrows(in_p & (end_p == idx), shape, axis + 1)
        head_m = _unrows(_flip(in_m & (end_m == idx)), shape, axis + 1)
        first = len(MOVES_3D) + 1 + 2 * a
        choice = np.where(choice > 0, choice, np.where(head_p, first, np.where(head_m, first + 1, 0)))
        kept.append((in_p, end_p, in_m, end_m))
    prio = [None if sp is None else _field(bits, sp) for sp in prio_spec]
    accepted = _accept(choice, FRICTION3D_MOVES, FRICTION3D_RANKS, prio)
    # Trains follow their accepted head; stacks ride on sliding grains.
    goes = []
    for a, (axis, (in_p, end_p, in_m, end_m)) in enumerate(zip((1, 2), kept)):
        acc_p = _lines3(accepted[len(MOVES_3D) + 2 * a], axis)
        acc_m = _flip(_lines3(accepted[len(MOVES_3D) + 2 * a + 1], axis))
        goes.append(_unrows(in_p & np.take_along_axis(acc_p, end_p, axis=-1), shape, axis + 1))
        goes.append(_unrows(_flip(in_m & np.take_along_axis(acc_m, end_m, axis=-1)), shape, axis + 1))
    slides = _carry_stacks3d(occ, solid, accepted, goes, f["contact_mu"],
                             _grain_mu(occ, mu_grain, dynamic[0], moving, 2))
    if counts is not None:
        slid, in_trains = sum(int(m.sum()) for m in slides), sum(int(g.sum()) for g in goes)
        for key, val in (("slid", slid), ("in_trains", in_trains), ("carried", slid - in_trains),
                         ("cross", int(both.sum())), ("wall", int((f["held"] > 0).sum()))):
            counts[key] = counts.get(key, 0) + val
    new, arriving = _commit(occ, accepted[:len(MOVES_3D)] + slides, FRICTION3D_MOVES)
    return new if moving is None else (new, arriving)


def _carry_stacks3d(occ, solid, accepted, goes, contact_mu, mu_grain):
    """Grains resting on a sliding grain slide with it (see :func:`jaxca.rules.friction._carry_stacks`).

    Bottom-up over layers; in each layer the 2D :func:`_run_claims` along the
    lines of each of the four directions (flipped for -x, -y), and a free
    cell claimed from two or more directions goes to none.  Returns the
    movers of the slides +x, -x, +y, -y.  ``mu_grain`` float32 ``(B, nz, nx, ny)``, each candidate's own.
    """
    b, nz, nx, ny = occ.shape
    taken = np.zeros(occ.shape, bool)
    busy = functools.reduce(np.logical_or, goes)
    for a, d in zip(accepted, FRICTION3D_MOVES):
        taken |= _shift_nd(a, tuple(-o for o in d), False)
        busy |= a
    free = ~occ & ~taken
    if solid is not None:
        free &= ~solid
    layer = (b, nx, ny)

    def view(a, j):  # direction j (+x, -x, +y, -y) as rows moving towards +last axis
        r = _rows(a, 1 if j < 2 else 2)
        return _flip(r) if j % 2 else r

    def unview(a, j):
        return _unrows(_flip(a) if j % 2 else a, layer, 1 if j < 2 else 2)

    belows = [np.zeros(layer, bool)] * 4
    mus = [np.zeros(layer, np.float32)] * 4
    out = [np.zeros(occ.shape, bool) for _ in range(4)]
    for z in range(nz):
        o, bz, fr, cmu = occ[:, z], busy[:, z], free[:, z], contact_mu[:, z]
        trains = [g[:, z] for g in goes]
        cands = [o & bl & ~bz & (mu_grain[:, z] >= m) for bl, m in zip(belows, mus)]
        runs = [_run_claims(view(c, j), view(t, j), view(fr, j)) for j, (c, t) in enumerate(zip(cands, trains))]
        clash = sum(unview(r[1], j).astype(np.int32) for j, r in enumerate(runs)) > 1
        moving = []
        for j, ((ok, _, end), c, t) in enumerate(zip(runs, cands, trains)):
            cl = np.concatenate([view(clash, j), np.zeros((ok.shape[0], 1), bool)], axis=1)
            moving.append(t | (c & unview(ok & ~np.take_along_axis(cl, end, axis=1), j)))
        mus = [np.where(t, cmu, m) for t, m in zip(trains, mus)]
        belows = moving
        for j in range(4):
            out[j][:, z] = moving[j]
    return out


def friction3d_run(init, solid, steps, rng, mu_grain, mu_floor, mu_wall, layout):
    """``steps`` 3D friction steps of ``init`` (bool ``(B, nz, nx, ny)``) with random planes from ``rng``.

    Stops once no member moved in a step.  Returns ``(occ, steps_run)``.
    """
    occ = np.array(init, bool)
    for t in range(steps):
        bits = rng.integers(0, 2**32, size=(layout[0], *occ.shape), dtype=np.uint32)
        new = friction3d_step(occ, solid, bits, mu_grain, mu_floor, mu_wall, layout)
        if np.array_equal(new, occ):
            return new, t + 1
        occ = new
    return occ, steps
