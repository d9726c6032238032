"""Each fit method's settings and their defaults, written once, checked when made.

A config is a frozen dataclass whose ``__post_init__`` raises
:class:`SettingError` (a ``ValueError`` naming the field) for a bad value,
so a fit is refused before any work.  ``python -m calibrate fit`` reads
the defaults for its help and its fill-in: ``FLAGS`` maps a command-line
option to the field it sets where their names differ, and ``DIMS`` holds
the command line's defaults for a 2D or 3D scene where they differ from
the fields' (a 3D exact run costs about 30 times a 2D one,
docs/3d/README.md).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, fields
from typing import ClassVar

import numpy as np

from calibrate.judge import SIGMA

__all__ = ["CONFIGS", "CmaConfig", "GridConfig", "NewtonConfig", "RelaxedConfig", "ScoreConfig", "SettingError"]


class SettingError(ValueError):
    """A bad setting: ``field`` is the config field, ``rule`` what it must be, ``value`` what it was."""

    def __init__(self, field, rule, value):
        self.field, self.rule, self.value = field, rule, value
        super().__init__(f"{field} {rule}, got {value}")


@dataclass(frozen=True)
class FitConfig:
    """What every method has: the size of the final exact check (fresh seeds)."""

    validate_seeds: int = 256

    INTS: ClassVar[dict] = {}  # integer fields, each with its lowest value
    POSITIVE: ClassVar[tuple] = ()  # float fields that must be finite and > 0 (None: the field's own default)
    AT_MOST: ClassVar[dict] = {}  # float fields in (0, hi]
    FLAGS: ClassVar[dict] = {}  # command-line option (dest) -> field, where they differ
    DIMS: ClassVar[dict] = {}  # {dim: {field: the command line's default}}
    CHECKPOINTS: ClassVar[bool] = False  # the fit saves a checkpoint after every iteration and resumes from it

    def __post_init__(self):
        for n, lo in self.INTS.items():
            v = getattr(self, n)
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < lo:
                raise SettingError(n, f"must be an integer >= {lo}", repr(v))
        for n in self.POSITIVE:
            v = getattr(self, n)
            if v is not None and not (math.isfinite(v) and v > 0):
                raise SettingError(n, "must be finite and > 0", v)
        for n, hi in self.AT_MOST.items():  # 2 h fits in every coefficient's box
            v = getattr(self, n)
            if not (math.isfinite(v) and 0 < v <= hi):
                raise SettingError(n, f"must be in (0, {hi:g}]", v)

    @classmethod
    def defaults(cls, dim=None) -> dict:
        """Every field's default, with the command line's for a ``dim``-D scene (``DIMS``) where given."""
        return {**{f.name: f.default for f in fields(cls)}, **cls.DIMS.get(dim, {})}

    def ensemble(self, n) -> int:
        """Members of the largest exact ensemble the search runs at once, fitting ``n`` coefficients."""
        return self.seeds


@dataclass(frozen=True)
class NewtonConfig(FitConfig):
    """Gauss-Newton on the exact disordered CA (:mod:`calibrate.fit.newton`).

    ``seeds``: members per evaluated point in the near mode (3D: 8 gives a
    diameter sem near 0.2 mm); the far mode uses half.  ``h``: the
    finite-difference step in mu (the forward step far, the half width of
    the central difference near).  ``max_step``: the trust region, in mu,
    per coefficient and iteration.  ``sigma``: the exact CA's quenched
    friction disorder width (fixed, not fitted; 0 is the paper's rule,
    whose staircase leaves the Jacobian zero or meaningless).
    """

    iters: int = 8
    seeds: int = 8
    h: float = 0.05
    max_step: float = 0.4
    sigma: float | None = SIGMA
    validate_seeds: int = 64

    INTS = {"iters": 1, "seeds": 2, "validate_seeds": 1}
    AT_MOST = {"h": 0.2, "max_step": 1.4}
    FLAGS = {"fd_step": "h"}
    DIMS = {2: {"seeds": 16, "validate_seeds": 256}}  # a 2D width's member std is 3 to 6 mm: a sem near 1 mm at 16

    def ensemble(self, n):
        return self.seeds * (2 * n + 1)


@dataclass(frozen=True)
class GridConfig(FitConfig):
    """The grid search (:mod:`calibrate.fit.grid`): ``points`` per coefficient, ``rounds`` of refinement,
    ``seeds`` members per point; ``sigma``: ``None`` (the paper's rule) or the exact CA's disorder width."""

    points: int = 7
    rounds: int = 3
    seeds: int = 32
    sigma: float | None = None

    INTS = {"points": 2, "rounds": 1, "seeds": 1, "validate_seeds": 1}
    FLAGS = {"iters": "rounds"}
    DIMS = {3: {"points": 5, "seeds": 2, "validate_seeds": 64}}

    def ensemble(self, n):
        return self.seeds * self.points ** n


@dataclass(frozen=True)
class CmaConfig(FitConfig):
    """CMA-ES (:mod:`calibrate.fit.cmaes`): ``iters`` generations of ``popsize`` candidates, ``seeds`` members
    each, initial step ``cma_step`` in sigmoid-bounded units; ``sigma`` as in :class:`GridConfig`."""

    iters: int = 8
    popsize: int = 8
    cma_step: float = 1.0
    seeds: int = 32
    sigma: float | None = None

    INTS = {"iters": 1, "popsize": 2, "seeds": 2, "validate_seeds": 1}
    POSITIVE = ("cma_step",)
    DIMS = {3: {"seeds": 2, "validate_seeds": 64}}

    def ensemble(self, n):
        return self.seeds * self.popsize


@dataclass(frozen=True)
class AdamConfig(FitConfig):
    """Adam on sigmoid-bounded coordinates (:mod:`calibrate.fit.adam`): ``iters`` steps of learning rate ``lr``,
    tau annealed geometrically from ``tau_start`` to ``tau_end`` (``None``: constant), runs of ``steps``."""

    iters: int = 10
    lr: float = 0.1
    tau_start: float = 0.05
    tau_end: float | None = 0.01
    steps: int = 150

    POSITIVE = ("tau_start", "tau_end", "lr")
    CHECKPOINTS = True

    @property
    def tau(self) -> tuple:
        return (self.tau_start, self.tau_start if self.tau_end is None else self.tau_end)


@dataclass(frozen=True)
class ScoreConfig(AdamConfig):
    """The score-function gradient (:mod:`calibrate.estimators.score`): ``seeds`` stochastic members per step."""

    seeds: int = 64

    INTS = {"iters": 1, "seeds": 2, "validate_seeds": 1, "steps": 1}
    # a 3D score fit's leave-one-out baseline needs a few members, each a full 3D run per iteration
    DIMS = {2: {"seeds": 32}, 3: {"seeds": 8, "validate_seeds": 64}}


@dataclass(frozen=True)
class RelaxedConfig(AdamConfig):
    """The relaxed model's Jacobian (:mod:`calibrate.estimators.relaxed`); ``residual="exact"`` takes the loss's
    residual from the exact CA on ``check_seeds`` members, ``"relaxed"`` from the relaxed crest."""

    iters: int = 20
    tau_start: float = 0.5
    tau_end: float | None = None
    residual: str = "exact"
    check_seeds: int = 32

    INTS = {"iters": 1, "validate_seeds": 1, "steps": 1, "check_seeds": 1}
    FLAGS = {"seeds": "check_seeds"}

    def __post_init__(self):
        super().__post_init__()
        if self.residual not in ("exact", "relaxed"):
            raise SettingError("residual", "must be 'exact' or 'relaxed'", repr(self.residual))

    def ensemble(self, n):
        return self.check_seeds


CONFIGS = {"newton": NewtonConfig, "relaxed": RelaxedConfig, "score": ScoreConfig, "grid": GridConfig,
           "cma": CmaConfig}
"""Each method's config, in the command line's order."""
