"""The twin on the cubic lattice: 3D Moore fluxes, the 3D friction twin's binary equivalence, mass, bounds, gradients."""
import functools
import itertools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from calibrate.judge import small_scene
from jaxca import Friction, metrics, scenes
from jaxca.engine import State, make_step
from jaxca.rules import FRICTION3D, FRICTION3D_DISORDER, MOORE3D
from jaxca.twin.friction import check_relaxable, relaxed_friction_run, relaxed_friction_step
from jaxca.twin.gravity import moore3d_step, soft_crest3d_cells, soft_crest3d_mm

NZ, NX, NY = 6, 8, 8
WALLS = np.zeros((NZ, NX, NY), bool)
WALLS[:4, 0, :] = WALLS[:3, :, 7] = WALLS[0, 5, 2] = True
KEYS = jax.random.split(jax.random.key(1), 16)


def _piles(rng, n, solid):
    """``n`` random square pyramids (a random apex, height and few holes): bool ``(n, NZ, NX, NY)``."""
    out = np.zeros((n, NZ, NX, NY), bool)
    x, y = np.meshgrid(np.arange(NX), np.arange(NY), indexing="ij")
    for i in range(n):
        cx, cy = rng.integers(1, 7, 2)
        h = int(rng.integers(2, NZ + 1)) - np.maximum(abs(x - cx), abs(y - cy))
        out[i] = np.arange(NZ)[:, None, None] < h[None]
        out[i] &= rng.random((NZ, NX, NY)) > rng.choice([0.0, 0.03, 0.08])
    return out & ~solid


def _random_mu(rng, n):
    """``n`` random coefficient sets, float32 ``(n,)`` fields (sigma 0)."""
    return Friction(rng.choice([0.2, 0.5, 0.9, 1.3], n).astype(np.float32),
                    rng.choice([0.05, 0.2, 0.43], n).astype(np.float32),
                    rng.choice([0.0, 0.43, 2.0], n).astype(np.float32), np.zeros(n, np.float32))


B = 32
"""Every batched call takes B states, so each compiled twin below serves every test that uses it."""


@functools.lru_cache(maxsize=None)
def _twin(walls: bool, disordered: bool):
    """The twin's step on B states, each with its own mu, at one temperature (tau, or sigma when ``disordered``)."""
    solid = WALLS if walls else None

    def step(q, m, t):
        if disordered:
            return relaxed_friction_step(q, m.replace(sigma=t), solid, disordered=True)
        return relaxed_friction_step(q, m, solid, tau=t)

    return jax.jit(jax.vmap(step, in_axes=(0, 0, None)))


@functools.lru_cache(maxsize=None)
def _moore(walls: bool):
    """The relaxed 3D Moore step on B states."""
    return jax.jit(jax.vmap(lambda q: moore3d_step(q, jnp.asarray(WALLS) if walls else None)))


def _batched(fn, *arrays):
    """``fn`` over the leading axis of the arrays (dicts of arrays too) in batches of B (the last one padded)."""
    n = len(jax.tree.leaves(arrays)[0])
    out = []
    for i in range(0, n, B):
        part = jax.tree.map(lambda a: np.concatenate([a[i:i + B]] + [a[:1]] * max(0, i + B - n)), arrays)
        out.append(np.asarray(fn(*part))[: min(B, n - i)])
    return np.concatenate(out)


def test_3d_moore_fluxes_are_the_exact_expectation_on_binary_states(rng):
    """On binary p the 3D Moore fluxes give the exact step's per-cell expectation (its random picks and ties as shares)."""
    scene = scenes.Scene("r", np.zeros((NZ, NX, NY), bool), WALLS)
    keys = jax.random.split(jax.random.key(2), 2048)
    exact = jax.jit(jax.vmap(make_step(scene, MOORE3D), in_axes=(None, 0, None)))
    relaxed = jax.jit(lambda p: moore3d_step(p, jnp.asarray(WALLS)))
    for _ in range(3):
        occ = (rng.random((NZ, NX, NY)) < 0.5) & ~WALLS
        mean = np.asarray(exact(State(jnp.asarray(occ), jnp.int32(0)), keys, {}).occ).mean(0)
        p = np.asarray(relaxed(jnp.asarray(occ, jnp.float32)))
        sem = np.sqrt(mean * (1 - mean) / len(keys))
        assert np.all(np.abs(p - mean) <= 5 * sem + 2e-3), float(np.max(np.abs(p - mean) - 5 * sem))
        assert abs(p.sum() - occ.sum()) < 1e-3
    # Fractional states: mass to rounding, p in [0, 1], nothing enters a solid cell.
    for _ in range(4):
        p = jnp.asarray(rng.random((NZ, NX, NY)) * ~WALLS, jnp.float32)
        m0 = float(p.sum())
        for _ in range(5):
            p = relaxed(p)
        assert abs(float(p.sum()) - m0) < 1e-4 * m0 and float(p.min()) >= -1e-6 and float(p.max()) <= 1 + 1e-6
        assert float(jnp.abs(jnp.where(WALLS, p, 0.0)).max()) < 1e-6


@pytest.mark.slow  # 47 s (the default tier's budget): the 2D twin's exact-step test stays in the default tier
@pytest.mark.parametrize("walls", [False, True], ids=["open", "walls"])
def test_binary_cold_relaxed_step_is_the_exact_step(rng, walls):
    """tau -> 0 (and, with walls, sigma = 0 with disorder) on binary states: the 3D twin's step is every
    deterministic exact step.

    A pile counts as free of random ties when 16 keys give the same exact
    FRICTION3D step; many of those have slides or carried stacks (the 3D
    Moore step differs from the exact step).
    """
    sol = WALLS if walls else np.zeros((NZ, NX, NY), bool)
    scene = scenes.Scene("r", np.zeros((NZ, NX, NY), bool), sol)
    n = 8 * B
    occ = _piles(rng, n, sol)
    mu = _random_mu(rng, n)
    per_key = jax.vmap(make_step(scene, FRICTION3D), in_axes=(None, 0, None))
    exact = jax.jit(jax.vmap(lambda o, m: per_key(State(o, jnp.int32(0)), KEYS, {"friction": m}).occ))
    outs = _batched(exact, occ, mu)
    tie_free = (outs == outs[:, :1]).all(axis=(1, 2, 3, 4))
    # The relaxed 3D Moore step on binary states is the exact Moore step's expectation (the first test), and a
    # tie-free friction step has a deterministic Moore part: a pile whose step differs from it has friction moves.
    moore = _batched(lambda q: _moore(walls)(q), occ.astype(np.float32))
    friction_moves = tie_free & (np.abs(moore - outs[:, 0]) > 1e-5).any(axis=(1, 2, 3))
    p = occ.astype(np.float32)
    for disordered, temp in ((False, 1e-7),) + (((True, 0.0),) if walls else ()):
        got = _batched(lambda q, m: _twin(walls, disordered)(q, m, jnp.float32(temp)), p, mu)
        err = np.abs(got - outs[:, 0]).max(axis=(1, 2, 3))
        bad = np.flatnonzero(tie_free & (err > 1e-5))
        assert bad.size == 0, (disordered, bad, err[bad])
    print(f"\n{'walls' if walls else 'open'}: {tie_free.sum()} tie-free piles of {n}, "
          f"{friction_moves.sum()} with friction moves")
    assert tie_free.sum() >= 60 and friction_moves.sum() >= 25, (tie_free.sum(), friction_moves.sum())


@pytest.mark.slow  # 34 s (the default tier's budget); the 2D twin's stays
def test_fractional_states_keep_mass_and_bounds(rng):
    """Random fractional states, tau and sigma from cold to hot: mass to rounding, p in [0, 1], no grain in a solid."""
    p0 = (rng.random((B, NZ, NX, NY)) * (rng.random((B, NZ, NX, NY)) < 0.7) * ~WALLS).astype(np.float32)
    mu = jax.tree.map(lambda v: jnp.asarray(v, jnp.float32),
                      Friction(rng.choice([0.0, 0.3, 0.9], B), rng.choice([0.0, 0.05, 0.4], B), np.full(B, 0.4),
                               np.zeros(B)))
    m0 = p0.sum(axis=(1, 2, 3))
    for disordered, temps in ((False, (1e-4, 1e-2, 1.0, 10.0)), (True, (0.0, 1e-4, 0.2, 3.0))):
        for t in temps:
            p = jnp.asarray(p0)
            for _ in range(4):
                p = _twin(True, disordered)(p, mu, jnp.float32(t))
            assert np.all(np.abs(np.asarray(p.sum(axis=(1, 2, 3))) - m0) < 1e-4 * m0), (disordered, t)
            assert float(p.min()) >= -1e-6 and float(p.max()) <= 1 + 1e-6, (disordered, t)
            assert float(jnp.abs(jnp.where(WALLS, p, 0.0)).max()) < 1e-6


def test_peak_between_fractional_side_cells_slides_as_the_exact_expectation():
    """A grain alone on a 3 x 3 plateau, its four side cells occupied with probability 0.4: in the exact rule it
    stands on a step towards every vacant side whose opposite side is occupied, so it slides in most states (the
    mean over the 16 states of the side cells and 256 fields, sigma 0.2).  The twin reads its sides' states (the
    step thrust side by side): after one step its peak is at most half as far from that mean as a grain that
    never moves (a mirror-symmetric mean-field state has no net push there), and it stays more often with more
    grain friction.  (The scene's walls are clear of the plateau, so the batched twin of the fractional test
    serves.)"""
    peak, sides = (1, 3, 4), ((1, 2, 4), (1, 4, 4), (1, 3, 3), (1, 3, 5))
    base = np.zeros((NZ, NX, NY), bool)
    base[0, 2:5, 3:6] = base[peak] = True
    assert not (base & WALLS).any()
    mu = lambda g: Friction(g, np.float32(0.43), np.float32(0.43), np.float32(0.2))
    exact = jax.jit(jax.vmap(make_step(scenes.Scene("w", np.zeros_like(WALLS), WALLS), FRICTION3D_DISORDER),
                             in_axes=(None, 0, None)))
    keys = jax.random.split(jax.random.key(5), 256)
    want = 0.0
    for bits in itertools.product((False, True), repeat=len(sides)):
        occ = base.copy()
        for b, c in zip(bits, sides):
            occ[c] = b
        out = exact(State(jnp.asarray(occ), jnp.int32(0)), keys, {"friction": mu(np.float32(0.6))}).occ
        weight = 0.4 ** sum(bits) * 0.6 ** (len(sides) - sum(bits))
        want += weight * float(np.asarray(out)[(slice(None),) + peak].mean())
    p = base.astype(np.float32)
    for c in sides:
        p[c] = 0.4
    g = np.resize(np.float32([0.5, 0.6, 0.7]), B)
    batch = jax.tree.map(lambda v: jnp.asarray(np.broadcast_to(v, (B,)), jnp.float32), mu(g))
    got = _twin(True, True)(jnp.asarray(np.broadcast_to(p, (B,) + p.shape)), batch, jnp.float32(0.2))
    got = np.asarray(got)[(slice(0, 3),) + peak]
    assert want < 0.5, want
    assert abs(got[1] - want) < 0.5 * (1.0 - want), (got, want)
    assert got[0] < got[1] < got[2], got


@pytest.mark.slow  # 23 s (the default tier's budget); the 2D one stays
def test_huge_friction_is_the_relaxed_3d_moore_rule(rng):
    p = rng.random((B, NZ, NX, NY)).astype(np.float32)
    mu = Friction(*(jnp.full(B, v, jnp.float32) for v in (1e6, 1e6, 1e6, 0.0)))
    got = _twin(False, False)(jnp.asarray(p), mu, jnp.float32(0.1))
    np.testing.assert_allclose(got, _moore(False)(jnp.asarray(p)), atol=1e-6)


TINY = scenes.cylinder3d(diameter=5, height=4, margin=3)


@pytest.mark.slow  # 40 s: the 3D twin's gradient compiled under debug_nans (the default tier keeps the 2D one)
def test_static_3d_scene_run_and_gradients_finite_under_debug_nans():
    """A static 3D scene runs (mass, bounds); gradients of the soft 3D crest through the run at sigma 0 to 3, and
    through one step at cold and hot tau, are finite at mu 0 and 1e6 (every branch of exceed_prob, gate_prob, the
    guard and the shares) and nonzero in between."""
    check_relaxable(small_scene(3))
    with pytest.raises(ValueError, match="lift schedule"):
        check_relaxable(scenes.Scene("lifted", TINY.init, TINY.solid, pipe=TINY.solid.copy(), lift_speed=1.0))

    def crest(p):
        w, h = soft_crest3d_mm(p)
        return w + h, p

    g_run = jax.jit(jax.grad(lambda th: crest(relaxed_friction_run(TINY, th, 12, disordered=True)), has_aux=True))
    p1 = jnp.asarray(TINY.init * np.random.default_rng(0).uniform(0.3, 1.0, TINY.init.shape), jnp.float32)
    g_step = jax.jit(jax.grad(lambda th, tau: crest(relaxed_friction_step(p1, th, tau=tau))[0]))
    with jax.debug_nans(True):
        for mu in (0.0, 1e6):
            for sigma in (0.0, 1e-4, 0.2, 3.0):
                g, p = g_run(jax.tree.map(jnp.float32, Friction(mu, mu, mu, sigma)))
                assert all(np.isfinite(float(v)) for v in g.as_dict().values()), (mu, sigma, g)
                assert abs(float(p.sum()) - TINY.init.sum()) < 1e-3 and float(p.min()) >= -1e-6
                assert float(p.max()) <= 1 + 1e-6
            for tau in (1e-3, 1.0):
                g = g_step(jax.tree.map(jnp.float32, Friction(mu, mu, mu)), jnp.float32(tau))
                assert all(np.isfinite(float(v)) for v in g.as_dict().values()), (mu, tau, g)
        g, _ = g_run(jax.tree.map(jnp.float32, Friction(0.5, 0.3, 0.3, 0.2)))
        assert all(np.isfinite(float(v)) for v in g.as_dict().values()) and float(g.mu_grain) != 0.0, g


def test_soft_3d_crest_is_the_exact_crest_on_binary_piles(rng):
    """On binary piles the soft 3D crest is metrics.crest_cells(occ, 3): the width for any footprint (gaps too),
    the height wherever no column has a hole."""
    occ = _piles(rng, 12, np.zeros((NZ, NX, NY), bool))
    w, h = jax.jit(soft_crest3d_cells)(jnp.asarray(occ, jnp.float32))
    we, he = metrics.crest_cells(occ, 3)
    np.testing.assert_allclose(np.asarray(w), we, rtol=1e-5, atol=1e-5)
    holes = (metrics.column_heights3d(occ) != occ.sum(axis=1)).any(axis=(1, 2))
    assert (~holes).sum() >= 3
    np.testing.assert_allclose(np.asarray(h)[~holes], he[~holes], atol=1e-5)
