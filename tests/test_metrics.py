import numpy as np

from jaxca import metrics


def lattice(rows):
    return np.array([[c == "o" for c in r] for r in reversed(rows)])


def test_crest_definitions():
    occ = lattice([
        "...o....",
        "..ooo...",
        ".o.ooo.o",
    ])
    np.testing.assert_array_equal(metrics.column_heights(occ), [0, 1, 2, 3, 2, 1, 0, 1])
    assert metrics.crest_height_cells(occ) == 3
    assert metrics.crest_width_cells(occ) == 7  # floor cells from x=1 to x=7, gaps count
    c = metrics.crest(occ)
    assert c["width_mm"]["mean"] == 7 * 3.5 and c["height_mm"]["mean"] == 3 * 3.5


def test_empty_lattice_and_batches():
    occ = np.zeros((2, 4, 5), bool)
    occ[1, 0, 2] = True
    np.testing.assert_array_equal(metrics.crest_width_cells(occ), [0, 1])
    np.testing.assert_array_equal(metrics.crest_height_cells(occ), [0, 1])
    s = metrics.summary([1.0, 3.0])
    assert s["mean"] == 2 and np.isclose(s["std"], np.sqrt(2)) and np.isclose(s["sem"], 1)


def test_relief_and_flank_angle():
    heap = lattice([
        "....o....",
        "...ooo...",
        "..ooooo..",
        ".ooooooo.",
    ])
    flat = lattice(["ooooooooo"])
    assert metrics.relief_cells(heap) > 2 and metrics.relief_cells(flat) == 0
    assert abs(metrics.flank_angle_deg(heap) - 45) < 1e-6
    assert metrics.flank_angle_deg(flat) == 0


def test_monotone_violations():
    from jaxca.sweeps import monotone_violations

    assert monotone_violations([5, 4, 4.1, 2], [0.1] * 4, increasing=False) == []
    assert monotone_violations([5, 4, 6, 2], [0.1] * 4, increasing=False) == [1]
    assert monotone_violations([1, 2, 3], [0.0] * 3, increasing=True) == []
