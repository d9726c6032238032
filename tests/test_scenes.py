import numpy as np
import pytest

from jaxca import scenes


def test_cylinder_geometry():
    s = scenes.cylinder()
    assert s.shape == (14, 21 + 2 * 14)
    assert s.n_grains == 294  # Fig. 9
    assert not s.has_solid and s.param_names == ()
    lifted = scenes.cylinder(lift_speed=0.5)
    assert lifted.pipe.sum() == 2 * 14 and lifted.pipe_top == 14
    assert lifted.param_names == ("lift_speed",)


def test_cylinder_bad_sizes():
    with pytest.raises(ValueError, match="does not fit"):
        scenes.cylinder(30, 10, domain_width=20)
    with pytest.raises(ValueError, match="width"):
        scenes.cylinder(0, 10)
    with pytest.raises(ValueError, match="lift_speed"):
        scenes.cylinder(lift_speed=-1)


def test_hourglass_geometry_is_mirror_symmetric():
    h = scenes.hourglass()
    np.testing.assert_array_equal(h.solid, h.solid[:, ::-1])
    np.testing.assert_array_equal(h.init, h.init[:, ::-1])
    assert not np.any(h.init & h.solid)
    (z0, z1), _ = h.region
    assert h.init[z0:z1].sum() == 0  # lower chamber starts empty
    with pytest.raises(ValueError):
        scenes.hourglass(neck=2)


def test_scenes_hash_by_value():
    assert scenes.cylinder(9, 5) == scenes.cylinder(9, 5)
    assert hash(scenes.cylinder(9, 5)) == hash(scenes.cylinder(9, 5))
    assert scenes.cylinder(9, 5) != scenes.cylinder(9, 6)
