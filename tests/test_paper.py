"""The paper's gravity-only results (Table 5 Sim I; Figs. 2 and 3)."""
import numpy as np
import pytest

from jaxca import metrics, scenes, simulate
from jaxca.rules import MOORE, NEUMANN


@pytest.fixture(scope="module")
def sim1():
    return simulate(scenes.cylinder(21, 14), MOORE, seeds=256, seed=0)


def test_sim1_reproduced(sim1):
    """Sim I: 122.5 mm wide, 49.0 mm high (Table 5, heights read swapped: docs/paper-notes.md)."""
    c = metrics.crest(sim1.occ)
    assert abs(c["width_mm"]["mean"] - 122.5) <= 3.5
    assert np.all(metrics.crest_height_cells(sim1.occ) == 14)  # 49.0 mm in every run
    assert sim1.all_settled and sim1.mass_conserved and not sim1.edge_hit.any()


def test_cylinder_mirror_symmetry(sim1):
    """The ensemble's mean occupancy is left-right symmetric within its error."""
    mean = sim1.occ.mean(axis=0)
    sem = np.sqrt(np.maximum(mean * (1 - mean), 1 / 256) / 256)
    z = np.abs(mean - mean[:, ::-1]) / (np.sqrt(2) * sem)
    assert z.max() < 5
    left = metrics.column_heights(sim1.occ)
    assert abs(left.mean(0) - left.mean(0)[::-1]).max() < 0.3


def test_asymmetric_scene_mirror_statistics(rng):
    """Ensemble statistics of a mirrored scene are the mirror of the original's."""
    init = np.zeros((10, 24), bool)
    init[3:, 4:9] = True
    init[6:, 9:13] = True
    solid = np.zeros_like(init)
    solid[2, 15:18] = True
    a = scenes.Scene("asym", init, solid)
    b = scenes.Scene("asym", init[:, ::-1], solid[:, ::-1])
    ra = simulate(a, MOORE, seeds=512, seed=1)
    rb = simulate(b, MOORE, seeds=512, seed=2)
    ma, mb = ra.occ.mean(0), rb.occ.mean(0)[:, ::-1]
    sem = np.sqrt(np.maximum((ma * (1 - ma) + mb * (1 - mb)), 1 / 512) / 512)
    assert (np.abs(ma - mb) / sem).max() < 5
    assert not np.array_equal(ma, ra.occ[0])  # the statistic is random, not trivial


def hourglass_stats(rule, steps):
    h = scenes.hourglass()
    res = simulate(h, rule, seeds=64, seed=0, max_steps=steps)
    dep = metrics.crop(res.occ, h.region)
    assert res.mass_conserved
    return res, metrics.relief_cells(dep), metrics.flank_angle_deg(dep), dep.sum(axis=(1, 2))


def test_hourglass_moore_builds_45_degree_crest():
    """Fig. 3: the Moore rule builds a crest in the lower chamber."""
    res, relief, angle, mass = hourglass_stats(MOORE, 2000)
    assert res.all_settled
    assert np.all(mass == scenes.hourglass().n_grains)  # the upper chamber emptied
    assert relief.mean() > 6
    assert 38 < angle.mean() < 52


def test_hourglass_neumann_leaves_flat_layer():
    """Fig. 2: the von Neumann rule spreads a layer with no crest."""
    res, relief, angle, mass = hourglass_stats(NEUMANN, 1000)
    assert not res.settled.any()  # grains keep walking on the flat layer
    assert np.all(mass == scenes.hourglass().n_grains)
    assert relief.mean() < 1.5
    assert abs(angle.mean()) < 10
