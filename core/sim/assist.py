"""Root assist: a bounded external wrench on the pelvis towards the reference (optional).

Not in InsActor. A residual force on the root is the device of Residual Force Control
(Yuan and Kitani, NeurIPS 2020) for the gap between what a captured (or planned) motion
asks and what the simulated body can do; here the wrench is a hand-written spring-damper
on the pelvis, not a learnt output. Every joint is still moved by PD control only; the
wrench acts on the pelvis as a force at its origin and a torque, like a hand holding the
character up, and it is capped so that it can only help (docs/tracker.md measures how much
help the tracker needs). With `max_force = max_torque = 0` (the default) it is off and the
simulation is exactly the unassisted one.

The wrench is computed once per control step, from the state at its start and the
reference of the same instant (frame t), and held for its physics steps. Recomputed every
physics step, its damping acted on the 240 Hz motion of the light pelvis alone and
diverged within 20 steps of standing; held for 1/30 s it acts on the body as a whole.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp

from core.rotations import quat_conj, quat_mul, quat_rotate, quat_to_matrix


@dataclass(frozen=True)
class AssistConfig:
    """Caps and stiffness of the root assist. The wrench asks the whole body for a
    critically damped (at `damping_ratio` 1) spring's acceleration towards the reference
    pelvis: force = M (w^2 e + 2 zeta w de), torque = I (w^2 r + 2 zeta w dr), M the body's
    mass, I its inertia about its centre of mass (a standing body's yaw inertia is a tenth
    of its pitch inertia, so one fixed torque gain cannot suit both), w = 2 pi frequency."""

    max_force: float = 0.0  # [N] cap on the force's magnitude (body weight: 441 N); 0 = no force
    max_torque: float = 0.0  # [N m] cap on the torque's magnitude; 0 = no torque
    frequency: float = 1.0  # [Hz] the spring's natural frequency
    damping_ratio: float = 1.0  # 1 = critically damped

    @property
    def enabled(self) -> bool:
        return self.max_force > 0.0 or self.max_torque > 0.0


NO_ASSIST = AssistConfig()


class RootState(NamedTuple):
    """A pelvis state, world frame."""

    pos: jax.Array  # (3,) [m]
    rot: jax.Array  # (4,) wxyz
    vel: jax.Array  # (3,) [m/s]
    ang: jax.Array  # (3,) [rad/s]


def clip_norm(v: jax.Array, limit: float) -> jax.Array:
    """`v` scaled down to at most `limit` in magnitude (safe at zero)."""
    norm = jnp.sqrt(jnp.sum(v * v) + 1e-12)
    return v * jnp.minimum(1.0, limit / norm)


def rotation_error(target: jax.Array, actual: jax.Array) -> jax.Array:
    """(3,) [rad] world-frame rotation vector turning `actual` onto `target` (wxyz), the
    shorter way round, with a finite gradient at zero error."""
    error = quat_mul(target, quat_conj(actual))
    error = jnp.where(error[0] < 0.0, -error, error)
    sin_half = jnp.sqrt(jnp.sum(error[1:] ** 2) + 1e-12)
    return error[1:] * (2.0 * jnp.arctan2(sin_half, error[0]) / sin_half)


def assist_wrench(config: AssistConfig, sim: RootState, ref: RootState, mass: jax.Array,
                  inertia: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Force (3,) [N] and torque (3,) [N m], world frame, on the simulated pelvis `sim`
    towards the reference pelvis `ref`, each capped by the config; `mass` () [kg] and
    `inertia` (3, 3) [kg m^2] are the body's (`body_inertia`)."""
    omega = 2.0 * jnp.pi * config.frequency
    stiffness, damping = omega ** 2, 2.0 * config.damping_ratio * omega
    force = mass * (stiffness * (ref.pos - sim.pos) + damping * (ref.vel - sim.vel))
    torque = inertia @ (stiffness * rotation_error(ref.rot, sim.rot)
                        + damping * (ref.ang - sim.ang))
    return clip_norm(force, config.max_force), clip_norm(torque, config.max_torque)


def body_inertia(sys: Any, state: Any, links: int) -> tuple[jax.Array, jax.Array]:
    """Mass () [kg] and world-frame inertia (3, 3) [kg m^2] about the centre of mass of the
    first `links` links of a Brax pipeline state (the humanoid, not the box)."""
    body = sys.link.inertia
    mass = body.mass[:links]
    rot = quat_to_matrix(state.x.rot[:links]) @ quat_to_matrix(body.transform.rot[:links])
    com = state.x.pos[:links] + quat_rotate(state.x.rot[:links], body.transform.pos[:links])
    centre = jnp.sum(mass[:, None] * com, axis=0) / jnp.sum(mass)
    r = com - centre
    own = jnp.einsum("nij,njk,nlk->il", rot, body.i[:links], rot)
    parallel = jnp.sum(mass[:, None, None] * (jnp.sum(r * r, -1)[:, None, None] * jnp.eye(3)
                                              - r[:, :, None] * r[:, None, :]), axis=0)
    return jnp.sum(mass), own + parallel


def link_generalized_force(sys: Any, q: jax.Array, qd: jax.Array, force: jax.Array,
                           torque: jax.Array, link: int | jax.Array = 0) -> jax.Array:
    """(nv,) generalized force of a world-frame force at the origin of `link` (index into
    the skeleton's links, 0 = pelvis; may be traced) and a torque on it: J^T [f; tau], taken
    as the gradient of the power f . v + tau . w with respect to the joint velocities (v, w
    linear in qd), so no free-joint convention needs hand-coding."""
    from brax import kinematics

    def power(velocities: jax.Array) -> jax.Array:
        _, xd = kinematics.forward(sys, q, velocities)
        return jnp.dot(force, xd.vel[link]) + jnp.dot(torque, xd.ang[link])

    return jax.grad(power)(qd)


def assisted_physics_step(sys: Any, state: Any, act: jax.Array, qf_external: jax.Array) -> Any:
    """One step of Brax's generalized pipeline with an extra generalized force (nv,) added
    to the actuators' (the pipeline's own step takes no external force)."""
    from brax import actuator, kinematics
    from brax.generalized import constraint, dynamics, integrator, mass

    tau = actuator.to_tau(sys, act, state.q, state.qd) + qf_external
    state = state.replace(qf_smooth=dynamics.forward(sys, state, tau))
    state = state.replace(qf_constraint=constraint.force(sys, state))
    state = integrator.integrate(sys, state)
    x, xd = kinematics.forward(sys, state.q, state.qd)
    state = dynamics.transform_com(sys, state.replace(x=x, xd=xd))
    state = mass.matrix_inv(sys, state, sys.matrix_inv_iterations)
    return constraint.jacobian(sys, state)
