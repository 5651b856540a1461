"""The paper's perturbation: a 2 kg, 0.2 m box thrown at the character every second.

Each throw starts 2 m from the pelvis (horizontally, in a random direction) at a random height
of 0 to 1 m above it, and flies at 5 m/s on a ballistic arc that passes through the pelvis
(the launch velocity compensates for gravity over the flight time). The box is a real body of
the simulation (`SimConfig(projectile=True)`) and collides with the humanoid and the floor.
Once it has landed it is parked in the air again until the next throw (`park_if_landed`): a
box lying on the floor, however far off, changes the humanoid's contact forces through the
shared contact solve.

`push` is the box's hit without the box, for training: an instantaneous impulse at the origin
of one link (the pelvis, or a link drawn as often as the boxes hit it, `BOX_HIT_LINKS`). With
the box in its simulation, training took four times as long per iteration (24.5 s against
6.6 s with pushes, docs/tracker.md): the contacts it adds to every solve. A hit of the box
on a standing character is 7.8-13.1 N s, mostly horizontal and a little downward
(`PushConfig`).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import jax
import jax.numpy as jnp

from core.character.mjcf import PROJECTILE_HALF_SIZE
from core.character.skeleton import SKELETON
from core.sim.assist import link_generalized_force
from core.sim.simulator import PARKED_PROJECTILE_Q, SimConfig, init

# The box has landed when its centre is this low [m]: resting on a face it is at the half
# size, on an edge at 1.41 times it; in flight it is at the pelvis's height or above it, and
# lying on a foot it is higher.
LANDED_HEIGHT_M = 1.5 * PROJECTILE_HALF_SIZE

GRAVITY = 9.81  # [m/s^2]


# A hit of the box on the body: in one control step the box's velocity jumps by more than
# HIT_JUMP_M_S [m/s] (gravity adds 0.33 m/s) while its centre is within HIT_NEAR_M [m] of a
# link origin and more than HIT_OFF_FLOOR_M [m] above the floor (a bounce is no hit).
HIT_JUMP_M_S = 1.0
HIT_NEAR_M = 0.45
HIT_OFF_FLOOR_M = 0.3


@dataclass(frozen=True)
class PerturbationConfig:
    """How boxes are thrown."""

    interval_s: float = 1.0  # time between throws [s]
    distance_m: float = 2.0  # horizontal launch distance from the pelvis [m]
    max_height_m: float = 1.0  # launch height above the pelvis, uniform in [0, this] [m]
    speed_m_s: float = 5.0  # launch speed [m/s]


def throw(config: PerturbationConfig, key: jax.Array, target: jax.Array
          ) -> tuple[jax.Array, jax.Array]:
    """Box q (7,) and qd (6,) for a throw at world point `target` (3,) [m]."""
    direction_key, height_key = jax.random.split(key)
    angle = jax.random.uniform(direction_key, (), minval=-jnp.pi, maxval=jnp.pi)
    height = jax.random.uniform(height_key, (), minval=0.0, maxval=config.max_height_m)
    start = target + jnp.array([config.distance_m * jnp.cos(angle),
                                config.distance_m * jnp.sin(angle), height])
    offset = target - start
    flight_time = jnp.linalg.norm(offset) / config.speed_m_s
    velocity = offset / flight_time + jnp.array([0.0, 0.0, 0.5 * GRAVITY * flight_time])
    box_q = jnp.concatenate([start, jnp.array([1.0, 0.0, 0.0, 0.0])])
    return box_q, jnp.concatenate([velocity, jnp.zeros(3)])


def launch(sim: SimConfig, sys: Any, state: Any, config: PerturbationConfig,
           key: jax.Array) -> Any:
    """The state with the box relaunched at the humanoid's pelvis (everything else kept)."""
    if not sim.projectile:
        raise ValueError("throwing boxes needs SimConfig(projectile=True)")
    box_q, box_qd = throw(config, key, state.q[:3])
    q = state.q.at[SKELETON.q_size:].set(box_q)
    qd = state.qd.at[SKELETON.qd_size:].set(box_qd)
    return init(sim, sys, q, qd)


def box_motion(state: Any) -> tuple[jax.Array, jax.Array]:
    """The box's position (3,) [m] and velocity (3,) [m/s] in a state of the box system."""
    return state.q[SKELETON.q_size:SKELETON.q_size + 3], state.qd[SKELETON.qd_size:][:3]


def has_landed(box_position: jax.Array) -> jax.Array:
    """Whether a box at world position (..., 3) [m] lies on the floor."""
    return box_position[..., 2] < LANDED_HEIGHT_M


def park(sim: SimConfig, sys: Any, state: Any) -> Any:
    """The state with the box taken back to where it waits, at rest, high in the air
    (everything else kept): once it has landed it would sit on the floor, whose contacts
    change the humanoid's through the shared contact solve (simulator.PARKED_PROJECTILE_Q)."""
    if not sim.projectile:
        raise ValueError("parking the box needs SimConfig(projectile=True)")
    q = state.q.at[SKELETON.q_size:].set(jnp.asarray(PARKED_PROJECTILE_Q, state.q.dtype))
    return init(sim, sys, q, state.qd.at[SKELETON.qd_size:].set(0.0))


def park_if_landed(sim: SimConfig, sys: Any, state: Any) -> Any:
    """`park` once the box has landed, else the state as it is (a branch, so the re-init is
    paid only on the step it happens)."""
    landed = has_landed(box_motion(state)[0])
    return jax.lax.cond(landed, lambda s: park(sim, sys, s), lambda s: s, state)


def box_hits_body(box_position: jax.Array, box_velocity: jax.Array,
                  previous_box_velocity: jax.Array, link_pos: jax.Array) -> jax.Array:
    """Whether the box, at `box_position` (3,) [m] with `box_velocity` (3,) [m/s] after a
    control step and `previous_box_velocity` (3,) before it, hit the body whose link origins
    are at `link_pos` (13, 3) [m] in that step (the rule above)."""
    jump = jnp.linalg.norm(box_velocity - previous_box_velocity)
    near = jnp.min(jnp.linalg.norm(link_pos - box_position, axis=-1))
    return (jump > HIT_JUMP_M_S) & (near < HIT_NEAR_M) & (box_position[2] > HIT_OFF_FLOOR_M)


def is_throw_step(config: PerturbationConfig, step: jax.Array, control_hz: float) -> jax.Array:
    """Whether control step `step` (counting from 0) starts a throw: every interval, from
    the first interval on (not at t = 0)."""
    period = jnp.maximum(jnp.round(config.interval_s * control_hz), 1).astype(jnp.int32)
    return (step > 0) & (step % period == 0)


def throw_on_schedule(config: PerturbationConfig, sim: SimConfig, sys: Any, state: Any,
                      step: jax.Array, key: jax.Array) -> Any:
    """The state before control step `step` of a rollout with boxes thrown: the box relaunched
    at the pelvis on a throw step (`key` aims it), parked once it has landed."""
    state = jax.lax.cond(is_throw_step(config, step, sim.control_hz),
                         lambda s: launch(sim, sys, s, config, key), lambda s: s, state)
    return park_if_landed(sim, sys, state)


# Where the evaluation's boxes hit a walking character: the link whose origin is nearest the
# box's centre when its velocity jumps, over 212 first hits after a throw (4 locomotion
# clips, 10 seeds each, tracker locomotion_push_every; `bench.box_hits`, docs/tracker.md
# session 32), both sides pooled and halved. The pelvis origin is seldom nearest: a box at
# its height is nearer a hip (the thigh's origin).
BOX_HIT_LINKS: tuple[tuple[str, float], ...] = (
    ("pelvis", 4.0), ("chest", 20.0), ("head", 2.0),
    ("right_upper_arm", 10.5), ("right_forearm", 37.0),
    ("left_upper_arm", 10.5), ("left_forearm", 37.0),
    ("right_thigh", 19.0), ("right_shin", 21.0), ("right_foot", 5.5),
    ("left_thigh", 19.0), ("left_shin", 21.0), ("left_foot", 5.5),
)


@dataclass(frozen=True)
class PushConfig:
    """Impulses like the box's hits (measured on a standing character, docs/tracker.md)."""

    min_impulse: float = 8.0  # [N s] magnitude, uniform in [min, max]
    max_impulse: float = 13.0  # [N s]
    # Downward component per unit of horizontal one: the box arrives on a falling arc.
    downward: float = 0.3
    # (link name, weight) pairs the pushed link is drawn from; the default is the pelvis
    # alone (what every run with pushes before session 32 used).
    links: tuple[tuple[str, float], ...] = (("pelvis", 1.0),)
    # Share of the pushes that come from the front: directed against the body's heading,
    # within 90 degrees of straight back; the rest come from any horizontal direction. The
    # walk's falls under the evaluation's boxes follow boxes that hit it from the front, 36
    # of 37 over two trackers (docs/tracker.md, session 45).
    from_front_share: float = 0.0


def random_impulse(config: PushConfig, key: jax.Array, heading: jax.Array | float = 0.0
                   ) -> jax.Array:
    """A world-frame impulse (3,) [N s]: random horizontal direction (from the front of a
    body heading `heading` [rad] with probability `config.from_front_share`), magnitude
    uniform."""
    direction_key, size_key = jax.random.split(key)
    angle = jax.random.uniform(direction_key, (), minval=-jnp.pi, maxval=jnp.pi)
    if config.from_front_share > 0:  # runs without it draw what they drew before
        front = jax.random.uniform(jax.random.fold_in(direction_key, 1)) < config.from_front_share
        angle = jnp.where(front, heading + jnp.pi + angle / 2, angle)
    size = jax.random.uniform(size_key, (), minval=config.min_impulse, maxval=config.max_impulse)
    direction = jnp.array([jnp.cos(angle), jnp.sin(angle), -config.downward])
    return size * direction / jnp.linalg.norm(direction)


def random_link(config: PushConfig, key: jax.Array) -> jax.Array:
    """() int32: the index of the link to push (into `SKELETON.names`), drawn from
    `config.links` by weight."""
    indices = jnp.array([SKELETON.names.index(name) for name, _ in config.links])
    weights = jnp.array([weight for _, weight in config.links])
    return indices[jax.random.categorical(key, jnp.log(weights))]


def push(sim: SimConfig, sys: Any, state: Any, impulse: jax.Array,
         link: int | jax.Array = 0) -> Any:
    """The state just after an impulse (3,) [N s] at the origin of `link` (0 = pelvis),
    world frame: qd + M(q)^-1 J^T p (generalized pipeline, whose state carries M^-1).
    Contacts answer it from the next physics step on."""
    if sim.pipeline != "generalized":
        raise ValueError("push needs the generalized pipeline's mass matrix")
    kick = link_generalized_force(sys, state.q, state.qd, impulse, jnp.zeros(3), link)
    return init(sim, sys, state.q, state.qd + state.mass_mx_inv @ kick)
