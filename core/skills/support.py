"""Gravity compensation: the joint torques that hold the simulated pose against gravity,
turned into PD-target offsets (docs/tracker.md).

Not in the paper. A PD joint only produces torque from an error, kp (target - q), so under
load it sags until the error pays for the load: each knee of a mild crouch (hips 0.5 rad)
carries 33 N m, so it settles 0.07 rad off a kp = 500 target. Adding tau_g / kp to the
targets removes that sag before it starts (tests/test_support.py). On the feed-forward
tracker it keeps the locomotion clips up longer; with the balance feedback it does not
(docs/tracker.md, session 8), so it is a yardstick of `bench.tracker_baselines`, not part
of the tracker.

The torques are those of static equilibrium with the pelvis as the root: gravity on every
link, and the floor pushing each planted foot up,
    tau = d/dq [ g sum_i m_i z_i(q)  -  sum_f F_f z_f(q) ],
z_i the links' centres of mass and z_f the points of the feet where the floor's vertical
forces F_f act (held fixed in their foot's frame while differentiating). One foot down: it
carries the whole weight under the centre of mass, so the stance ankle, knee and hip take
the torques that hold the body over the foot. Both feet down: they share the weight by
where the centre of mass lies between them, each near its own sole, so that the floor's
forces and the weight exert no net moment. In flight nothing needs
holding: the torques fade with the feet's contact. A foot is planted while its ankle is
below balance.py's `STANCE_FOOT_HEIGHT` (`planted`), measured on the simulated character.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from core.character.kinematics import forward_kinematics
from core.character.skeleton import SKELETON
from core.rotations import quat_conj, quat_rotate
from core.skills.balance import FOOT, planted

GRAVITY = 9.81  # [m/s^2]
LINK_MASS = np.array([sum(g.mass for g in link.geoms) for link in SKELETON.links])  # (13,) [kg]
# (13, 3) [m] each link's centre of mass in its own frame (its shapes' centres, mass-weighted).
LINK_COM = np.array([np.sum([g.mass * np.asarray(g.pos) for g in link.geoms], axis=0)
                     / sum(g.mass for g in link.geoms) for link in SKELETON.links])
HINGE_KP = np.asarray(SKELETON.hinge_gains[0])  # (28,) [N m / rad]
LEFT, RIGHT = FOOT["left"], FOOT["right"]
FEET = np.array([LEFT, RIGHT])


def centres_of_mass(pos: jax.Array, rot: jax.Array) -> jax.Array:
    """(13, 3) [m] link centres of mass from link frames (13, 3), (13, 4) wxyz."""
    return pos + quat_rotate(rot, jnp.asarray(LINK_COM, pos.dtype))


def floor_forces(q: jax.Array) -> tuple[jax.Array, jax.Array]:
    """The floor's vertical forces on the feet that hold the body of pose q (35,) up:
    (2,) [N] on the left and right foot, and (2, 3) [m] where they act, in each foot's own
    frame."""
    pos, rot = forward_kinematics(q)
    com = centres_of_mass(pos, rot)
    mass = jnp.asarray(LINK_MASS, q.dtype)
    body_com = jnp.sum(mass[:, None] * com, axis=0) / jnp.sum(mass)
    weight = GRAVITY * jnp.sum(mass)
    left, right = planted(pos[LEFT, 2]), planted(pos[RIGHT, 2])
    # Both down: the weight splits by where the centre of mass projects between the soles.
    sole = com[FEET].at[:, 2].set(0.0)
    across = sole[0, :2] - sole[1, :2]
    to_left = jnp.clip(jnp.dot(body_com[:2] - sole[1, :2], across)
                       / jnp.maximum(jnp.dot(across, across), 1e-6), 0.0, 1.0)
    both = left * right
    forces = weight * jnp.stack([both * to_left + left * (1.0 - right),
                                 both * (1.0 - to_left) + right * (1.0 - left)])
    # Where they act: together under the centre of mass, so that the weight and the floor
    # exert no net moment; both down, each under its own sole, shifted alike to that end.
    shares = forces / jnp.maximum(jnp.sum(forces), 1e-6)
    shift = body_com.at[2].set(0.0) - jnp.sum(shares[:, None] * sole, axis=0)
    points = sole + shift
    local = quat_rotate(quat_conj(rot[FEET]), points - pos[FEET])
    return forces, local


def gravity_torques(q: jax.Array) -> jax.Array:
    """(28,) [N m] hinge torques that hold the pose q (35,) against gravity, the planted feet
    carrying the body."""
    forces, local = jax.lax.stop_gradient(floor_forces(q))
    mass = jnp.asarray(LINK_MASS, q.dtype)
    supported = jnp.sum(forces) / (GRAVITY * jnp.sum(mass))  # 0 in flight, 1 on the floor

    def potential(hinges):
        pos, rot = forward_kinematics(q.at[7:].set(hinges))
        links = GRAVITY * jnp.sum(mass * centres_of_mass(pos, rot)[:, 2])
        contacts = pos[FEET] + quat_rotate(rot[FEET], local)
        return supported * links - jnp.sum(forces * contacts[:, 2])

    return jax.grad(potential)(q[7:])


def gravity_offsets(q: jax.Array, gain: float = 1.0) -> jax.Array:
    """(28,) [rad] PD-target offsets gain * tau_g / kp for the simulated pose q (35,)."""
    return gain * gravity_torques(q) / jnp.asarray(HINGE_KP, q.dtype)
