"""calibrate: fitting friction coefficients to the measured crest.

The fitting itself (relaxed model, optax, exact-CA validation) builds on the
friction rule and is not here yet.  What is here is the target: the paper's
measured rice crest (Table 3) and the relative-error measure every fit uses.
"""
from calibrate.targets import EXPERIMENT, Target, relative_errors

__all__ = ["EXPERIMENT", "Target", "relative_errors"]
