"""NumPy implementations batched over seeds: the benchmark's baselines.

What a careful NumPy user would write without jaxca: bool arrays
``(B, nz, nx)``, one vectorised expression per rule row, all members of an
ensemble in one array (batched NumPy ran at 79 M cell updates/s on this
machine in FINDINGS.md section 2, twelve times a loop over seeds).
:mod:`jaxca.bench` times jaxca against these, in the same run.

They are also independent implementations for the tests:

* :func:`moore_step` follows Table 2 with the packed backend's coin
  convention (:mod:`jaxca.packed`), so from the same coins it must equal a
  packed step bit for bit;
* :func:`friction_step` is the friction rule (:mod:`jaxca.rules.friction`,
  :mod:`jaxca.forces`) written again in NumPy, row by row, from the same
  random bit planes as the dense engine, so it must equal
  ``make_step(scene, FRICTION)`` bit for bit.

Shapes: ``occ`` bool ``(B, nz, nx)``; ``solid`` bool ``(nz, nx)`` shared by
the ensemble; axis 1 counts rows up from the floor.
"""
from __future__ import annotations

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
    leaving = np.zeros(occ.shape, bool)
    arriving = np.zeros(occ.shape, bool)
    for mv, d in zip(movers, moves):
        leaving |= mv
        arriving |= _shift_nd(mv, tuple(-o for o in d), False)
    return (occ & ~leaving) | arriving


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


def _step_slope(blocked_row, grain_below, blocked_below):
    """tan(beta) of the step under each grain of a row, ``(B, nx)`` (see :func:`jaxca.forces._step_slope`)."""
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


def force_pass(occ, solid, mu_grain, mu_floor, mu_wall, k=PUSH_K):
    """Loads, pushes and carries of B lattices, level floor (see :func:`jaxca.forces.force_pass`).

    Returns a dict of float32 ``(B, nz, nx)`` arrays ``load``, ``push``,
    ``resist``, ``carry_right``, ``carry_left``, ``contact_mu`` and bool
    ``at_rest``; the push includes the step thrust (as the friction rule uses it).
    """
    f32 = np.float32
    b, nz, nx = occ.shape
    has_solid = solid is not None
    sol = np.broadcast_to(solid if has_solid else np.zeros((nz, nx), bool), occ.shape)
    blocked = occ | sol
    mu_grain, mu_floor = f32(mu_grain)[:, None], f32(mu_floor)[:, None]
    mu_wall = f32(mu_wall)[:, None]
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
        thrust = np.where(at_rest, _step_slope(o | s, bgr, bb), f32(0))
        mu = np.where(bs, mu_floor, mu_grain)
        c = np.where(at_rest, mu * n, f32(0))
        c_r = _lindley(d - c, at_rest)
        c_l = _lindley((-d - c)[:, ::-1], at_rest[:, ::-1])[:, ::-1]
        shear = np.where(at_rest, d + _sx(c_r, -1, 0) - _sx(c_l, 1, 0) - c_r + c_l, f32(0))
        if has_solid:
            e = np.where(_sx(s, 1, False), c_r, f32(0)) + np.where(_sx(s, -1, False), c_l, f32(0))
            held = np.minimum(mu_wall * e, n)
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


def friction_step(occ, solid, bits, mu_grain, mu_floor, mu_wall, layout):
    """One step of the friction rule for B members on a level floor without glued cells.

    Args:
      occ: bool ``(B, nz, nx)``; solid: bool ``(nz, nx)`` or ``None``.
      bits: uint32 ``(planes, B, nz, nx)`` random planes in the layout of
        :func:`jaxca.engine.bit_layout` (``layout`` is its result).
      mu_grain, mu_floor, mu_wall: float ``(B,)``.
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
    f = force_pass(occ, solid, mu_grain, mu_floor, mu_wall)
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
    go_r, go_l = _carry_stacks(occ, solid, accepted, go_r, go_l, f["contact_mu"], mu_grain)
    return _commit(occ, accepted[:3] + [go_r, go_l], FRICTION_MOVES)


def _run_claims(cand, train, free):
    """One row of B members moving towards +x (see :func:`jaxca.rules.friction._run_claims`)."""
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
    b, nz, nx = occ.shape
    taken = np.zeros(occ.shape, bool)
    busy = go_r | go_l
    for a, (dz, dx) in zip(accepted, FRICTION_MOVES):
        taken |= _shift(a, -dz, -dx, False)
        busy |= a
    free = ~occ & ~taken
    if solid is not None:
        free &= ~solid
    mu_grain = np.float32(mu_grain)[:, None]
    below_r = np.zeros((b, nx), bool)
    below_l = np.zeros((b, nx), bool)
    body_r = np.zeros((b, nx), np.float32)
    body_l = np.zeros((b, nx), np.float32)
    out_r = np.zeros(occ.shape, bool)
    out_l = np.zeros(occ.shape, bool)
    for z in range(nz):
        o, bz, fr, tr, tl, cmu = occ[:, z], busy[:, z], free[:, z], go_r[:, z], go_l[:, z], contact_mu[:, z]
        cand_r = o & below_r & ~bz & (mu_grain >= body_r)
        cand_l = o & below_l & ~bz & (mu_grain >= body_l)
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

    def at(d):
        return _shift_nd(blocked, d, True)

    u = _field(bits, coin_spec)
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
    prio = [None if sp is None else _field(bits, sp) for sp in prio_spec]
    return _commit(occ, _accept(choice, MOVES_3D, RANKS_3D, prio), MOVES_3D)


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
