"""Pure `init` / `step` for the humanoid on a Brax pipeline, with PD control at 30 Hz.

The physics state is Brax's immutable pipeline state; `control_step` holds one set of PD
targets for `substeps` physics steps inside `lax.scan`, so a whole rollout is one jit-able,
differentiable function. The system is passed explicitly everywhere.
"""

from __future__ import annotations

import functools
import json
from dataclasses import asdict, dataclass
from typing import Any

import jax
import jax.numpy as jnp

from core.character.mjcf import mjcf_xml
from core.character.skeleton import SKELETON
from core.sim.assist import (
    NO_ASSIST,
    AssistConfig,
    RootState,
    assist_wrench,
    assisted_physics_step,
    body_inertia,
    link_generalized_force,
)

PIPELINES = ("generalized", "positional", "spring", "mjx")


@dataclass(frozen=True)
class SimConfig:
    """How the character is simulated."""

    control_hz: float = 30.0  # PD targets change this often [Hz] (the motion frame rate)
    substeps: int = 8  # physics steps per control step: 8 -> 240 Hz (paper: 16, 480 Hz)
    pipeline: str = "generalized"  # Brax pipeline; see docs/physics.md for the comparison
    projectile: bool = False  # include the 2 kg thrown box (perturbation runs)
    solver_iterations: int = 32  # Brax constraint-solver iterations (cost of gradients!)
    # True: the whole PD torque kp (target - q) - kd qd is clipped to each hinge's limit
    # (DeepMimic's PD). False (checkpoints before session 11): only the stiffness term is,
    # and the joint damping is not, which caps every hinge's speed at limit / kd (knee: 3
    # rad/s, below the walk's 6 rad/s; docs/physics.md).
    limit_total_torque: bool = False

    @property
    def physics_dt(self) -> float:
        """[s] one physics step."""
        return 1.0 / (self.control_hz * self.substeps)

    def to_json(self) -> str:
        return json.dumps(asdict(self))

    @classmethod
    def from_json(cls, text: str) -> SimConfig:
        return cls(**json.loads(text))


@functools.lru_cache(maxsize=8)
def load_system(config: SimConfig = SimConfig()) -> Any:
    """The Brax `System` for `config` (built once per config)."""
    from brax.io import mjcf

    if config.pipeline not in PIPELINES:
        raise ValueError(f"unknown pipeline {config.pipeline!r}; choose from {PIPELINES}")
    return mjcf.loads(mjcf_xml(timestep=config.physics_dt, projectile=config.projectile,
                               solver_iterations=config.solver_iterations,
                               force_limited=not config.limit_total_torque))


def pipeline_module(config: SimConfig) -> Any:
    """The Brax pipeline module (with `init(sys, q, qd)` and `step(sys, state, act)`)."""
    import importlib

    return importlib.import_module(f"brax.{config.pipeline}.pipeline")


def init(config: SimConfig, sys: Any, q: jax.Array, qd: jax.Array) -> Any:
    """Pipeline state from generalized coordinates q (nq,) and velocities qd (nv,)."""
    return pipeline_module(config).init(sys, q, qd)


_KP, _KD, _TORQUE_LIMIT = SKELETON.hinge_gains


def total_torque_targets(state: Any, targets: jax.Array) -> jax.Array:
    """PD targets (28,) [rad] that make the unclipped stiffness actuators, together with the
    implicit joint damping, apply the DeepMimic torque clip(kp (targets - q) - kd qd, +-limit).

    The actuator then gives kp (result - q) = clip(...) + kd qd, and the damping takes
    kd qd back (implicitly, at the step's end velocity, so to first order in dt)."""
    q, qd = humanoid_q(state)[7:], humanoid_qd(state)[6:]
    torque = jnp.clip(_KP * (targets - q) - _KD * qd, -_TORQUE_LIMIT, _TORQUE_LIMIT)
    return q + (torque + _KD * qd) / _KP


def control_step(config: SimConfig, sys: Any, state: Any, targets: jax.Array,
                 assist: AssistConfig = NO_ASSIST, reference_root: RootState | None = None
                 ) -> Any:
    """Advance one control period (1 / control_hz s) holding PD targets (28,) [rad].

    With an enabled `assist` (generalized pipeline only), a wrench towards the reference
    pelvis of the same instant, `reference_root`, is also held on the pelvis for the period
    (core/sim/assist.py). With `config.limit_total_torque` the targets are re-expressed
    every physics step so that the whole PD torque is clipped (`total_torque_targets`)."""
    def actuation(s: Any) -> jax.Array:
        return total_torque_targets(s, targets) if config.limit_total_torque else targets

    if assist.enabled:
        if config.pipeline != "generalized" or reference_root is None:
            raise ValueError("the root assist needs the generalized pipeline and a reference_root")
        sim = RootState(state.x.pos[0], state.x.rot[0], state.xd.vel[0], state.xd.ang[0])
        mass, inertia = body_inertia(sys, state, SKELETON.num_links)
        force, torque = assist_wrench(assist, sim, reference_root, mass, inertia)
        external = link_generalized_force(sys, state.q, state.qd, force, torque)

        def physics_step(s, _):
            return assisted_physics_step(sys, s, actuation(s), external), None
    else:
        step = pipeline_module(config).step

        def physics_step(s, _):
            return step(sys, s, actuation(s)), None

    state, _ = jax.lax.scan(physics_step, state, None, length=config.substeps)
    return state


def humanoid_q(state: Any) -> jax.Array:
    """The humanoid's q (35,) out of a pipeline state (which may also hold the box)."""
    return state.q[..., : SKELETON.q_size]


def humanoid_qd(state: Any) -> jax.Array:
    """The humanoid's qd (34,) out of a pipeline state."""
    return state.qd[..., : SKELETON.qd_size]


def link_frames(state: Any) -> tuple[jax.Array, jax.Array]:
    """The humanoid's link positions (13, 3) [m] and rotations (13, 4) wxyz from Brax."""
    n = SKELETON.num_links
    return state.x.pos[..., :n, :], state.x.rot[..., :n, :]


def link_velocities(state: Any) -> tuple[jax.Array, jax.Array]:
    """The humanoid's link linear (13, 3) [m/s] and angular (13, 3) [rad/s] velocities,
    world frame, at the link origins."""
    n = SKELETON.num_links
    return state.xd.vel[..., :n, :], state.xd.ang[..., :n, :]


def humanoid_state(config: SimConfig, sys: Any, q: jax.Array, qd: jax.Array) -> Any:
    """Pipeline state of the humanoid at q (35,), qd (34,), with the box (if the config
    has one) parked far away in the air, at rest."""
    if config.projectile:
        q = jnp.concatenate([q, jnp.asarray(PARKED_PROJECTILE_Q, q.dtype)])
        qd = jnp.concatenate([qd, jnp.zeros(6, qd.dtype)])
    return init(config, sys, q, qd)


def standing_state(config: SimConfig, sys: Any) -> Any:
    """At rest, all angles zero, soles on the floor (the box, if any, parked in the air)."""
    from core.character.mjcf import STANDING_ROOT_HEIGHT

    q = jnp.zeros(SKELETON.q_size).at[2].set(STANDING_ROOT_HEIGHT).at[3].set(1.0)
    return humanoid_state(config, sys, q, jnp.zeros(SKELETON.qd_size))


# Where the box waits between throws: far off and high in the air, out of every contact. Not
# on the floor: Brax's contact solver is one projected-gradient solve over all contacts with
# a few iterations and a shared line search, so a box resting on the floor 70 m away changes
# the humanoid's contact forces, and a tracker up 10 s without it fell at 2.4 s
# (docs/physics.md, session 31). From 1000 m it falls for 14 s before it could land.
PARKED_PROJECTILE_Q = (50.0, 50.0, 1000.0, 1.0, 0.0, 0.0, 0.0)
