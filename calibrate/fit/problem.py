"""The fit problem: which friction coefficients are fitted against which crest, judged by the exact CA.

A :class:`Problem` holds the target crest, the scene, the coefficients that
are fitted (``names``) and those held (``base``), the bounds, the base seed
and the friction disorder width sigma.  A solver moves a point ``x``: the
fitted coefficients as a vector in ``names`` order (unit mu).
:meth:`Problem.params` turns ``x`` into the :class:`jaxca.Friction` the
exact CA (:func:`calibrate.judge.crest_at`) and the gradient estimators
take; every evaluation of the fit goes through it.  A result records the
coefficients as a dict (:meth:`Problem.record`: ``mu_grain``, ``mu_floor``,
``mu_wall``, and ``disorder`` for sigma where the fit ran with it);
:func:`as_friction` reads such records back.

The loss (:mod:`calibrate.loss`, paper Table 3 target by default) and the
scaled residuals of Gauss-Newton are of the same crest::

    r_q = sqrt(w_q) (c_q - t_q) / t_q,    L = sum_q r_q^2,    q in {width, height}

(``L`` is computed as :func:`calibrate.loss.loss` writes it, ``w (e)^2``,
so the two agree to rounding.)
"""
from __future__ import annotations

from dataclasses import dataclass

import jax
import jax.numpy as jnp
import numpy as np

from calibrate.judge import crest_at, default_scene
from calibrate.loss import loss
from calibrate.targets import EXPERIMENT, Target
from jaxca.coefficients import COEFFICIENTS, DYNAMIC, Friction, check_field, check_mu_wall_read
from jaxca.lattice import CELL_MM
from jaxca.paper import MEASURED_MU
from jaxca.scenes import Scene

MU_NAMES = COEFFICIENTS + DYNAMIC
"""Every coefficient a fit can hold or fit: the static ones and the dynamic ones."""

FIT = {"static": ("mu_grain", "mu_floor"), "dynamic": ("mu_grain_dynamic", "mu_floor_dynamic")}
"""The two fits by name: the static coefficients, or the dynamic ones with the static held (the main job)."""

FIT_NAMES = FIT["static"]
"""What a fit fits unless told otherwise (the main job, :func:`calibrate.fit.newton_fit`, fits ``FIT["dynamic"]``)."""

BOUNDS = {"mu_grain": (0.1, 1.5), "mu_floor": (0.1, 1.5), "mu_wall": (0.1, 1.5),
          **{n: (0.05, 1.5) for n in DYNAMIC}}
"""Box the fit searches, per coefficient (the range of the paper's Table 4
and of granular friction in general; below 0.1 the pile runs away).  A
dynamic coefficient's box is 0.05 to its static coefficient, as the fit
holds it (:attr:`Problem.box`): dynamic friction never holds more than
static, and below 0.05 the moving grains of the rice pipe reach the
domain's edge."""



def scaled_residuals(crest, target: Target):
    """``(w, r)``: the residual scale ``w_q = sqrt(weight_q) / t_q`` and ``r = w (crest - t)``, float64 ``(2,)``."""
    t = np.array([target.width_mm, target.height_mm], np.float64)
    w = np.sqrt(np.array([target.width_weight, target.height_weight], np.float64)) / t
    return w, w * (np.asarray(crest, np.float64) - t)


def to_mu(theta, names, box=None) -> dict:
    """Bounded coefficients ``mu = lo + (hi - lo) sigmoid(theta)``: jnp on jax arrays (differentiable), else numpy.

    ``box``: ``{name: (lo, hi)}`` (default :data:`BOUNDS`)."""
    xp = jnp if isinstance(theta, jax.Array) else np
    box = box or BOUNDS
    return {n: box[n][0] + (box[n][1] - box[n][0]) / (1 + xp.exp(-theta[i])) for i, n in enumerate(names)}


def from_mu(mu, names, box=None) -> np.ndarray:
    """The inverse of :func:`to_mu` (clipped a little inside the box)."""
    out = []
    for n in names:
        lo, hi = (box or BOUNDS)[n]
        f = np.clip((mu[n] - lo) / (hi - lo), 1e-4, 1 - 1e-4)
        out.append(np.log(f / (1 - f)))
    return np.array(out)


def _friction(values) -> Friction:
    return Friction(**{("sigma" if k == "disorder" else k): v for k, v in values.items()})


def as_friction(mus) -> Friction:
    """A list of coefficient dicts as a fit records them (``disorder`` the width sigma) as one batched Friction."""
    return Friction.stack([_friction(m) for m in mus])


def validate(mu, target, validate_seeds, seed, scene):
    """The reported result of every fit: the exact CA at ``mu`` (a dict as a fit records it) on fresh seeds.

    Returns ``(exact, loss)`` where ``exact`` holds ``width_mm`` and
    ``height_mm`` (``mean``, ``sem``), ``seeds``, ``edge_hit_fraction``,
    ``settled_fraction`` and ``error_mm`` against the target.
    """
    check = crest_at(as_friction([mu]), seeds=validate_seeds, seed=seed + 1, scene=scene)
    exact = {
        "width_mm": {"mean": float(check["width_mm"][0]), "sem": float(check["width_sem"][0])},
        "height_mm": {"mean": float(check["height_mm"][0]), "sem": float(check["height_sem"][0])},
        "seeds": validate_seeds,
        "edge_hit_fraction": float(check["edge_hit"][0]),
        "settled_fraction": float(check["settled"][0]),
        "error_mm": {"width": float(check["width_mm"][0] - target.width_mm),
                     "height": float(check["height_mm"][0] - target.height_mm)},
    }
    return exact, float(loss(check["width_mm"][0], check["height_mm"][0], target))


def reachability_warning(target: Target, scene) -> str | None:
    """A warning when no model can reach ``target`` on ``scene`` (grains only fall, floors only spread).

    The crest can be no higher than the initial column and no narrower than
    the initial footprint.  Returns ``None`` when neither bound is broken.
    """
    init = np.asarray(scene.init, bool)
    top = (init.any(axis=tuple(range(1, init.ndim))).nonzero()[0].max() + 1) * CELL_MM if init.any() else 0.0
    foot = init[0].nonzero()[0]
    width = (foot.max() - foot.min() + 1) * CELL_MM if foot.size else 0.0
    msgs = []
    if target.height_mm > top:
        msgs.append(f"the target crest ({target.height_mm:g} mm) is higher than the column ({top:g} mm)")
    if target.width_mm < width:
        msgs.append(f"the target crest ({target.width_mm:g} mm) is narrower than the initial footprint ({width:g} mm)")
    if not msgs:
        return None
    return "no model can reach the target: " + "; ".join(msgs) + ". The fit reports the best attainable crest."


def fit_names(spec) -> tuple:
    """The fitted coefficients of ``spec``: ``"static"``, ``"dynamic"`` (:data:`FIT`), or a sequence of names
    (or one comma-separated string of them)."""
    if isinstance(spec, str):
        spec = FIT.get(spec.strip(), [n.strip() for n in spec.split(",") if n.strip()])
    return tuple(spec)


def _check_names(names, scene):
    if not names:
        raise ValueError(f"nothing to fit: give static, dynamic or names from {', '.join(MU_NAMES)}")
    for n in names:
        if n not in BOUNDS:
            raise ValueError(f"cannot fit {n!r}; choose static, dynamic or names from {', '.join(MU_NAMES)}")
    if len(set(names)) != len(names):
        raise ValueError(f"repeated coefficient in {names}")
    for n in ("mu_wall", "mu_wall_dynamic"):
        if n in names:
            check_mu_wall_read(scene)
    for s, d in zip(COEFFICIENTS, DYNAMIC):
        if s in names and d in names:
            raise ValueError(f"fit {s} or {d}, not both: the dynamic coefficient is held at or below the static one,"
                             " which the fit would move")


@dataclass(frozen=True)
class Problem:
    """A fit's problem, checked once by :meth:`make`; the solvers only read it."""

    target: Target
    scene: Scene
    names: tuple  # the fitted coefficients, the order of every x
    base: dict  # every coefficient (mu_grain, mu_floor, mu_wall; "disorder": sigma when set): the held values
    seed: int  # base seed: the search's keys; validation seed + 1
    sigma: float | None = None  # the exact CA's friction disorder width; None: the paper's rule
    box: dict | None = None  # {name: (lo, hi)} of the fitted coefficients (default BOUNDS)
    unidentified: np.ndarray | None = None  # (n,) where a coefficient the crest does not move is reported

    @classmethod
    def make(cls, target: Target = EXPERIMENT, names=FIT_NAMES, *, start=None, scene=None, seed=0, sigma=None,
             bounded=True) -> Problem:
        """The problem, every argument checked (``ValueError``, one line).

        ``start``: coefficients to start from (the paper's measured mu where
        silent; a fitted dynamic coefficient starts at half its static one,
        and is reported at the static one if the crest does not identify
        it: :attr:`unidentified`); with
        ``bounded`` it must lie inside the box (:data:`BOUNDS`, a dynamic
        coefficient's capped at its static one).  ``names``: the fitted
        coefficients, or ``"static"`` / ``"dynamic"`` (:data:`FIT`).
        ``sigma``: ``None`` (the paper's rule) or the fixed quenched friction
        disorder width of every exact run.  ``scene``: a jaxca Scene
        (default :func:`calibrate.judge.default_scene`).
        """
        names = fit_names(names)
        if scene is not None and not isinstance(scene, Scene):
            raise ValueError(f"scene must be a jaxca Scene (jaxca.scenes) or None, got {type(scene).__name__}")
        scene = scene or default_scene()
        _check_names(names, scene)
        unknown = sorted(set(start or {}) - set(MU_NAMES))
        if unknown:
            raise ValueError(f"start names {unknown}; a start gives only {list(MU_NAMES)} (the disorder is its own"
                             " argument, sigma)")
        base = dict(MEASURED_MU, **(start or {}))
        for s, d in zip(COEFFICIENTS, DYNAMIC):
            if s in names and d in base:
                raise ValueError(f"a start for {d} holds it while {s} is fitted: fit the static coefficients with"
                                 " static friction only, or fit the dynamic ones")
        unmoved = {n: base[n] for n in names if n in base}
        for d in DYNAMIC:
            if d in names:  # unidentified, it is the static coefficient (no dynamic friction); searched from half
                unmoved[d] = base[d[:-len("_dynamic")]]
                base.setdefault(d, 0.5 * unmoved[d])
        Friction(**base).check()
        if sigma is not None:
            check_field("sigma", sigma)
            base["disorder"] = float(sigma)
        box = {n: (BOUNDS[n][0], min(BOUNDS[n][1], base[n[:-len("_dynamic")]])) if n in DYNAMIC else BOUNDS[n]
               for n in names}
        for n in names if bounded else ():
            lo, hi = box[n]
            if not lo <= base[n] <= hi:
                raise ValueError(f"the start {n} = {base[n]:g} lies outside the fit's bounds [{lo:g}, {hi:g}]")
        if not isinstance(target, Target):
            raise ValueError(f"target must be a calibrate.targets.Target (width_mm, height_mm, weights), got"
                             f" {type(target).__name__} {target!r}")
        if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or not 0 <= seed < 2**32:
            raise ValueError(f"seed must be an integer in [0, 2**32), got {seed!r}")
        return cls(target, scene, names, base, seed, None if sigma is None else float(sigma), box,
                   np.array([unmoved[n] for n in names], np.float64))

    # ---------------------------------------------------------------- x and the exact CA's parameters

    @property
    def x0(self) -> np.ndarray:
        """The start: the fitted coefficients of ``base``, float64 ``(n,)``."""
        return np.array([self.base[n] for n in self.names], np.float64)

    @property
    def bounds(self):
        """``(lo, hi)``, float64 ``(n,)`` each: the box over the fitted coefficients (:attr:`box`)."""
        box = self.box or BOUNDS
        return tuple(np.array([box[n][i] for n in self.names]) for i in (0, 1))

    @property
    def held(self) -> dict:
        """The coefficients the fit holds, ``{name: value}`` (static and dynamic; not sigma)."""
        return {n: v for n, v in self.base.items() if n in MU_NAMES and n not in self.names}

    def params(self, x) -> Friction:
        """The friction coefficients at ``x`` (fitted values in ``names`` order), the held ones from ``base``."""
        return _friction(self._values(x))

    def record(self, x) -> dict:
        """Every coefficient at ``x`` as floats, as a result records them."""
        return {n: float(v) for n, v in self._values(x).items()}

    def _values(self, x) -> dict:
        return dict(self.base, **{n: float(v) for n, v in zip(self.names, x)})

    def fitted(self, x) -> dict:
        """``{name: value}`` of the fitted coefficients at ``x`` (a trace row's ``mu``)."""
        return {n: float(v) for n, v in zip(self.names, x)}

    def text(self, x) -> str:
        """``x`` for a progress line, e.g. ``mu_grain=0.9000, mu_floor=0.4300``."""
        return ", ".join(f"{n}={v:.4f}" for n, v in zip(self.names, x))

    def to_theta(self, x) -> np.ndarray:
        """Sigmoid coordinates of ``x`` (:func:`from_mu`), float64 ``(n,)``."""
        return from_mu(dict(zip(self.names, x)), self.names, self.box)

    def from_theta(self, theta) -> dict:
        """``{name: mu}`` at sigmoid coordinates ``theta`` (:func:`to_mu`; jnp on jax arrays, differentiable)."""
        return to_mu(theta, self.names, self.box)

    # ---------------------------------------------------------------- the exact CA

    def evaluate(self, xs, seeds, *, seed=None, stop_at_edge=True) -> dict:
        """Exact crests at the points ``xs``: one compiled ensemble, common random numbers (:func:`crest_at`)."""
        return crest_at(Friction.stack([self.params(x) for x in xs]), seeds=seeds,
                        seed=self.seed if seed is None else seed, scene=self.scene, stop_at_edge=stop_at_edge)

    def loss(self, width_mm, height_mm):
        """The crest loss against the target (:func:`calibrate.loss.loss`): ``sum r^2`` of :meth:`residuals`."""
        return loss(width_mm, height_mm, self.target)

    def losses(self, ev) -> np.ndarray:
        """The loss of each point of an evaluation; ``inf`` where grains reached the domain edge (no fit)."""
        return np.where(ev["edge_hit"] > 0, np.inf, self.loss(ev["width_mm"], ev["height_mm"]))

    def residuals(self, crest) -> np.ndarray:
        """The scaled residuals ``r`` of (width, height) ``crest`` (:func:`scaled_residuals`)."""
        return scaled_residuals(crest, self.target)[1]

    def validate(self, x, seeds):
        """:func:`validate` at ``x``: ``(exact, loss)`` of the exact CA on ``seeds`` fresh seeds."""
        return validate(self._values(x), self.target, seeds, self.seed, self.scene)

    def ids(self) -> dict:
        """What a checkpoint records of the target and the scene, so a fit never resumes on another one."""
        t, s = self.target, self.scene
        return {"target": [t.width_mm, t.height_mm, t.width_weight, t.height_weight],
                "scene": [s.name, list(s.shape), int(s.n_grains)]}
