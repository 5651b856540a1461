"""Kinematic plans as tracker targets, and the pieces of a plan an actor needs.

A plan's q (T, 35) is turned into per-frame link states by forward kinematics with
finite-difference velocities (`core.data.motion.Motion`), so targets always have valid bone
lengths whatever the planner's link-position features say (DESIGN.md).
"""

from __future__ import annotations

import math

import jax
import numpy as np
from scipy.ndimage import gaussian_filter1d

from core.data.motion import Motion
from core.easing import eased_clock, smoothstep
from core.planner.features import CanonicalFrame
from core.rotations import quat_conj, quat_mul, quat_slerp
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
                     max_frames: int, min_frames: int, ease_frames: int = 0
                     ) -> tuple[np.ndarray, int]:
    """Where to inpaint a flag and how long to plan for it.

    history (k, 35) world q (its first frame defines the planner's canonical frame);
    flag_xy (2,) [m] world. The planner reaches its waypoint by 75% of the plan (the last 25%
    of the frames hold it), so the plan lasts (distance / speed + the ease) / 0.75 after the
    history: a path easing in and out over ease_frames each (`Planner.plan(path_ease=)`)
    loses half of each ramp against the cruise. A flag farther than the longest plan allows
    is approached along the straight line and the next replan goes on from there. Returns
    (waypoint (2,) canonical [m], plan frames).
    """
    frame = CanonicalFrame.from_root(history[0, :3], history[0, 3:7])
    k = len(history)
    target = np.asarray(frame.xy_to_canonical(np.asarray(flag_xy, np.float64)))
    start = np.asarray(frame.xy_to_canonical(history[-1, :2]))
    reach = speed_m_s * max(0.75 * (max_frames - k) - ease_frames, 1.0) / 30.0
    offset = target - start
    distance = float(np.linalg.norm(offset))
    if distance > reach:
        target = start + offset * (reach / distance)
        distance = reach
    frames = k + math.ceil((distance / speed_m_s * 30.0 + ease_frames) / 0.75)
    return target.astype(np.float32), int(np.clip(frames, min_frames, max_frames))


def blend_seam(q: np.ndarray, history_frames: int, frames: int) -> np.ndarray:
    """The plan q (T, 35) world with its first `frames` new frames eased out of the history.

    The planner restores the history frames exactly but its first new frame need not
    continue them: after a standing history (a reset) the first planned step turns the
    pelvis by 0.42 rad and moves the hinges by 0.17 rad on average, 20x and 9x a later
    step, and after a simulated history by 0.91 and 0.25 rad (medians over 476 plans of
    the waypoint task, docs/tracker.md, session 15); a tracker is asked to cover that in
    1/30 s. Here the seam's offset is carried into the new frames and faded out with a
    smoothstep over `frames` (offset inertialization, as game animation blends clips):
    hinges and pelvis height by the gap between the history's last frame and the new
    frames extrapolated back to it, the pelvis rotation by the turn from the first new
    frame to the history's last. The pelvis x, y, inpainted along the waypoint path, and
    the history frames are untouched; frames <= 0 returns q.
    """
    k, total = history_frames, len(q)
    if frames <= 0 or total - k < 2:
        return q
    out = np.array(q, np.float64)
    j = np.arange(1, min(frames, total - k) + 1)
    rows = k - 1 + j
    weight = 1.0 - smoothstep(j / frames)  # 1 at the seam, 0 after `frames`
    back = 2.0 * out[k] - out[k + 1]  # the new frames extrapolated to the history's last
    gap = out[k - 1] - back
    out[rows, 7:] += weight[:, None] * gap[7:]
    out[rows, 2] += weight * gap[2]
    turn = quat_mul(out[k - 1, 3:7], quat_conj(out[k, 3:7]))
    identity = np.array([1.0, 0.0, 0.0, 0.0])
    partial = quat_slerp(np.broadcast_to(identity, (len(j), 4)),
                         np.broadcast_to(turn, (len(j), 4)), weight)
    out[rows, 3:7] = quat_mul(partial, out[rows, 3:7])
    return out.astype(q.dtype)


def smooth_plan(q: np.ndarray, history_frames: int, sigma_frames: float) -> np.ndarray:
    """The plan q (T, 35) world with its new frames low-passed in time.

    The planner's frames jitter: the mean second difference per frame of the first plans'
    hinges and pelvis is about 2x and 3x the captured walk's (`bench.tracker_plans`,
    docs/tracker.md, session 18), and the tracker's targets take velocities by finite
    differences, which amplify that jitter. Here every
    coordinate of the frames from the history's last on is filtered by a Gaussian of
    `sigma_frames` (the pelvis rotation sign-aligned frame to frame, then renormalised);
    the filter moves that first frame, so its offset from the history's last is carried
    into the new frames and faded out by a smoothstep over 3 sigma, as `blend_seam` does.
    The history frames are untouched; sigma_frames <= 0 returns q.
    """
    k = history_frames
    if sigma_frames <= 0 or len(q) - k < 1:
        return q
    span = np.array(q[k - 1:], np.float64)
    quat = span[:, 3:7]
    flips = np.cumprod(np.where(np.sum(quat[1:] * quat[:-1], axis=-1) < 0.0, -1.0, 1.0))
    quat[1:] *= flips[:, None]
    smoothed = gaussian_filter1d(span, sigma_frames, axis=0, mode="nearest")
    fade = 1.0 - smoothstep(np.arange(len(span)) / (3.0 * sigma_frames))
    smoothed += fade[:, None] * (span[0] - smoothed[0])
    smoothed[:, 3:7] /= np.linalg.norm(smoothed[:, 3:7], axis=-1, keepdims=True)
    return np.concatenate([q[:k], smoothed[1:]]).astype(q.dtype)


def history_pace(history: np.ndarray) -> float:
    """[m/s] the pelvis's mean ground speed over history (k, 35) world, first frame to last
    (over a whole history, not its last step: the pelvis sways within a stride); 0 for a
    one-frame history (a reset: the character stands at rest)."""
    if len(history) < 2:
        return 0.0
    return float(np.linalg.norm(history[-1, :2] - history[0, :2]) * 30.0 / (len(history) - 1))


def ramp_clock(q: np.ndarray, history_frames: int, frames: int, start_pace_m_s: float
               ) -> np.ndarray:
    """The plan q (T, 35) world with its new frames re-timed to start at the history's pace.

    A plan from standing walks off at full pace from its first frame, and every tracker,
    started at rest under a reference already walking, falls about 1.2 s in, on the clips as
    on the plans (docs/tracker.md, session 17). Here the plan's clock starts at rate r0 (the
    history's pace over the plan's own over its first `frames` new frames, at most 1) at the
    seam (`retime_from`). frames <= 0, or a plan that does not move, returns q.
    """
    k, new = history_frames, len(q) - history_frames
    if frames <= 0 or new < 2:
        return q
    span = q[k - 1: k + min(frames, new)]
    plan_pace = np.linalg.norm(np.diff(span[:, :2], axis=0), axis=-1).mean() * 30.0
    if plan_pace < 1e-3:
        return q
    return retime_from(q, k, frames, min(start_pace_m_s / plan_pace, 1.0))


def retime_from(q: np.ndarray, history_frames: int, frames: int, start_rate: float
                ) -> np.ndarray:
    """The motion q (T, 35) world with its frames after the first `history_frames` re-timed:
    the clock runs at `start_rate` (0..1) at the last history frame and speeds up to 1 with
    a smoothstep over `frames` steps (`core.easing.eased_clock`), the same motion slowed at
    its start, so the body accelerates with it. Frames are interpolated (root and hinges
    linearly, the pelvis rotation by slerp); the motion gets longer by up to frames / 2;
    the history frames are untouched. frames <= 0 returns q.
    """
    k, total = history_frames, len(q)
    new = total - k
    if frames <= 0 or new < 1:
        return q
    # The rate is at least start_rate and 1 after the ramp, so new + frames steps always
    # reach the motion's end; plan frame k - 1 is clock 0.
    _, eased = eased_clock(frames, new + frames)
    clock = start_rate * np.arange(len(eased)) + (1.0 - start_rate) * eased
    steps = int(np.searchsorted(clock[1:], new)) + 1  # the first step at or past the end
    at = np.minimum(clock[1: steps + 1], new) + (k - 1)  # fractional plan frames
    low = np.minimum(np.floor(at).astype(int), total - 2)
    frac = at - low
    out = (1.0 - frac[:, None]) * q[low] + frac[:, None] * q[low + 1]
    out[:, 3:7] = quat_slerp(q[low, 3:7], q[low + 1, 3:7], frac)
    return np.concatenate([q[:k], out]).astype(q.dtype)
