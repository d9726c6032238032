"""The 3D Moore rule on a cubic lattice: mass, symmetry, the 2D limit, run-out, and the 3D crest metrics."""
import jax.numpy as jnp
import numpy as np
import pytest

from jaxca import engine, metrics, scenes
from jaxca.engine import simulate
from jaxca.rules import MOORE, MOORE3D
from jaxca.rules.moore3d import pick_uniform

SMALL = scenes.cylinder3d(diameter=9, height=6)


@pytest.fixture(scope="module")
def ensemble():
    return simulate(SMALL, MOORE3D, seeds=256, seed=1)


def test_scene_is_the_rice_pipe():
    sc = scenes.cylinder3d()
    assert sc.ndim == 3 and sc.shape[0] == 14 and sc.shape[1] == sc.shape[2]
    assert 4500 < sc.n_grains < 4800  # the pipe of 71.5 mm x 50 mm holds about 4,660 cells of 3.5 mm
    layer = sc.init[0]
    assert np.array_equal(layer, layer.T) and np.array_equal(layer, layer[::-1])
    with pytest.raises(ValueError, match="diameter"):
        scenes.cylinder3d(diameter=0)


def test_mass_exact_every_step_and_settles(ensemble):
    assert ensemble.all_settled and ensemble.mass_conserved and not ensemble.edge_hit.any()
    step = engine.make_step(SMALL, MOORE3D)
    state = engine.State(jnp.asarray(SMALL.init), jnp.int32(0))
    key = engine.ensemble_keys(2, 1)[0]
    n = SMALL.n_grains
    for _ in range(30):
        state = step(state, key, {})
        assert int(state.occ.sum()) == n


def test_quarter_turn_and_mirror_symmetry_of_ensemble_statistics(ensemble):
    d = metrics.diameters_cells(ensemble.occ)  # (B, 8): 0, 22.5, ..., 157.5 degrees
    se = d.std(axis=0, ddof=1) / np.sqrt(d.shape[0])
    for a, b in ((0, 4), (2, 6), (1, 7), (3, 5)):  # 0 vs 90, 45 vs 135, and mirror pairs
        assert abs(d[:, a].mean() - d[:, b].mean()) < 4 * np.hypot(se[a], se[b]) + 1e-9
    mean_top = metrics.column_heights3d(ensemble.occ).mean(axis=0)
    n = ensemble.occ.shape[0]
    tol = 4 * np.sqrt(np.maximum(metrics.column_heights3d(ensemble.occ).var(axis=0), 0.05) * 2 / n)
    assert np.all(np.abs(mean_top - np.rot90(mean_top)) < tol)
    assert np.all(np.abs(mean_top - mean_top[::-1]) < tol)


def test_slab_one_cell_deep_is_the_2d_rule():
    """With y blocked on both sides, the 3D rule is Table 2: same crest distribution as the 2D rule."""
    flat = scenes.cylinder(11, 8, margin=8)
    slab = scenes.Scene("slab", flat.init[:, :, None], np.zeros(flat.shape + (1,), bool))
    r3 = simulate(slab, MOORE3D, seeds=512, seed=3)
    r2 = simulate(flat, MOORE, seeds=512, seed=3)
    w3 = metrics.crest_width_cells(r3.occ[..., 0])
    w2 = metrics.crest_width_cells(r2.occ)
    assert abs(w3.mean() - w2.mean()) < 4 * np.hypot(w3.std() / np.sqrt(512), w2.std() / np.sqrt(512))
    p3, p2 = metrics.column_heights(r3.occ[..., 0]).mean(axis=0), metrics.column_heights(r2.occ).mean(axis=0)
    assert np.max(np.abs(p3 - p2)) < 0.15  # mean column profile, cells


def test_runout_bound_along_each_axis():
    wide = scenes.cylinder3d(diameter=9, height=6, margin=12)  # room to see any travel past the bound
    res = simulate(wide, MOORE3D, seeds=128, seed=4)
    h = wide.shape[0]
    cols = np.nonzero(wide.init.any(axis=(0, 2)))[0]
    lo, hi = cols.min() - MOORE3D.runout_bound(h), cols.max() + MOORE3D.runout_bound(h)
    idx = np.arange(wide.shape[1])
    for occ_axis in (res.occ.any(axis=(1, 3)), res.occ.any(axis=(1, 2))):  # (B, nx), (B, ny)
        assert not np.any(occ_axis & ((idx < lo) | (idx > hi)))


def _one_grain_moves(fill, seeds=400):
    """Where a grain at the centre of a 3 x 3 x 3 box moves, given the cells ``fill`` set as solid."""
    solid = np.zeros((2, 3, 3), bool)
    solid[0] = True
    for c in fill:
        solid[c] = not solid[c]
    init = np.zeros_like(solid)
    init[1, 1, 1] = True
    res = simulate(scenes.Scene("box", init, solid), MOORE3D, seeds=seeds, seed=6, max_steps=1)
    return {tuple(np.argwhere(o)[0]) for o in res.occ}


@pytest.mark.slow
def test_priority_edges_before_corners_and_pushed_first():
    """Hand cases: B blocked; which of the 9 cells below does a lone grain take?"""
    edges = {(0, 0, 1), (0, 2, 1), (0, 1, 0), (0, 1, 2)}
    corners = {(0, 0, 0), (0, 0, 2), (0, 2, 0), (0, 2, 2)}
    # All four edge diagonals open: one of them, never a corner, and each occurs.
    assert _one_grain_moves(edges) == edges
    # Only the corners open: one of the corners.
    assert _one_grain_moves(corners) == corners
    # Exactly one edge diagonal open (corners open too): that one.
    assert _one_grain_moves({(0, 2, 1)} | corners) == {(0, 2, 1)}
    # Pushed: the -y side neighbour occupied, +y side vacant -> the +y edge diagonal only.
    assert _one_grain_moves(edges | {(1, 1, 0)}) == {(0, 1, 2)}
    # Pushed from -x and -y at once: +x or +y, both occur.
    assert _one_grain_moves(edges | {(1, 0, 1), (1, 1, 0)}) == {(0, 2, 1), (0, 1, 2)}


def test_pick_is_exactly_uniform_over_all_u():
    u = jnp.arange(2**16, dtype=jnp.uint32)
    on, off = jnp.ones(2**16, bool), jnp.zeros(2**16, bool)
    for eligible in ([on, off, off, off], [off, on, off, on], [on, on, on, off], [on, on, on, on]):
        counts = np.array([int(p.sum()) for p in pick_uniform(eligible, u)])
        k = sum(bool(e[0]) for e in eligible)
        mine = counts[[bool(e[0]) for e in eligible]]
        assert counts.sum() == 2**16 and mine.max() - mine.min() <= (0 if k in (1, 2, 4) else 1)


def test_uniform_pick_among_eligible():
    rng = np.random.default_rng(0)
    n = 60000
    u = jnp.asarray(rng.integers(0, 2**16, n), jnp.uint32)
    on, off = jnp.ones(n, bool), jnp.zeros(n, bool)
    for eligible in ([on, off, on, on], [on, on, on, on], [off, on, off, off]):
        picks = np.stack([np.asarray(p) for p in pick_uniform(eligible, u)])
        assert np.all(picks.sum(axis=0) == 1)  # exactly one of the eligible
        assert not np.any(picks & ~np.stack([np.asarray(e) for e in eligible]))
        k = sum(bool(e[0]) for e in eligible)
        freq = picks.mean(axis=1)[[bool(e[0]) for e in eligible]]
        assert np.all(np.abs(freq - 1 / k) < 4 * np.sqrt((1 / k) * (1 - 1 / k) / n) + 1e-12)


def test_crest3d_on_built_heaps():
    n = 41
    x = np.arange(n) - 20
    r = np.hypot(x[:, None], x[None, :])
    cone_h = np.clip(np.round(10 - r / 2), 0, None).astype(int)  # a cone: 10 layers, 20 cells in radius
    occ = np.arange(12)[:, None, None] < cone_h[None]
    c = metrics.crest3d(occ)
    assert c["height_mm"]["mean"] == 10 * 3.5
    assert abs(c["diameter_mm"]["mean"] / 3.5 - 39) < 1.5 and c["anisotropy"]["mean"] < 0.06
    square = np.zeros((2, 30, 30), bool)
    square[:, 5:25, 5:25] = True
    d = metrics.diameters_cells(square)
    np.testing.assert_allclose(d[[0, 4]], 20.0)  # along the axes: 20 cells
    np.testing.assert_allclose(d[[2, 6]], 20 * np.sqrt(2))  # along the diagonals: the square's diagonal
    assert 0.3 < metrics.crest3d(square)["anisotropy"]["mean"] < 0.36
    r_mm, h_mm = metrics.radial_profile_mm(occ)
    assert np.all(np.diff(h_mm[:18]) <= 0) and h_mm[0] == 10 * 3.5 and r_mm[0] == 0.0
    # The 2D fold of a triangle: the centre column at distance 0, then one cell per bin.
    tri = np.arange(8)[:, None] < (8 - np.abs(np.arange(15) - 7))[None]
    r2, h2 = metrics.half_profile_mm(tri)
    np.testing.assert_allclose(r2, np.arange(8) * 3.5)
    np.testing.assert_allclose(h2, (8 - np.arange(8)) * 3.5)
    with pytest.raises(ValueError, match="3D"):
        metrics.crest3d(np.zeros((3, 4), bool))


@pytest.mark.slow  # 25 s (the default tier's budget); the 2D command lines stay
def test_cli_cylinder3d(capsys, tmp_path):
    import json

    from jaxca.cli import main

    png = tmp_path / "heap.png"
    assert main(["simulate", "--scene", "cylinder3d", "--seeds", "2", "--json", "--quiet", "--plot", str(png)]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["rule"] == "moore3d" and out["settled"] and out["mass_conserved"] and png.stat().st_size > 0
    assert 100 < out["diameter_mm"]["mean"] < 150 and out["height_mm"]["mean"] == 45.5
    assert main(["simulate", "--scene", "cylinder3d", "--rule", "neumann", "--quiet"]) == 2  # no 3D von Neumann
    assert "3-D" in capsys.readouterr().err
