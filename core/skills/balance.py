"""Hand-written balance feedback through the hips and ankles, added to PD targets
(docs/tracker.md).

Not in the paper. Plain PD tracking of a walk falls within a second: the pelvis tilts and,
above all, yaws away from the reference (0.5 rad within 0.7 s) while the feet stay put.
This feedback turns the pelvis back through the stance hips (and, against the reaction,
the swing hips), places the swing foot against the pelvis's velocity error (SIMBICON's
foot placement) and tips the stance ankles against it (an ankle strategy), from the
simulated and reference link states of one frame. It keeps feed-forward PD walking three
times as long (0.97 -> 3.03 s, `bench.tracker_baselines`) and is an option of the skill
CVAE's controller (`SkillConfig.balance_feedback`).
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from core.character.skeleton import SKELETON
from core.rotations import heading_angle, quat_conj, quat_rotate, yaw_quat
from core.skills.observation import LinkState

SIDES = ("left", "right")
# Index of each hip's first hinge among the 28 actions; its hinges are Y, Z, X in the pelvis
# frame (the character faces +x, its left is +y).
HIP = {side: SKELETON.q_slices[SKELETON.index(f"{side}_thigh")].start - 7 for side in SIDES}
# Index of each ankle's first hinge; its hinges are Z, X, Y in the shin frame.
ANKLE = {side: SKELETON.q_slices[SKELETON.index(f"{side}_foot")].start - 7 for side in SIDES}
FOOT = {side: SKELETON.index(f"{side}_foot") for side in SIDES}
# NumPy, not JAX: a module-level JAX array would start JAX at import, before a process
# could pin its cores (core/cpu_cores.py).
UP = np.array([0.0, 0.0, 1.0], np.float32)
# [m] a reference foot whose origin (the ankle) is below this counts as planted: standing
# flat it is 5.0 cm up, 5.8 cm at the lowest of the walk (heel and toe rolls, the capture's
# 1 cm float), swinging 8-27 cm.
STANCE_FOOT_HEIGHT = 0.078
STANCE_SOFTNESS = 0.005  # [m] width of the sigmoid between stance and swing


class BalanceGains(NamedTuple):
    """Feedback gains, found by random search on first-fall times of five walks and turns
    from the best of a 42-point grid over the first three (docs/tracker.md)."""

    torso: float = 4.34  # stance hip pitch / roll per unit of pelvis up-axis error [rad]
    velocity: float = 0.44  # swing hip per pelvis velocity error [rad / (m/s)]
    yaw: float = 2.26  # stance hip yaw per pelvis heading error [rad / rad]
    swing_torso: float = -0.43  # swing hip pitch / roll per unit of up-axis error [rad]
    ankle_pitch: float = 0.27  # stance ankle pitch per forward velocity error [rad / (m/s)]
    ankle_roll: float = 0.45  # stance ankle roll per sideways velocity error [rad / (m/s)]


def planted(foot_height: jax.Array, stance_height: float = STANCE_FOOT_HEIGHT) -> jax.Array:
    """0..1, how planted a foot is from its origin's (the ankle's) height [m]."""
    return jax.nn.sigmoid((stance_height - foot_height) / STANCE_SOFTNESS)


def wrap(angle: jax.Array) -> jax.Array:
    """Angle [rad] in (-pi, pi]."""
    return jnp.arctan2(jnp.sin(angle), jnp.cos(angle))


DEFAULT_GAINS = BalanceGains()
NO_FEEDBACK = BalanceGains(*(0.0 for _ in BalanceGains._fields))


def balance_feedback(sim: LinkState, ref: LinkState, gains: BalanceGains = DEFAULT_GAINS,
                     stance_height: float = STANCE_FOOT_HEIGHT) -> jax.Array:
    """(28,) [rad] PD-target corrections on the hips for one frame's simulated and
    reference world-frame link states (13, ...).

    - Stance legs turn the pelvis back towards the reference's tilt and heading: with the
      foot planted, raising a hip angle by e turns the pelvis by -e about that hinge.
    - Swing legs move the foot towards where the pelvis is going too fast: forward is -Y,
      left is +X; their hips also react to the tilt (`swing_torso`).
    - Stance ankles push against the velocity error: toes down (+Y) when too fast forward,
      the sole's edge on that side down when too fast sideways.
    """
    inverse_heading = quat_conj(yaw_quat(heading_angle(sim.rot[0])))

    def up_axis(rot: jax.Array) -> jax.Array:
        return quat_rotate(inverse_heading, quat_rotate(rot, UP))

    up_error = up_axis(sim.rot[0]) - up_axis(ref.rot[0])
    pitch_error, roll_error = up_error[0], -up_error[1]  # leaning forward / rolled about +x
    yaw_error = wrap(heading_angle(sim.rot[0]) - heading_angle(ref.rot[0]))
    velocity_error = quat_rotate(inverse_heading, sim.vel[0] - ref.vel[0])
    out = jnp.zeros(SKELETON.act_size)
    for side in SIDES:
        stance = planted(ref.pos[FOOT[side], 2], stance_height)
        swing = 1.0 - stance
        y, z, x = HIP[side], HIP[side] + 1, HIP[side] + 2
        tilt = stance * gains.torso + swing * gains.swing_torso
        out = out.at[y].add(tilt * pitch_error - swing * gains.velocity * velocity_error[0])
        out = out.at[x].add(tilt * roll_error + swing * gains.velocity * velocity_error[1])
        out = out.at[z].add(stance * gains.yaw * yaw_error)
        out = out.at[ANKLE[side] + 2].add(stance * gains.ankle_pitch * velocity_error[0])
        out = out.at[ANKLE[side] + 1].add(-stance * gains.ankle_roll * velocity_error[1])
    return out
