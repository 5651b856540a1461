"""Gravity compensation: where the floor carries the body, and that the torques hold poses."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from core.character.kinematics import forward_kinematics
from core.character.mjcf import STANDING_ROOT_HEIGHT
from core.character.skeleton import SKELETON
from core.rotations import quat_rotate
from core.sim.simulator import SimConfig, control_step, humanoid_q, init, load_system
from core.skills.support import (
    FEET,
    GRAVITY,
    LEFT,
    LINK_MASS,
    centres_of_mass,
    floor_forces,
    gravity_offsets,
    gravity_torques,
)

WEIGHT = GRAVITY * LINK_MASS.sum()  # [N]


def hinge(name: str, k: int = 0) -> int:
    """Index among the 35 q entries of a link's k-th hinge."""
    return SKELETON.q_slices[SKELETON.index(name)].start + k


def standing(**angles: float) -> jax.Array:
    """(35,) all angles zero, soles on the floor, then the given q entries (by index)."""
    q = jnp.zeros(SKELETON.q_size).at[2].set(STANDING_ROOT_HEIGHT).at[3].set(1.0)
    for index, value in angles.items():
        q = q.at[int(index)].set(value)
    return q


def on_left_foot() -> jax.Array:
    """Standing with the right leg lifted (hip flexed, knee bent): the right ankle is 0.2 m
    or more above the floor."""
    return standing(**{str(hinge("right_thigh")): 0.8, str(hinge("right_shin")): -1.2})


def crouch(depth: float) -> jax.Array:
    """Both feet flat on the floor, hips and ankles flexed by `depth` and knees by twice it
    [rad], the centre of mass over the feet."""
    angles = {}
    for side in ("left", "right"):
        angles[str(hinge(f"{side}_thigh"))] = -depth  # its Y hinge
        angles[str(hinge(f"{side}_shin"))] = -2 * depth
        angles[str(hinge(f"{side}_foot", 2))] = -depth  # its Y hinge
    q = standing(**angles)
    return q.at[2].add(0.05 - forward_kinematics(q)[0][LEFT, 2])  # ankles 5 cm up


def world_points(q: jax.Array, local: jax.Array) -> jax.Array:
    pos, rot = forward_kinematics(q)
    return pos[FEET] + quat_rotate(rot[FEET], local)


def body_com(q: jax.Array) -> np.ndarray:
    com = centres_of_mass(*forward_kinematics(q))
    return np.asarray((LINK_MASS[:, None] * com).sum(0) / LINK_MASS.sum())


def test_two_feet_share_the_weight_without_a_moment() -> None:
    q = standing()
    forces, local = floor_forces(q)
    np.testing.assert_allclose(forces, [WEIGHT / 2, WEIGHT / 2], rtol=1e-2)
    points = np.asarray(world_points(q, local))
    np.testing.assert_allclose(points[:, 2], 0.0, atol=1e-6)
    # The weighted point of action is under the centre of mass: no net moment.
    np.testing.assert_allclose((forces[:, None] * points).sum(0)[:2] / forces.sum(),
                               body_com(q)[:2], atol=1e-4)


def test_one_foot_carries_all_under_the_centre_of_mass() -> None:
    q = on_left_foot()
    forces, local = floor_forces(q)
    np.testing.assert_allclose(forces, [WEIGHT, 0.0], rtol=1e-2)
    np.testing.assert_allclose(np.asarray(world_points(q, local))[0, :2], body_com(q)[:2],
                               atol=1e-4)


def test_nothing_to_hold_in_flight() -> None:
    q = on_left_foot().at[2].add(0.5)
    assert float(jnp.abs(floor_forces(q)[0]).max()) < 1e-3
    assert float(jnp.abs(gravity_torques(q)).max()) < 1e-2


def test_crouching_knees_carry_the_weight_about_their_lever() -> None:
    """Each knee of a crouch carries half the weight: about (M g / 2) times the horizontal
    distance from the knee to the centre of mass (the shank and foot add a little), more
    the deeper the crouch."""
    torques = {}
    for depth in (0.25, 0.5):
        q = crouch(depth)
        tau = np.asarray(gravity_torques(q))
        knee_x = float(forward_kinematics(q)[0][SKELETON.index("left_shin"), 0])
        lever = abs(knee_x - body_com(q)[0])
        for side in ("left", "right"):
            torques[depth, side] = tau[hinge(f"{side}_shin") - 7]
            np.testing.assert_allclose(abs(torques[depth, side]), WEIGHT / 2 * lever, rtol=0.25)
    assert abs(torques[0.5, "left"]) > abs(torques[0.25, "left"]) + 10.0  # [N m]


def test_compensation_holds_poses_that_plain_pd_lets_sag() -> None:
    """Holding a pose with PD targets at it sags under gravity; with tau_g / kp added the
    hinges stay within a third of that (10 control steps, 0.33 s): an arm held forwards
    and a crouch."""
    config = SimConfig()
    sys = load_system(config)

    @jax.jit
    def hold(q0: jax.Array, gain: jax.Array) -> jax.Array:
        def step(state, _):
            targets = q0[7:] + gain * gravity_offsets(humanoid_q(state))
            return control_step(config, sys, state, targets), None

        start = init(config, sys, q0, jnp.zeros(SKELETON.qd_size))
        return humanoid_q(jax.lax.scan(step, start, None, length=10)[0])

    arm_forward = standing(**{str(hinge("right_upper_arm", 2)): -1.3})
    for q0 in (arm_forward, crouch(0.5)):
        sag = {g: float(jnp.abs(hold(q0, jnp.float32(g))[7:] - q0[7:]).max()) for g in (0, 1)}
        assert sag[0] > 0.01, sag
        assert sag[1] < sag[0] / 3, sag
