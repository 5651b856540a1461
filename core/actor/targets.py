"""Kinematic plans as tracker targets, and the pieces of a plan an actor needs.

A plan's q (T, 35) is turned into per-frame link states by forward kinematics with
finite-difference velocities (`core.data.motion.Motion`), so targets always have valid bone
lengths whatever the planner's link-position features say (DESIGN.md).
"""

from __future__ import annotations

import math

import jax
import numpy as np

from core.data.motion import Motion
from core.planner.features import CanonicalFrame
from core.skills.observation import LinkState
from core.skills.tracker import TrackTarget, reference_target


def plan_targets(q: np.ndarray) -> TrackTarget:
    """TrackTarget with a leading time axis (T, ...) float32 for a world-frame plan q (T, 35)
    (entry i asks for plan frame i from frame i - 1, `reference_target`)."""
    motion = Motion("plan", np.asarray(q, np.float64))
    f32 = lambda x: np.asarray(x, np.float32)  # noqa: E731
    links = LinkState(f32(motion.link_pos), f32(motion.link_rot), f32(motion.link_vel),
                      f32(motion.link_ang_vel))
    return reference_target(links, f32(motion.q), f32(motion.qd))


def frame_at(target: TrackTarget, index: int) -> TrackTarget:
    """Frame `index` of a time-major TrackTarget."""
    return jax.tree.map(lambda x: x[index], target)


def waypoint_request(history: np.ndarray, flag_xy: np.ndarray, speed_m_s: float,
                     max_frames: int, min_frames: int) -> tuple[np.ndarray, int]:
    """Where to inpaint a flag and how long to plan for it.

    history (k, 35) world q (its first frame defines the planner's canonical frame);
    flag_xy (2,) [m] world. The planner reaches its waypoint by 75% of the plan (the last 25%
    of the frames hold it), so the plan lasts distance / speed / 0.75 after the history; a
    flag farther than the longest plan allows is approached along the straight line and the
    next replan goes on from there. Returns (waypoint (2,) canonical [m], plan frames).
    """
    frame = CanonicalFrame.from_root(history[0, :3], history[0, 3:7])
    k = len(history)
    target = np.asarray(frame.xy_to_canonical(np.asarray(flag_xy, np.float64)))
    start = np.asarray(frame.xy_to_canonical(history[-1, :2]))
    reach = speed_m_s * 0.75 * (max_frames - k) / 30.0
    offset = target - start
    distance = float(np.linalg.norm(offset))
    if distance > reach:
        target = start + offset * (reach / distance)
        distance = reach
    frames = k + math.ceil(distance / speed_m_s / 0.75 * 30.0)
    return target.astype(np.float32), int(np.clip(frames, min_frames, max_frames))
