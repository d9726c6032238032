"""Runs that drop the empty top layers (jaxca.engine.settle.run_to_rest) give the uncropped run bit for bit.

The crop is taken only on large lattices (``CROP_MIN_CELLS``); these tests lower that bound so that small
scenes crop too, and check that a crop did happen, so that an equality cannot pass by never cropping.
"""
import numpy as np
import pytest

import jaxca.engine.ensemble as ensemble
from jaxca import Friction, scenes
from jaxca.engine import settle, simulate
from jaxca.rules import FRICTION, FRICTION3D_DISORDER, FRICTION_DISORDER, MOORE
from jaxca.rules.friction import STOCHASTIC_FRICTION, with_dynamic


@pytest.fixture
def recorded(monkeypatch):
    """The layer counts every run went through, one list per ``simulate`` call (the full height first)."""
    seen = []

    def spy(*args, **kwargs):
        out = settle.run_to_rest(*args, **kwargs)
        seen.append(out[-1])
        return out

    monkeypatch.setattr(ensemble, "run_to_rest", spy)
    return seen


@pytest.fixture
def heights(recorded, monkeypatch):
    """As ``recorded``, with small lattices cropped too (rungs down to 4 layers)."""
    monkeypatch.setattr(settle, "CROP_MIN_CELLS", 0)
    monkeypatch.setattr(settle, "CROP_MIN_LAYERS", 4)
    return recorded


def assert_same(a, b):
    assert np.array_equal(a.occ, b.occ)
    assert np.array_equal(a.settle_step, b.settle_step) and a.steps == b.steps
    assert np.array_equal(a.settled, b.settled) and np.array_equal(a.edge_hit, b.edge_hit)
    assert a.mass_conserved and b.mass_conserved


TALL = scenes.cylinder(7, 12, margin=10)  # 12 x 27: the column sinks to 7 or 8 layers
LIFTED = scenes.cylinder(5, 12, margin=10, lift_speed=1.0)  # the pipe is gone after 12 steps


slow = pytest.mark.slow  # the friction rules' runners take seconds each to compile (the default tier's budget)


@pytest.mark.parametrize("scene, rule, params, stop_at_edge", [
    (TALL, MOORE, None, False),
    (LIFTED, MOORE, None, True),
    pytest.param(TALL, FRICTION, None, False, marks=slow),
    pytest.param(TALL, FRICTION_DISORDER, {"friction": Friction(mu_grain=0.5, sigma=0.3)}, False, marks=slow),
    pytest.param(TALL, STOCHASTIC_FRICTION, {"tau": 0.05}, False, marks=slow),
    pytest.param(LIFTED, FRICTION, None, True, marks=slow),
    (TALL, with_dynamic(FRICTION_DISORDER),  # the (occ, moving) pair cropped together: in the default tier
     {"friction": Friction(mu_grain=0.5, sigma=0.3, mu_grain_dynamic=0.2, mu_floor_dynamic=0.1)}, False),
], ids=["moore", "moore-lifted-pipe-stop-at-edge", "friction", "disorder", "stochastic",
        "friction-lifted-pipe-stop-at-edge", "dynamic"])
def test_crop_is_exact_2d(heights, scene, rule, params, stop_at_edge):
    a = simulate(scene, rule, seeds=6, seed=3, params=params, stop_at_edge=stop_at_edge)
    b = simulate(scene, rule, seeds=6, seed=3, params=params, stop_at_edge=stop_at_edge, crop=False)
    assert heights[0][0] == scene.shape[0] and len(heights[0]) > 1, heights  # it cropped
    assert all(b == int(settle.CROP_FRACTION * a) for a, b in zip(heights[0], heights[0][1:]))  # on the ladder
    assert heights[1] == [scene.shape[0]]  # and crop=False did not
    assert_same(a, b)


def test_no_crop_before_the_pipe_is_gone(heights):
    """A pipe that is still being lifted keeps the full height, however low the grains are."""
    slow = scenes.cylinder(7, 12, margin=10, lift_speed=0.1)  # 120 steps to clear 12 rows
    a = simulate(slow, MOORE, seeds=2, seed=1, max_steps=100)
    assert heights[-1] == [12]
    b = simulate(slow, MOORE, seeds=2, seed=1, max_steps=100, crop=False)
    assert_same(a, b)


def test_the_crop_ladder():
    """Without the tests' lower bounds the 2D sections run every layer (a crop would not repay its compilation);
    the 3D pipe's 14 layers have one rung, 10, and no rung after it (7 < 8 layers)."""
    assert settle.next_rung(TALL) == 0
    pipe = scenes.cylinder3d()
    assert settle.next_rung(pipe) == 10 and settle.next_rung(pipe.lower(10)) == 0
    assert settle.bits_are_prefixes()


def test_rules_never_read_blocked_cells_above():
    """The crop's exactness needs it: above the top layer the domain edge reads as blocked."""
    from jaxca.engine.step import blocked_at

    with pytest.raises(ValueError, match="not above"):
        blocked_at(np.zeros((3, 4), bool), (1, 0))
    assert blocked_at(np.zeros((3, 4), bool), (-1, 0))[0].all()  # the floor


def test_crop_must_be_a_bool():
    with pytest.raises(ValueError, match="crop must be True or False"):
        simulate(TALL, MOORE, crop="yes")


def test_lower_scene():
    low = LIFTED.lower(5)
    assert low.shape == (5, 25) and low.pipe is None and not low.solid.any()
    assert LIFTED.lower(5) is low  # cached: one compiled runner per lower part
    with pytest.raises(ValueError, match="1 to 12 layers"):
        LIFTED.lower(13)


@pytest.mark.slow
def test_crop_is_exact_3d(heights):
    """A small 3D pipe (its Moore cone stays too high to crop; the friction rule's pile sinks to 4 layers)."""
    scene = scenes.cylinder3d(diameter=7, height=9, margin=6)
    rule, params = FRICTION3D_DISORDER, {"friction": Friction(mu_grain=0.47, mu_floor=0.72, sigma=0.2)}
    a = simulate(scene, rule, seeds=4, seed=3, params=params)
    b = simulate(scene, rule, seeds=4, seed=3, params=params, crop=False)
    assert len(heights[0]) > 1 and heights[1] == [9], heights
    assert_same(a, b)


@pytest.mark.slow
def test_crop_is_exact_on_the_main_jobs_scene(recorded):
    """The calibration's 3D scene (14 x 55 x 55) at the fitted mu: cropped with the default bounds, same result."""
    from calibrate.judge import default_scene, rule_for

    scene = default_scene(3)
    rule = rule_for(scene, disordered=True)
    p = {"friction": Friction(mu_grain=0.4718, mu_floor=0.7183, sigma=0.2)}
    a = simulate(scene, rule, seeds=4, seed=1, params=p)
    b = simulate(scene, rule, seeds=4, seed=1, params=p, crop=False)
    assert recorded[0][0] == 14 and len(recorded[0]) > 1 and recorded[1] == [14], recorded
    assert_same(a, b)
