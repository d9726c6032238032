"""Section 4 of the paper: the friction rule (Moore gravity + H > F = mu N), on a 2D or cubic lattice.

One rule, :class:`FrictionRule`, written once over the lattice's horizontal
axes (x in 2D; x and y on a cubic lattice, axes (z, x, y)); its fields say
which gravity rule it extends and how a slide is decided.  Every step, on
the old state:

1. **Gravity first.**  Every grain the Moore rule (Table 2, or the 3D
   Moore rule of :mod:`jaxca.rules.moore3d`) moves proposes that move,
   unchanged.  The paper's "lower vacant cell" is this move.
2. **Forces.**  For the grains the Moore rule leaves at rest,
   :func:`jaxca.forces.force_pass` computes N, the push D_a and the carries
   c_+a, c_-a along every horizontal axis a.
3. **Slides ("next vacant cell"), along every line.**  The *pushed chain* is
   a maximal run of resting grains along a line that are pushed towards +a
   (D_a > 0 or a positive carry c_+a) and whose last grain has a vacant cell
   next to it.  Its sliding body, the *train*, is the longest end part of
   the chain whose total push exceeds its total friction: Eq. 1 applied to
   the body, sum (D - C) > 0 (:func:`_sliding_bodies`; no train when no end
   part qualifies), with the step thrust added to the push.  The train's
   head proposes the sideways move into the vacant cell; mirror for -a.  A
   grain in a +a and a -a train at once is squeezed, and both trains are
   cancelled.
4. **One direction per grain** (cubic lattice).  A grain in an x-train and a
   y-train at once slides along the axis its force points along: the one
   with the larger ``|D_a| + c_+a + c_-a``; an exact tie goes to x or y on
   a fair random bit (the low bit of the grain's Moore coin, unused by a
   resting grain).  The train along the other axis is cancelled.
5. **Accept** as usual: the gravity moves first (their own ranks), then the
   slides (one rank after them), random tie-breaks inside a rank.
6. **Trains move as one body.**  If the head's slide is accepted, every grain
   of its train moves one cell the same way; if not, none does.  Mass stays
   exact: the tail cell empties and the head's target fills.
7. **Stacks ride on a sliding body** (:func:`_carry_stacks`).  A grain that
   makes no move of its own and rests on a grain that slides (B slides) is
   carried one cell the same way when grain-grain friction holds it at least
   as well as the body is held where it slides (mu_grain >= mu_floor for a
   body on the floor), so the pile above a sliding base moves with it as
   one body.  Done bottom-up over layers; a run of carried grains moves
   only if the cell past its end is free (vacant, not solid, entered by no
   accepted move, or its own train head's target), and a free cell claimed
   from two or more directions goes to none, so no cell takes two grains.

**How a slide is decided** (the field ``decide``): ``"threshold"`` is the
paper's deterministic Eq. 1 above (:func:`_sliding_bodies`); ``"random"``
is the score-function twin used by :mod:`calibrate.estimators.score`: each pushed
chain's body slides with probability sigmoid(E / tau), E its largest
end-part excess over friction (:func:`_random_bodies`), on a 16-bit uniform
per cell and axis (the low 16 bits of the extra plane for x, the high 16
for y), and ``aux[-1]`` is the log-probability of the decisions drawn.  As
tau -> 0 it becomes the threshold rule (same random fields, the extra plane
last).  (The +a and -a views of a line share a uniform, but no cell heads
chains both ways: its two neighbours on the line would be vacant, so no
grain pushing it is at rest, and its push and both carries are 0.)

Move indices: the gravity rule's moves first (2D: 1 down, 2 lower left,
3 lower right; 3D: 1-9), then the slides +x, -x (, +y, -y): 4, 5 in 2D,
10-13 in 3D.  With mu -> infinity no train ever forms and the rule is the
Moore rule, bit for bit (the Moore rule's random bits come first in the
layout, see :func:`jaxca.engine.bit_layout`).

Traced parameters: ``friction``, one :class:`jaxca.coefficients.Friction`
(``mu_grain``, grain on grain; ``mu_floor``, grain on the floor or another
solid below it; ``mu_wall``, grain pressed against a solid side cell, read
only where the scene has solid cells; ``sigma``, the disorder width, read
only by the disordered rule), and ``tau`` (grain weights) for the random
decision.  A 2D scene parameter ``tilt_deg`` (the
tilt-test scene) turns the weight into ``(cos theta, sin theta)``
components; the cubic lattice has no tilt test or glued cells (a clear
error).
"""
from __future__ import annotations

import dataclasses
import functools
from dataclasses import dataclass

import jax
import jax.numpy as jnp
import numpy as np

from jaxca.coefficients import COEFFICIENTS, DYNAMIC, Friction
from jaxca.forces import PUSH_K, below, directions, force_pass, offset
from jaxca.lattice import grouped, line_unview, line_view, neighbour, scan_x, shift_x
from jaxca.rules.base import Rule, materialise
from jaxca.rules.moore import MOORE
from jaxca.rules.moore3d import MOORE3D

DECISIONS = ("threshold", "random")
"""How a slide is decided: Eq. 1 (deterministic), or a sigmoid(E / tau) draw."""
U_BITS = 16
"""Random bits per cell and horizontal axis of the ``"random"`` decision."""


DISORDER_U_BITS = 23
"""Bits of a site's uniform (the high 23 of its quenched word): u = (n + 1/2) / 2^23, exact in float32."""


def disorder_factor(site, sigma):
    """Each site's friction factor ``exp(sigma xi - sigma^2 / 2)``, mean 1 (docs/friction-model.md section 11).

    ``site``: uint32 quenched bits (``Context.site``, one word per cell);
    ``xi = Phi^-1(u)`` is a standard normal from the word's high
    ``DISORDER_U_BITS`` bits, ``u = (n + 1/2) / 2^23``: exact in float32,
    never 0 or 1, symmetric about 1/2, and ``xi`` is taken from the nearer
    end (``-Phi^-1(1 - u)`` above 1/2; ``1 - u`` is exact there), so the
    field is exactly symmetric and ``|xi| <= 5.29``.  ``sigma``: traced
    scalar >= 0.  Returns float32 of ``site``'s shape, finite; exactly 1
    everywhere at sigma = 0.
    """
    xi = disorder_normal(site)
    sigma = jnp.asarray(sigma, jnp.float32)
    return jnp.exp(sigma * xi - 0.5 * sigma * sigma)


def disorder_normal(site):
    """Each site's standard normal ``xi = Phi^-1(u)`` behind :func:`disorder_factor` (float32 of ``site``'s shape).

    Exactly symmetric, ``|xi| <= 5.29``: the score-function estimator of the
    quenched model (:mod:`calibrate.estimators.quenched_score`) reads it.
    """
    u = ((site >> (32 - DISORDER_U_BITS)).astype(jnp.float32) + 0.5) * jnp.float32(2.0 ** -DISORDER_U_BITS)
    upper = u > 0.5
    return jnp.where(upper, -jax.scipy.special.ndtri(1.0 - u), jax.scipy.special.ndtri(jnp.where(upper, 0.5, u)))


CARRY_TOL = 1e-5
"""A body slides only if its excess push beats friction by more than this
many grain weights (times 1 + the head's load): float32 rounding of a
balanced chain never starts a slide."""


def _chains(excess, pushed, vacant_next, at_end=()):
    """Prefix sums of the pushed chains along the last axis (see :func:`_sliding_bodies`).

    Returns ``(end, q, p_end, head_ok, *ends)`` per cell: the index of the
    last cell of its run (the cell itself outside runs); ``q = min(0,
    min_{s <= k < x} P(k))``; ``P`` at the run's end; whether the run ends
    next to a vacant cell; and each array of ``at_end`` read at the run's
    end.  Two sequential walks along the row: forwards for ``P``
    (accumulated from each run's start) and its running minimum, backwards
    for the run's end, which hands every value at the end back along the
    run (a select per cell, no gather).
    """
    nx = excess.shape[-1]
    a = jnp.where(pushed, excess, 0.0)
    zeros = jnp.zeros_like(a[..., 0])

    def forward(c, x):
        prev, acc, low = c
        a_x, pu = x
        start = pu & ~prev
        q = jnp.where(start, 0.0, jnp.minimum(low, 0.0))
        acc = jnp.where(start, a_x, acc + a_x)
        low = jnp.where(start, acc, jnp.minimum(low, acc))
        return (pu, acc, low), (acc, q)

    p, q = scan_x(forward, (jnp.zeros_like(pushed[..., 0]), zeros, zeros), (a, pushed))
    idx = jnp.broadcast_to(jnp.arange(nx, dtype=jnp.int32), pushed.shape)

    def backward(c, x):
        nxt, *vals = c
        pu, *own = x
        inside = pu & nxt
        out = tuple(jnp.where(inside, v, o) for v, o in zip(vals, own))
        return (pu, *out), out

    own = (idx, p, pushed & vacant_next) + tuple(at_end)
    init = (jnp.zeros_like(pushed[..., 0]),) + tuple(jnp.zeros_like(o[..., 0]) for o in own)
    end, p_end, head_ok, *ends = scan_x(backward, init, (pushed, *own), reverse=True)
    return (end, q, p_end, head_ok, *ends)


def _sliding_bodies(excess, pushed, vacant_next, load):
    """Trains moving towards +x along the last axis (Eq. 1 applied to a body).

    Args:
      excess: ``D - C`` per cell (push towards +x minus friction capacity).
      pushed: resting grains pushed towards +x or carrying a +x excess; the
        candidates form runs along the row.
      vacant_next: the next cell towards +x is vacant.
      load: N per cell (for the tolerance).

    A run whose last grain b has a vacant next cell slides when some suffix
    [j..b] of it has total excess > 0; the body is the *longest* such
    suffix: every grain x >= j* where j* is the first j with
    sum_{j..b} (D - C) > 0.  With prefix sums P of the run (P = 0 before its
    start), x is in the body iff min(0, min_{k < x} P(k)) < P(b).

    Returns ``(end, member)``: the index of each cell's run end, and whether
    the cell belongs to a sliding body.
    """
    end, q, p_end, head_ok, load_end = _chains(excess, pushed, vacant_next, (load,))
    tol = CARRY_TOL * (1.0 + load_end)
    return end, pushed & head_ok & (q < p_end - tol)


def _random_bodies(excess, pushed, vacant_next, load, uniform, tau, invert=None, z_shift=None):
    """The stochastic version: each chain's body slides with probability sigmoid(E / tau).

    ``E = P(b) - q(b) - tol`` is the chain's largest end-part excess (the
    Lindley carry at its head) less the exact rule's tolerance.  When it
    slides, the body is the exact rule's (the longest end part with total
    excess > tol) or, if there is none, the shortest end part with the
    largest excess.  Returns ``(end, member, logp)`` with ``logp`` the
    log-probability of the row's decisions (summed over heads).

    For :mod:`calibrate.estimators.coupled` (both ``None`` otherwise, and
    then nothing of them is compiled): ``invert``, bool like ``excess``,
    inverts the decision of every chain whose *head* (last cell) it marks,
    after the draw and before the body, the squeeze and the acceptance
    (marks on other cells do nothing); ``z_shift``, float like ``excess``,
    is added to the logit of the chain headed there (all zeros change
    nothing: ``z + 0 == z``), so ``d logp / d z_shift`` is ``fire - p`` at
    every head and 0 elsewhere.
    """
    nx = excess.shape[-1]
    end, q, p_end, head_ok, load_end = _chains(excess, pushed, vacant_next, (load,))
    tol = CARRY_TOL * (1.0 + load_end)
    q_end = jnp.take_along_axis(q, end, axis=-1)
    e = p_end - q_end - tol
    z = e / tau
    if z_shift is not None:
        z = z + jnp.take_along_axis(z_shift, end, axis=-1)
    fire = jnp.take_along_axis(uniform, end, axis=-1) < jax.nn.sigmoid(z)
    if invert is not None:
        fire = fire ^ jnp.take_along_axis(invert, end, axis=-1)
    body = jnp.where(e > 0, q < p_end - tol, q <= q_end)
    member = pushed & head_ok & fire & body
    is_head = pushed & head_ok & (end == jnp.arange(nx))
    lp = jnp.where(jax.lax.stop_gradient(fire), jax.nn.log_sigmoid(z), jax.nn.log_sigmoid(-z))
    return end, member, jnp.sum(jnp.where(is_head, lp, 0.0))


flip = lambda a: a[..., ::-1]  # a line view's -a view: the lines reversed


@dataclass(frozen=True)
class FrictionRule(Rule):
    """Gravity plus the horizontal-force / friction rule of Section 4 (module docstring).

    Build one with :meth:`build`; the ``moves``, ``ranks``, ``ndim`` and
    ``coin_bits`` follow from ``gravity``.

    Attributes:
      gravity: the gravity rule that moves first: :data:`jaxca.rules.moore.MOORE`
        (2D) or :data:`jaxca.rules.moore3d.MOORE3D` (cubic lattice).
      decide: ``"threshold"`` (Eq. 1, the paper's rule) or ``"random"``
        (sigmoid(E / tau) decisions, the score-function twin).
      push_k: half-grain geometry constant k (static), see
        :mod:`jaxca.forces`.
      step_thrust: add the step thrust W tan(beta) of step-edge grains to
        their push for the Eq. 1 test (docs/friction-model.md section 6a);
        ``False`` gives the rule without it, for comparison.
      disordered: quenched friction disorder (docs/friction-model.md section
        11): the traced ``Friction.sigma`` (>= 0) scales each
        site's base-contact mu by :func:`disorder_factor`, a mean-1
        log-normal drawn once per member and site from the member's key.
        At sigma = 0 the rule is the one without disorder, bit for bit.
      dynamic: dynamic friction (docs/friction-model.md section 13): a
        grain in motion (it arrived in its cell in the previous step,
        ``Context.moving``) is held by the dynamic coefficients
        ``Friction.mu_*_dynamic`` of its contacts, a grain at rest by the
        static ones; the disorder factor of a site scales both alike.  The
        state then carries the ``moving`` plane.  With every dynamic
        coefficient equal to its static one the rule is the static rule,
        bit for bit.
    """

    gravity: Rule = MOORE
    decide: str = "threshold"
    push_k: float = PUSH_K
    step_thrust: bool = True
    disordered: bool = False
    dynamic: bool = False

    @classmethod
    def build(cls, name, gravity, decide="threshold", **fields):
        """The rule ``name`` over ``gravity``: its moves, then one slide per horizontal direction."""
        n_axes = gravity.ndim - 1
        slides = tuple(offset(gravity.ndim, 1 + a, s) for a, s in directions(n_axes))
        ranks = gravity.ranks + (max(gravity.ranks) + 1,) * len(slides)
        return cls(name=name, moves=gravity.moves + slides, ranks=ranks, ndim=gravity.ndim,
                   coin_bits=gravity.coin_bits, gravity=gravity, decide=decide, **fields)

    def __post_init__(self):
        if self.decide not in DECISIONS:
            raise ValueError(f"decide must be one of {DECISIONS}, got {self.decide!r}")
        if self.ndim != self.gravity.ndim or self.moves[:self.first_slide - 1] != self.gravity.moves:
            raise ValueError(f"rule {self.name!r}: moves and ndim must extend its gravity rule's (use build)")
        if (self.disordered or self.dynamic) and self.decide != "threshold":
            raise ValueError(f"rule {self.name!r}: disorder and dynamic friction are built on the threshold rule")

    @property
    def axes(self):
        """The horizontal lattice axes (1 = x, 2 = y)."""
        return tuple(range(1, self.ndim))

    @property
    def first_slide(self):
        """Move index of the slide towards +x; +x, -x, +y, -y follow in that order."""
        return len(self.gravity.moves) + 1

    @property
    def extra_bits(self):
        return U_BITS * len(self.axes) if self.decide == "random" else 0

    @property
    def site_bits(self):
        return self.disordered

    @property
    def tracks_motion(self):
        return self.dynamic

    @property
    def param_names(self):
        return ("friction",) + (("tau",) if self.decide == "random" else ())

    def default_params(self):
        return {"friction": Friction(), **({"tau": 0.1} if self.decide == "random" else {})}

    def check_param(self, name, value):
        if name == "tau":
            v = np.asarray(value, dtype=float)
            ok = np.isfinite(v) & (v > 0)
            if not np.all(ok):
                bad = np.asarray(v, float)[~ok] if v.ndim else v.reshape(1)
                raise ValueError(f"tau must be finite and > 0, got {bad.reshape(-1)[0]:g}")
            return value
        if not isinstance(value, Friction):
            raise ValueError(f"the friction rule's coefficients are one jaxca.Friction (e.g. params={{'friction':"
                             f" jaxca.Friction(mu_grain=0.9)}}), got {type(value).__name__}")
        value.check()
        if not self.disordered and np.any(np.asarray(value.sigma) != 0):
            raise ValueError(f"sigma > 0 needs the disordered rule (jaxca.rules.with_disorder({self.name!r}));"
                             f" the {self.name!r} rule has no friction disorder")
        if self.dynamic:
            return value.resolved()
        full = value.resolved()
        for s, d in zip(COEFFICIENTS, DYNAMIC):
            if np.any(np.asarray(getattr(full, d), np.float32) != np.asarray(getattr(full, s), np.float32)):
                raise ValueError(f"a {d} below {s} needs the rule with dynamic friction"
                                 f" (jaxca.rules.with_dynamic({self.name!r})); the {self.name!r} rule has static"
                                 " friction only")
        return dataclasses.replace(value, **{d: None for d in DYNAMIC})  # nothing of them traced

    def forces(self, ctx):
        p = ctx.params
        if self.ndim > 2 and (ctx.glued is not None or "tilt_deg" in p):
            raise ValueError("the 3D friction rule has no tilt test or glued cells; use a 2D scene")
        weight = None
        if "tilt_deg" in p:
            th = jnp.deg2rad(p["tilt_deg"])
            weight = (jnp.cos(th), jnp.sin(th))
        fr = p["friction"]
        mu_grain, mu_floor, mu_wall = fr.mu_grain, fr.mu_floor, fr.mu_wall
        if self.dynamic:  # each grain's own coefficients: dynamic where it is in motion
            mu_grain, mu_floor, mu_wall = (jnp.where(ctx.moving, d, s) for s, d in (
                (fr.mu_grain, fr.mu_grain_dynamic), (fr.mu_floor, fr.mu_floor_dynamic),
                (fr.mu_wall, fr.mu_wall_dynamic)))
        f = force_pass(
            ctx.occ, ctx.solid, mu_grain, mu_floor,
            mu_wall if ctx.solid is not None else None,
            weight=weight, glued=ctx.glued, k=self.push_k,
            mu_factor=disorder_factor(ctx.site, fr.sigma) if self.disordered else None,
        )
        if self.step_thrust:
            # Eq. 1 on a step (docs section 6a): the grain's own weight
            # pushes it down the step with W tan(beta).  A criterion only: a
            # step that holds carries its grain straight down, so the thrust
            # is not handed on to the supports.
            f = f._replace(pushes=f.pushes + f.thrusts)
        return f

    def _bodies(self, ctx, excess, pushed, vacant_next, load, axis, flipped):
        """Sliding bodies along one line view (+a, or -a on flipped lines): ``(end, member, logp)``.

        The random decision reads two optional entries of ``ctx.params``
        (not rule parameters; only :mod:`calibrate.estimators.coupled` passes
        them, and without them the rule is unchanged): ``"flip"``, bool
        ``(2 * n_axes, *shape)``, and ``"z_shift"``, float32 of that shape,
        one lattice per slide direction (+x, -x, +y, -y, as the slide moves),
        handed to :func:`_random_bodies` as ``invert`` and ``z_shift``.
        """
        if self.decide == "threshold":
            end, member = _sliding_bodies(excess, pushed, vacant_next, load)
            return end, member, jnp.zeros((), load.dtype)
        half = (ctx.extra >> (U_BITS * (axis - 1))) & ((1 << U_BITS) - 1)
        u = (half.astype(jnp.float32) + 0.5) / float(1 << U_BITS)
        view = lambda a: line_view(a, axis, flipped, flat=True)
        slot = 2 * (axis - 1) + int(flipped)
        extra = {k: view(ctx.params[n][slot]) if n in ctx.params else None
                 for k, n in (("invert", "flip"), ("z_shift", "z_shift"))}
        return _random_bodies(excess, pushed, vacant_next, load, view(u), ctx.params["tau"], **extra)

    def _trains(self, ctx, f, axis):
        """Trains along one axis, in the line view: ``((in_p, end_p, in_m, end_m), logp)`` (-a ones flipped)."""
        a = axis - 1
        L = lambda x: line_view(x, axis, flat=True)
        push, resist, load, rest = L(f.pushes[a]), L(f.resist), L(f.load), L(f.at_rest)
        c_p, c_m = L(f.carry[2 * a]), L(f.carry[2 * a + 1])
        vac_p = L(~ctx.blocked_at(offset(self.ndim, axis, 1)))
        vac_m = L(~ctx.blocked_at(offset(self.ndim, axis, -1)))
        # The pushed chain: resting grains pushed towards +a (or carrying an
        # excess that way); its sliding body is the longest end part whose
        # total push exceeds its total friction.
        push_p = rest & ((c_p > 0) | (push > 0))
        push_m = rest & ((c_m > 0) | (push < 0))
        end_p, in_p, lp_p = self._bodies(ctx, push - resist, push_p, vac_p, load, axis, False)
        end_m, in_m, lp_m = self._bodies(ctx, flip(-push - resist), flip(push_m), flip(vac_m), flip(load), axis, True)
        squeezed = in_p & flip(in_m)
        in_p = in_p & _no_squeezed(in_p, end_p, squeezed)
        in_m = in_m & _no_squeezed(in_m, end_m, flip(squeezed))
        return (in_p, end_p, in_m, end_m), lp_p + lp_m

    def _one_direction(self, ctx, f, trains):
        """Step 4: a grain in an x-train and a y-train keeps the train along its force's axis."""
        shape = ctx.occ.shape
        member = [line_unview(t[0], ax, shape=shape) | line_unview(t[2], ax, True, shape)
                  for t, ax in zip(trains, self.axes)]
        score = [jnp.abs(f.pushes[a]) + f.carry[2 * a] + f.carry[2 * a + 1] for a in (0, 1)]
        prefer_x = (score[0] > score[1]) | ((score[0] == score[1]) & ((ctx.coin & 1) == 1))
        both = member[0] & member[1]
        out = []
        for axis, lose, (in_p, end_p, in_m, end_m) in zip(self.axes, (both & ~prefer_x, both & prefer_x), trains):
            lost = line_view(lose, axis, flat=True)
            in_p = in_p & _no_squeezed(in_p, end_p, lost)
            in_m = in_m & _no_squeezed(in_m, end_m, flip(lost))
            out.append((in_p, end_p, in_m, end_m))
        return out

    def propose(self, ctx):
        shape = ctx.occ.shape
        # Stored once each (materialise): the gravity moves, the forces and the trains feed many later fusions.
        choice = materialise(self.gravity.propose(ctx)[0], ctx.t)
        f = materialise(self.forces(ctx), ctx.t)
        trains, logps = materialise(tuple(zip(*[self._trains(ctx, f, axis) for axis in self.axes])), ctx.t)
        if len(self.axes) > 1:
            trains = self._one_direction(ctx, f, trains)
        for a, (axis, (in_p, end_p, in_m, end_m)) in enumerate(zip(self.axes, trains)):
            idx = jnp.arange(in_p.shape[-1])
            head_p = line_unview(in_p & (end_p == idx), axis, shape=shape)
            head_m = line_unview(in_m & (end_m == idx), axis, True, shape)
            slide = self.first_slide + 2 * a
            choice = jnp.where(choice > 0, choice, jnp.where(head_p, slide, jnp.where(head_m, slide + 1, 0)))
        # aux: (in_p, end_p, in_m, end_m) per axis in the line views, the resting grains, the contact mu, log pi.
        aux = tuple(x for t in trains for x in t) + (f.at_rest, f.contact_mu, functools.reduce(jnp.add, logps))
        return choice.astype(jnp.int8), aux

    def followers(self, ctx, aux, accepted, reads=False):
        """The movers of every move (trains and carried stacks, module docstring steps 6 and 7).

        With ``reads`` (static) it returns ``(movers, reads)`` instead, the
        movers unchanged bit for bit: ``reads`` maps each coefficient whose
        value the disorder factor scales (``mu_grain``, ``mu_floor``, and with
        dynamic friction ``mu_grain_dynamic``, ``mu_floor_dynamic``) to the
        bool lattice of the cells whose factor-scaled contact mu of that
        coefficient entered a threshold test this step (:meth:`site_reads`).
        """
        shape = ctx.occ.shape
        contact_mu = aux[-2]
        goes = []
        for a, axis in enumerate(self.axes):
            in_p, end_p, in_m, end_m = aux[4 * a: 4 * a + 4]
            acc_p = line_view(accepted[self.first_slide - 1 + 2 * a], axis, flat=True)
            acc_m = line_view(accepted[self.first_slide + 2 * a], axis, True, flat=True)
            goes.append(line_unview(in_p & jnp.take_along_axis(acc_p, end_p, axis=-1), axis, shape=shape))
            goes.append(line_unview(in_m & jnp.take_along_axis(acc_m, end_m, axis=-1), axis, True, shape))
        out = list(accepted)
        goes = materialise(goes, ctx.t)
        if not reads:
            out[self.first_slide - 1:] = _carry_stacks(ctx, accepted, self.moves, goes, contact_mu)
            return out
        out[self.first_slide - 1:], gated = _carry_stacks(ctx, accepted, self.moves, goes, contact_mu, gated=True)
        return out, self.site_reads(ctx, aux[-3], gated)

    def site_reads(self, ctx, at_rest, gated):
        """Which cells' factor-scaled coefficients entered a threshold test this step, per coefficient.

        A cell's contact mu (:func:`jaxca.forces.contact_mu`, times its
        disorder factor) enters the step in two places only: ``C = mu N`` of
        a *resting grain* (``at_rest``), which feeds the Lindley carries (a
        ``max(0, .)``), the pushed chains and the body test ``sum (D - C) >
        tol``, the wall's normal force and, in 3D, the x-or-y choice; and
        the carried-stack gate (``gated``: the candidates, grains resting on
        a sliding grain and making no move of their own, whose ``cmu >= m``
        was compared; the body's side of the gate is a train cell, a resting
        grain).  Everywhere else the contact mu is multiplied by a zero load
        or masked out, so the cell's factor is not read.  The coefficient a
        read cell reads is ``mu_floor`` where the cell below is solid (or
        the floor) and not glued, ``mu_grain`` elsewhere; with dynamic
        friction the ``_dynamic`` one where the grain is in motion.  The wall
        coefficient is not scaled by the factor (docs/friction-model.md
        section 11) and has no entry.  Returns ``{name: bool lattice}``.
        """
        solid = ctx.solid if ctx.solid is not None else jnp.zeros_like(ctx.occ)
        glued = ctx.glued if ctx.glued is not None else jnp.zeros_like(ctx.occ)
        floor = below(solid, True) & ~below(glued, False)
        read = at_rest | gated
        out = {"mu_grain": read & ~floor, "mu_floor": read & floor}
        if self.dynamic:
            out = {k: v for n, m in out.items()
                   for k, v in ((n, m & ~ctx.moving), (n + "_dynamic", m & ctx.moving))}
        return out


def run_has(cand, member):
    """Per cell, along the last axis: it is a ``member`` and its run of ``member`` cells, up to it, holds a ``cand``.

    ``cand``, ``member``: bool ``(..., n)``, leading axes batch axes (the
    line views); returns bool ``(..., n)``.  One forward walk over each
    line (:func:`jaxca.lattice.scan_x`).
    """
    def walk(acc, x):
        m, c = x
        acc = m & (acc | c)
        return acc, acc

    return scan_x(walk, jnp.zeros_like(member[..., 0]), (member, cand))


def at_run_end(member, value):
    """Per cell, along the last axis: ``value`` at the first non-``member`` cell after it.

    ``member``, ``value``: bool ``(..., n)``, leading axes batch axes (the
    line views); returns bool ``(..., n)``.  For a cell of a run of
    ``member`` cells that is the cell just past the run; ``False`` where no
    such cell is left on the line (the run reaches the domain's edge).  One
    backward walk that hands the value back along the run (no gather).
    """
    def walk(nxt, x):
        m, v = x
        return jnp.where(m, nxt, v), nxt

    return scan_x(walk, jnp.zeros_like(member[..., 0]), (member, value), reverse=True)


def _carry_stacks(ctx, accepted, moves, goes, contact_mu, gated=False):
    """Grains resting on a sliding grain slide with it, bottom-up over layers (module docstring, step 7).

    A grain whose cell below (B) slides in direction j and that makes no
    move of its own is carried one cell that way when (a) grain-grain
    friction holds it to the body at least as well as the body is held
    where it slides (its own contact mu, mu_grain, >= the body's contact mu:
    mu_floor for a body on the floor; both scaled by their sites' disorder
    factors in the disordered rule), and (b) the run of carried or sliding grains of its line
    that it belongs to ends at a free cell: vacant, not solid, and the
    target of no accepted move (or the target of that run's own train
    head).  A free cell claimed from two or more directions goes to none,
    so every cell receives at most one grain.

    ``goes``: the train movers per direction (+x, -x[, +y, -y]).  Returns
    the movers of the slide moves, trains and carried stacks together; with
    ``gated`` (static) also the bool lattice of the candidates whose
    contact mu the gate (a) compared, as ``(movers, gated)``.
    """
    occ = ctx.occ
    taken = functools.reduce(
        jnp.logical_or, [neighbour(a, tuple(-o for o in d), False) for a, d in zip(accepted, moves)])
    busy = functools.reduce(jnp.logical_or, list(accepted) + list(goes))
    free = ~occ & ~taken
    if ctx.solid is not None:
        free = free & ~ctx.solid
    dirs = directions(occ.ndim - 1)

    # Layer views: direction j moves along layer axis dirs[j][0], flipped for -.
    view = lambda a, j: line_view(a, dirs[j][0], dirs[j][1] < 0)
    unview = lambda a, j: line_unview(a, dirs[j][0], dirs[j][1] < 0)

    def layer(carry, x):
        belows, mus = carry
        o, bz, fr, trains, cmu = x
        # cmu: the candidate's own contact mu, grain on grain (mu_grain, times its site's disorder factor).
        tested = [o & b & ~bz for b in belows]
        cands = [c & (cmu >= m) for c, m in zip(tested, mus)]
        # In each direction's view (moving towards +last axis): the runs of carried or sliding grains.
        c_v = [view(c, j) for j, c in enumerate(cands)]
        t_v = [view(t, j) for j, t in enumerate(trains)]
        f_v = [view(fr, j) for j in range(len(dirs))]
        runs = [c | t for c, t in zip(c_v, t_v)]
        # A free cell just past a run that holds a candidate is claimed; one claimed from two or more
        # directions goes to none.
        has = grouped(run_has, c_v, runs)
        claims = functools.reduce(jnp.add, [unview(f & shift_x(h, -1, False), j).astype(jnp.int32)
                                            for j, (f, h) in enumerate(zip(f_v, has))])
        clash = claims > 1
        # A run moves when the cell past it is (free or its own train head's target) and claimed only once.
        end_ok = [(f | shift_x(t, -1, False)) & ~view(clash, j) for j, (f, t) in enumerate(zip(f_v, t_v))]
        ok = grouped(at_run_end, runs, end_ok)
        moving = [t | (c & unview(r & k, j)) for j, (c, t, r, k) in enumerate(zip(cands, trains, runs, ok))]
        # The body's contact mu rides up the stack; a train cell starts its own.
        new_mus = [jnp.where(t, cmu, m) for t, m in zip(trains, mus)]
        if gated:
            return (moving, new_mus), (jnp.stack(moving), functools.reduce(jnp.logical_or, tested))
        return (moving, new_mus), jnp.stack(moving)

    layer_shape = occ.shape[1:]
    zb = [jnp.zeros(layer_shape, bool)] * len(dirs)
    zm = [jnp.zeros(layer_shape, contact_mu.dtype)] * len(dirs)
    _, ys = jax.lax.scan(layer, (zb, zm), (occ, busy, free, jnp.stack(goes, axis=1), contact_mu))
    mv = ys[0] if gated else ys
    movers = [mv[:, j] for j in range(len(dirs))]
    return (movers, ys[1]) if gated else movers


def _no_squeezed(in_train, end, squeezed):
    """Per train cell: does the train it belongs to contain no squeezed grain?  (Outside trains: unspecified.)

    A train is a maximal run of ``in_train`` along the line: it is a chain's
    end part, and the cell past its head (``end``) is vacant, so no two
    trains touch.  One forward walk ORs ``squeezed`` over each run so far
    (:func:`run_has`); its value at the head covers the whole train.
    (Every caller ANDs the result with ``in_train``.)
    """
    return ~jnp.take_along_axis(run_has(squeezed, in_train), end, axis=-1)


FRICTION = FrictionRule.build("friction", MOORE)
"""The paper's friction rule on a 2D lattice: moves 1-3 Moore, 4 slide +x, 5 slide -x; ranks 0, 1, 1, 2, 2."""

STOCHASTIC_FRICTION = FrictionRule.build("friction-stochastic", MOORE, "random")
""":data:`FRICTION` with random slide decisions (16 extra bits per cell), for :mod:`calibrate.estimators.score`."""

FRICTION3D = FrictionRule.build("friction3d", MOORE3D)
"""The friction rule on a cubic lattice: moves 1-9 3D Moore, 10-13 slides +x, -x, +y, -y (rank 3)."""

STOCHASTIC_FRICTION3D = FrictionRule.build("friction3d-stochastic", MOORE3D, "random")
""":data:`FRICTION3D` with random slide decisions (32 extra bits per cell: x low, y high)."""

FRICTION_DISORDER = FrictionRule.build("friction-disorder", MOORE, disordered=True)
""":data:`FRICTION` with quenched friction disorder, of width ``Friction.sigma`` (traced)."""

FRICTION3D_DISORDER = FrictionRule.build("friction3d-disorder", MOORE3D, disordered=True)
""":data:`FRICTION3D` with quenched friction disorder, of width ``Friction.sigma`` (traced)."""


@functools.lru_cache(maxsize=None)
def threshold_rule(ndim: int, disordered: bool = False, dynamic: bool = False) -> FrictionRule:
    """The threshold friction rule (Eq. 1) of a lattice dimension, with or without disorder and dynamic friction.

    One object per combination (so one compiled runner each): ``FRICTION``,
    ``FRICTION_DISORDER``, ``FRICTION3D``, ``FRICTION3D_DISORDER``, and their
    dynamic forms, named with a ``-dynamic`` suffix (``friction-dynamic``,
    ``friction3d-disorder-dynamic``).
    """
    if ndim not in (2, 3):
        raise ValueError(f"the friction rule is 2D or 3D, got ndim {ndim!r}")
    plain = {(2, False): FRICTION, (2, True): FRICTION_DISORDER, (3, False): FRICTION3D,
             (3, True): FRICTION3D_DISORDER}[ndim, bool(disordered)]
    if not dynamic:
        return plain
    return FrictionRule.build(plain.name + "-dynamic", plain.gravity, disordered=plain.disordered, dynamic=True)


def _threshold_form(rule: Rule, what: str) -> FrictionRule:
    if not isinstance(rule, FrictionRule):
        raise ValueError(f"{what} applies to the friction rules, not to {rule.name!r}")
    if rule.decide != "threshold":
        raise ValueError(f"{what} is built on the threshold rules, not on {rule.name!r}")
    return rule


def with_disorder(rule: Rule) -> FrictionRule:
    """The quenched-disorder form of a friction rule (``FRICTION`` -> ``FRICTION_DISORDER``); ``ValueError`` otherwise."""
    rule = _threshold_form(rule, "friction disorder")
    return threshold_rule(rule.ndim, True, rule.dynamic)


def with_dynamic(rule: Rule) -> FrictionRule:
    """The dynamic-friction form of a threshold friction rule (``FRICTION`` -> ``friction-dynamic``)."""
    rule = _threshold_form(rule, "dynamic friction")
    return threshold_rule(rule.ndim, rule.disordered, True)
