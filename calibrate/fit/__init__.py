"""The fits: five methods (:mod:`calibrate.fit.methods`), two loops (:mod:`calibrate.fit.loops`), one result type.

Every fit ends on the judge (:mod:`calibrate.judge`): the exact CA at the
fitted mu on fresh seeds.
"""
from calibrate.fit.loops import BOUNDS, TraceRow
from calibrate.fit.methods import (DISORDER, cma_fit, grid_fit, newton_fit, reachability_warning, relaxed_fit,
                                   score_fit, validate)
from calibrate.fit.result import FitResult

__all__ = ["BOUNDS", "DISORDER", "FitResult", "TraceRow", "cma_fit", "grid_fit", "newton_fit", "reachability_warning",
           "relaxed_fit", "score_fit", "validate"]
