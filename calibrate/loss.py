"""The calibration's crest loss: :func:`jaxca.metrics.crest_loss` against a :class:`~calibrate.targets.Target`.

::

    L(W, H) = w_W ((W - W*) / W*)^2 + w_H ((H - H*) / H*)^2

with ``W, H`` the crest width and height in mm and ``W*, H*, w_W, w_H``
the target (the measured 155 x 30 mm by default).  Every fit, both
gradient estimators (which differentiate it with ``jax.grad`` / ``jax.vjp``
only), the gradient check and the report import :func:`loss` from here.
"""
from __future__ import annotations

from calibrate.targets import EXPERIMENT, Target
from jaxca.metrics import crest_loss


def loss(width_mm, height_mm, target: Target = EXPERIMENT):
    """:func:`jaxca.metrics.crest_loss` of a crest against ``target`` (concrete or traced, a pytree)."""
    return crest_loss(width_mm, height_mm, (target.width_mm, target.height_mm),
                      (target.width_weight, target.height_weight))
