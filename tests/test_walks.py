"""The line walks and line views: each against a plain loop over random lines (or its inverse)."""
import numpy as np

import jax.numpy as jnp

from jaxca.baseline import step_slope as oracle_step_slope
from jaxca.forces import step_slopes, terraces
from jaxca.lattice import grouped, line_unview, line_view, shift_x
from jaxca.rules.friction import at_run_end, run_has

RNG = np.random.default_rng(7)
LINES = RNG.random((3, 5, 13)) < 0.6  # (batch..., line) bool, runs of every length and at both edges
OTHER = RNG.random((3, 5, 13)) < 0.4


def _each_line(a):
    return a.reshape(-1, a.shape[-1])


def test_run_has_is_a_candidate_in_the_run_so_far():
    got = np.asarray(run_has(jnp.asarray(OTHER), jnp.asarray(LINES)))
    for g, m, c in zip(_each_line(got), _each_line(LINES), _each_line(OTHER)):
        want, seen = [], False
        for x in range(m.size):
            seen = bool(m[x]) and (seen or bool(c[x]))
            want.append(seen)
        np.testing.assert_array_equal(g, want)


def test_at_run_end_reads_the_first_non_member_after_each_cell():
    got = np.asarray(at_run_end(jnp.asarray(LINES), jnp.asarray(OTHER)))
    for g, m, v in zip(_each_line(got), _each_line(LINES), _each_line(OTHER)):
        n = m.size
        want = []
        for x in range(n):
            after = [k for k in range(x + 1, n) if not m[k]]
            want.append(bool(v[after[0]]) if after else False)
        np.testing.assert_array_equal(g, want)


def test_shift_by_one_towards_plus_x():  # the carried stacks' "the cell before", with no cell before x = 0
    got = np.asarray(shift_x(jnp.asarray(LINES), -1, False))
    np.testing.assert_array_equal(got[..., 1:], LINES[..., :-1])
    assert not got[..., 0].any()


def test_terraces_count_the_grains_below_and_where_they_end():
    blocked = LINES | OTHER  # a grain below is blocked, as in the force pass
    for reverse in (True, False):
        n, drop = (np.asarray(a) for a in terraces(jnp.asarray(LINES), jnp.asarray(blocked), reverse=reverse))
        for nn, dd, g, b in zip(_each_line(n), _each_line(drop), _each_line(LINES), _each_line(blocked)):
            size = g.size
            for x in range(size):
                step = 1 if reverse else -1  # the run from x towards +x (reverse walk) or towards -x
                k = x
                while 0 <= k < size and g[k]:
                    k += step
                assert nn[x] == abs(k - x)
                assert dd[x] == (0 <= k < size and not b[k])


def test_step_slope_matches_the_numpy_oracle():
    blocked_row, grain_below = RNG.random((2, 40, 17)) < 0.5
    blocked_below = grain_below | (RNG.random((40, 17)) < 0.3)
    # The 40 rows as one 2D lattice (40, 17): its step slopes along x are the row-by-row slopes.
    got = np.asarray(step_slopes(jnp.asarray(blocked_row), jnp.asarray(grain_below), jnp.asarray(blocked_below)))
    assert got.shape == (1, 40, 17)
    got = got[0]
    np.testing.assert_array_equal(got, oracle_step_slope(blocked_row, grain_below, blocked_below))
    assert np.any(got > 0) and np.any(got < 0)


def test_grouped_stacks_equal_shapes_and_keeps_the_order():
    calls = []

    def fn(a, b):
        calls.append(a.shape)
        return a + 10 * b

    a = [jnp.ones((2, 3)), jnp.zeros((3, 2)), 2 * jnp.ones((2, 3))]
    b = [jnp.zeros((2, 3)), jnp.ones((3, 2)), jnp.ones((2, 3))]
    out = grouped(fn, a, b)
    assert sorted(calls) == [(1, 3, 2), (2, 2, 3)]  # one call per shape
    for o, x, y in zip(out, a, b):
        np.testing.assert_array_equal(o, x + 10 * y)


def test_line_views_invert_on_a_non_square_lattice():
    a = jnp.asarray(np.arange(3 * 5 * 7).reshape(3, 5, 7))
    for axis in (1, 2):
        lines = line_view(a, axis, flat=True)
        assert lines.shape == (a.size // a.shape[axis], a.shape[axis])
        assert np.array_equal(np.asarray(line_unview(lines, axis, shape=a.shape)), np.asarray(a))


def test_line_views_move_the_axis_last_and_flip_it():
    a = np.arange(3 * 5 * 7).reshape(3, 5, 7)
    for axis in (0, 1, 2):
        for flip in (False, True):
            want = np.moveaxis(a, axis, -1)[..., ::-1] if flip else np.moveaxis(a, axis, -1)
            view = line_view(jnp.asarray(a), axis, flip)
            flat = line_view(jnp.asarray(a), axis, flip, flat=True)
            np.testing.assert_array_equal(view, want)
            np.testing.assert_array_equal(flat, want.reshape(-1, a.shape[axis]))
            np.testing.assert_array_equal(line_unview(view, axis, flip), a)
            np.testing.assert_array_equal(line_unview(flat, axis, flip, a.shape), a)
