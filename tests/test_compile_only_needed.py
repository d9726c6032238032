"""Whatever a scene or rule does not use is left out at trace time (checked on the jaxpr)."""
import jax
import jax.numpy as jnp
import numpy as np

from jaxca import engine, scenes
from jaxca.coefficients import FIELDS, Friction
from jaxca.engine import packed
from jaxca.rules import FRICTION, MOORE


def _walk(jaxpr):
    """Every equation of a closed jaxpr, sub-jaxprs (scan, while, cond, pjit bodies) included."""
    for eqn in jaxpr.eqns:
        yield eqn
        for v in eqn.params.values():
            for sub in (v if isinstance(v, (tuple, list)) else (v,)):
                inner = getattr(sub, "jaxpr", None)
                if inner is not None:
                    yield from _walk(inner if hasattr(inner, "eqns") else inner.jaxpr)


def _step_jaxpr(scene, rule, params=None):
    step = engine.make_step(scene, rule)
    p = jax.tree.map(jnp.float32, params or {})
    state = engine.State(jnp.asarray(scene.init), jnp.int32(0))
    return jax.make_jaxpr(lambda s, p: step(s, jax.random.key(0), p))(state, p)


def _prims(closed):
    return {e.primitive.name for e in _walk(closed.jaxpr)}


def _count(closed):
    return sum(1 for _ in _walk(closed.jaxpr))


OPEN = scenes.cylinder(7, 6, margin=8)
MU = {"friction": Friction()}


def test_gravity_rule_compiles_no_force_pass():
    moore = _prims(_step_jaxpr(OPEN, MOORE))
    friction = _prims(_step_jaxpr(OPEN, FRICTION, MU))
    assert "scan" in friction  # the force pass walks down the rows
    assert not moore & {"scan", "while", "cumsum", "cummin", "cummax"}
    words = jnp.zeros((2, *OPEN.shape), jnp.uint32)
    bits = jax.make_jaxpr(jax.vmap(packed.make_packed_step(MOORE), in_axes=(0, 0, None)))(words, words, None)
    assert not _prims(bits) & {"scan", "while", "convert_element_type", "select_n"}  # pure bitwise logic


def test_scene_without_walls_compiles_no_wall_terms():
    solid = np.zeros(OPEN.shape, bool)
    solid[-1, 0] = True  # one solid cell far from the grains: the same automaton, but wall terms are traced
    walled = scenes.Scene("walled", OPEN.init, solid)
    assert _count(_step_jaxpr(OPEN, MOORE)) < _count(_step_jaxpr(walled, MOORE))
    assert _count(_step_jaxpr(OPEN, FRICTION, MU)) < _count(_step_jaxpr(walled, FRICTION, MU))
    assert _count(_step_jaxpr(OPEN, MOORE)) < _count(_step_jaxpr(scenes.hourglass(), MOORE))
    # mu_wall is an input of the open scene's step that no equation reads.
    closed = _step_jaxpr(OPEN, FRICTION, MU)
    names = [n for n in FIELDS if getattr(MU["friction"], n) is not None]  # the step's last inputs, in order
    mu_wall_var = closed.jaxpr.invars[-len(names) + names.index("mu_wall")]
    used = {id(v) for e in _walk(closed.jaxpr) for v in e.invars}
    assert id(mu_wall_var) not in used
    walled_closed = _step_jaxpr(walled, FRICTION, MU)
    used_w = {id(v) for e in _walk(walled_closed.jaxpr) for v in e.invars}
    assert id(walled_closed.jaxpr.invars[-len(names) + names.index("mu_wall")]) in used_w


def test_scene_without_pipe_compiles_no_schedule():
    lifted = scenes.cylinder(7, 6, margin=8, lift_speed=0.5)
    assert OPEN.param_names == () and lifted.param_names == ("lift_speed",)
    assert OPEN.solid_fn()(jnp.int32(3), {}) is None
    assert OPEN.schedule_done() is None
    assert _count(_step_jaxpr(OPEN, MOORE)) < _count(_step_jaxpr(lifted, MOORE, {"lift_speed": 0.5}))
