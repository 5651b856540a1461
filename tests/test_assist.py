"""The root assist (core/sim/assist.py): off it changes nothing, its wrench is the one asked
for (momentum of a body in the air), capped, and pulls a standing character the right way."""

from __future__ import annotations

from dataclasses import replace

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from core.character.skeleton import SKELETON
from core.rotations import axis_angle_to_quat, heading_angle, quat_mul, quat_rotate, yaw_quat
from core.sim.assist import (
    NO_ASSIST,
    AssistConfig,
    RootState,
    assist_wrench,
    body_inertia,
    rotation_error,
)
from core.sim.simulator import SimConfig, control_step, init, load_system, standing_state

CONFIG = SimConfig(substeps=4)  # 120 Hz keeps these tests quick
GRAVITY = 9.81


@pytest.fixture(scope="module")
def sys():
    return load_system(CONFIG)


def momentum(sys, state) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The humanoid's linear momentum (3,), angular momentum about its centre of mass (3,)
    and the centre of mass (3,), from Brax's link states."""
    n = SKELETON.num_links
    body = sys.link.inertia
    mass = np.asarray(body.mass[:n])
    offset = quat_rotate(state.x.rot[:n], body.transform.pos[:n])
    com = np.asarray(state.x.pos[:n] + offset)
    ang = np.asarray(state.xd.ang[:n])
    vel = np.asarray(state.xd.vel[:n]) + np.cross(ang, np.asarray(offset))
    centre = (mass[:, None] * com).sum(0) / mass.sum()
    spin = np.zeros(3)
    for i in range(n):
        # Rows: the inertia frame's axes in the world, so rot.T @ I @ rot is world-frame.
        rot = np.asarray(quat_rotate(quat_mul(state.x.rot[i], body.transform.rot[i]),
                                     jnp.eye(3)))
        spin += rot.T @ np.asarray(body.i[i]) @ rot @ ang[i]
    orbit = np.cross(com - centre, mass[:, None] * vel).sum(0)
    return (mass[:, None] * vel).sum(0), orbit + spin, centre


def airborne(sys):
    state = standing_state(CONFIG, sys)
    q = state.q.at[2].add(2.0)  # 2 m up: nothing touches the floor for a step
    return init(CONFIG, sys, q, jnp.zeros_like(state.qd))


def test_rotation_error_is_the_shorter_rotation_vector():
    turn = rotation_error(yaw_quat(jnp.float32(0.5)), jnp.array([1.0, 0.0, 0.0, 0.0]))
    np.testing.assert_allclose(np.asarray(turn), [0.0, 0.0, 0.5], atol=1e-6)
    tilted = axis_angle_to_quat(jnp.array([1.0, 0.0, 0.0]), jnp.float32(-0.3))
    same = rotation_error(-tilted, jnp.array([1.0, 0.0, 0.0, 0.0]))  # q and -q alike
    np.testing.assert_allclose(np.asarray(same), [-0.3, 0.0, 0.0], atol=1e-6)
    grad = jax.grad(lambda q: jnp.sum(rotation_error(q, q)))(tilted)
    assert np.isfinite(np.asarray(grad)).all()  # finite at zero error


def test_wrench_points_at_the_reference_and_is_capped():
    here = RootState(jnp.zeros(3), jnp.array([1.0, 0.0, 0.0, 0.0]), jnp.zeros(3), jnp.zeros(3))
    there = here._replace(pos=jnp.array([0.1, 0.0, 0.0]), rot=yaw_quat(jnp.float32(0.2)))
    inertia = jnp.diag(jnp.array([7.8, 7.5, 0.46]))
    free = AssistConfig(max_force=1e9, max_torque=1e9)
    force, torque = assist_wrench(free, here, there, jnp.float32(45.0), inertia)
    omega2 = (2 * np.pi) ** 2  # 1 Hz spring
    np.testing.assert_allclose(np.asarray(force), [45.0 * omega2 * 0.1, 0, 0], rtol=1e-5)
    np.testing.assert_allclose(np.asarray(torque), [0, 0, 0.46 * omega2 * 0.2], rtol=1e-4)
    capped = assist_wrench(replace(free, max_force=20.0, max_torque=1.0), here, there,
                           jnp.float32(45.0), inertia)
    assert float(jnp.linalg.norm(capped[0])) == pytest.approx(20.0, rel=1e-5)
    assert float(jnp.linalg.norm(capped[1])) == pytest.approx(1.0, rel=1e-5)
    zero = assist_wrench(free, here, here, jnp.float32(45.0), inertia)
    assert float(jnp.abs(jnp.concatenate(zero)).max()) == 0.0


def test_body_inertia_rotates_with_the_body(sys):
    state = standing_state(CONFIG, sys)
    mass, inertia = body_inertia(sys, state, SKELETON.num_links)
    assert float(mass) == pytest.approx(SKELETON.total_mass)
    inertia = np.asarray(inertia)
    np.testing.assert_allclose(inertia, inertia.T, atol=1e-5)
    # Standing: the long axis is vertical, so yaw is the easy axis (a tenth of pitch).
    assert inertia[2, 2] < 0.2 * min(inertia[0, 0], inertia[1, 1])
    turn = axis_angle_to_quat(jnp.array([0.0, 1.0, 0.0]), jnp.float32(np.pi / 2))
    lying = init(CONFIG, sys, state.q.at[3:7].set(turn), state.qd)
    _, rotated = body_inertia(sys, lying, SKELETON.num_links)
    r = np.asarray(quat_rotate(turn, jnp.eye(3))).T  # the rotation matrix
    np.testing.assert_allclose(np.asarray(rotated), r @ inertia @ r.T, atol=1e-3)


def test_the_wrench_changes_momentum_as_asked(sys):
    """In the air, over one physics step, linear momentum changes by (F + M g) dt and the
    angular momentum about the centre of mass by (tau + r x F) dt."""
    state = airborne(sys)
    targets = jnp.zeros(SKELETON.act_size)
    one = replace(CONFIG, substeps=1)
    dt = CONFIG.physics_dt  # the system steps at its own rate; `one` only takes one step
    p0, l0, centre = momentum(sys, state)
    # Reference 0.05 m above and turned 0.1 rad about z: a known force and torque.
    ref = RootState(state.x.pos[0] + jnp.array([0.0, 0.0, 0.05]),
                    quat_mul(yaw_quat(jnp.float32(0.1)), state.x.rot[0]),
                    jnp.zeros(3), jnp.zeros(3))
    assist = AssistConfig(max_force=1e9, max_torque=1e9)
    mass, inertia = body_inertia(sys, state, SKELETON.num_links)
    sim = RootState(state.x.pos[0], state.x.rot[0], state.xd.vel[0], state.xd.ang[0])
    force, torque = (np.asarray(w) for w in assist_wrench(assist, sim, ref, mass, inertia))
    after = jax.jit(lambda s: control_step(one, sys, s, targets, assist, ref))(state)
    p1, l1, _ = momentum(sys, after)
    weight = np.array([0.0, 0.0, -GRAVITY * float(mass)])
    np.testing.assert_allclose((p1 - p0) / dt, force + weight, rtol=0.02, atol=0.5)
    lever = np.asarray(state.x.pos[0]) - centre
    np.testing.assert_allclose((l1 - l0) / dt, torque + np.cross(lever, force), rtol=0.03,
                               atol=0.2)


def test_off_is_the_plain_simulation_and_on_pulls_towards_the_reference(sys):
    state = standing_state(CONFIG, sys)
    targets = jnp.zeros(SKELETON.act_size)
    here = RootState(state.x.pos[0], state.x.rot[0], jnp.zeros(3), jnp.zeros(3))
    plain = jax.jit(lambda s: control_step(CONFIG, sys, s, targets))
    off = jax.jit(lambda s: control_step(CONFIG, sys, s, targets, NO_ASSIST, here))
    # Enabled but with nothing to correct: the assisted physics step is Brax's own.
    idle = jax.jit(lambda s: control_step(CONFIG, sys, s, targets,
                                          AssistConfig(max_force=1e9, max_torque=1e9), here))
    np.testing.assert_array_equal(np.asarray(off(state).q), np.asarray(plain(state).q))
    np.testing.assert_allclose(np.asarray(idle(state).q), np.asarray(plain(state).q), atol=1e-5)
    ahead = here._replace(pos=here.pos + jnp.array([0.1, 0.0, 0.0]),
                          rot=yaw_quat(jnp.float32(0.5)))
    pull = jax.jit(lambda s: control_step(CONFIG, sys, s, targets,
                                          AssistConfig(max_force=1e9, max_torque=1e9), ahead))
    s = state
    for _ in range(30):  # 1 s
        s = pull(s)
    assert 0.03 < float(s.x.pos[0, 0]) < 0.1  # forwards, towards the reference, not past it
    assert 0.05 < float(heading_angle(s.x.rot[0])) < 0.5  # turned left, towards it
    with pytest.raises(ValueError, match="reference_root"):
        control_step(CONFIG, sys, state, targets, AssistConfig(max_force=1.0))
