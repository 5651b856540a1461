"""Keyframes -> our joint-angle vector q at a fixed frame rate (30 fps), loops included.

Rotations are interpolated by quaternion slerp, then each spherical joint's rotation is
decomposed into its three hinge angles in the order the skeleton gives (intrinsic Euler
angles, exact away from gimbal lock). Times past the end of a "wrap" clip continue the cycle:
cycle k is the first cycle moved by the clip's own root displacement and turn, k times over.
"""

from __future__ import annotations

import itertools

import numpy as np

from core.character.skeleton import SKELETON, Skeleton
from core.data.deepmimic import Keyframes, hinge_links, spherical_links
from core.rotations import (
    heading_angle,
    matrix_to_euler,
    quat_mul,
    quat_rotate,
    quat_slerp,
    quat_to_matrix,
    yaw_quat,
)

FPS = 30.0
# [s] on each side of a loop seam, the span over which the mismatch is blended away: the
# whole-cycle ramp used before bent the run's right knee by up to 0.28 rad more than the
# capture (its right sole then never reached the floor, 4.4 cm above it throughout).
SEAM_BLEND_SECONDS = 0.25


def _interpolate(kf: Keyframes, local_t: np.ndarray):
    """Root pos (T, 3), root quat (T, 4), joint quats (T, 8, 4), hinge angles (T, 4) at
    times within one cycle, `local_t` (T,) in [0, duration]."""
    i = np.clip(np.searchsorted(kf.times, local_t, side="right") - 1, 0, len(kf.times) - 2)
    span = kf.times[i + 1] - kf.times[i]
    alpha = np.clip((local_t - kf.times[i]) / np.where(span > 0, span, 1.0), 0.0, 1.0)

    def lerp(x):
        a = alpha.reshape((-1,) + (1,) * (x.ndim - 1))
        return (1 - a) * x[i] + a * x[i + 1]

    joint_alpha = np.broadcast_to(alpha[:, None], (len(alpha), kf.joint_quats.shape[1]))
    return (
        lerp(kf.root_pos),
        quat_slerp(kf.root_quat[i], kf.root_quat[i + 1], alpha),
        quat_slerp(kf.joint_quats[i], kf.joint_quats[i + 1], joint_alpha),
        lerp(kf.hinge_angles),
    )


def cycle_shift(kf: Keyframes) -> tuple[float, np.ndarray, np.ndarray]:
    """The planar motion one cycle makes: (turn [rad], start xy (3,), end xy (3,)) with z = 0."""
    turn = float(heading_angle(kf.root_quat[-1]) - heading_angle(kf.root_quat[0]))
    start = kf.root_pos[0] * [1, 1, 0]
    end = kf.root_pos[-1] * [1, 1, 0]
    return turn, start, end


def sample_root_and_joints(kf: Keyframes, times: np.ndarray):
    """Interpolated root and joint rotations at absolute times (T,) [s], loops continued,
    and the phase (T,) in [0, 1) of each time within its cycle.

    Past the end, a "wrap" clip repeats with its root moved each cycle by the planar
    transform taking the first frame's heading frame to the last frame's; other clips hold
    their last frame.
    """
    duration = kf.duration
    if kf.loop:
        cycle = np.floor(times / duration).astype(int)
        local_t = times - cycle * duration
    else:
        cycle = np.zeros(len(times), dtype=int)
        local_t = np.clip(times, 0.0, duration)
    root_pos, root_quat, joint_quats, hinges = _interpolate(kf, local_t)
    phase = local_t / duration
    turn, start, end = cycle_shift(kf)
    for k in sorted(set(cycle.tolist()) - {0}):
        rows = cycle == k
        pos, quat = root_pos[rows], root_quat[rows]
        for _ in range(k):  # apply the cycle transform k times (k is small)
            spin = np.broadcast_to(yaw_quat(np.array(turn)), quat.shape)
            pos = quat_rotate(spin, pos - start) + end
            quat = quat_mul(spin, quat)
        root_pos[rows], root_quat[rows] = pos, quat
    return (root_pos, root_quat, joint_quats, hinges), phase


def pose_to_q(root_pos: np.ndarray, root_quat: np.ndarray, joint_quats: np.ndarray,
              hinges: np.ndarray, skeleton: Skeleton = SKELETON) -> np.ndarray:
    """q (T, 35) from poses in our frame: root (T, 3), (T, 4), joint rotations (T, 8, 4) and
    hinge angles (T, 4) in clip order. Each spherical rotation becomes its link's three hinge
    angles; hinge angles are unwrapped in time (the outer Euler angles live in (-pi, pi])."""
    q = np.zeros((len(root_pos), skeleton.q_size))
    q[:, 0:3], q[:, 3:7] = root_pos, root_quat
    for k, name in enumerate(spherical_links()):
        index = skeleton.index(name)
        angles = matrix_to_euler(quat_to_matrix(joint_quats[:, k]), skeleton.links[index].axes)
        q[:, skeleton.q_slices[index]] = angles
    for k, name in enumerate(hinge_links()):
        q[:, skeleton.q_slices[skeleton.index(name)].start] = hinges[:, k]
    q[:, 7:] = np.unwrap(q[:, 7:], axis=0)
    return q


def seam_mismatch(kf: Keyframes) -> np.ndarray:
    """Hinge angles (28,) [rad] at the start of a cycle minus those at its end, wrapped."""
    ends = [0, -1]
    q = pose_to_q(kf.root_pos[ends], kf.root_quat[ends], kf.joint_quats[ends],
                  kf.hinge_angles[ends])
    return np.angle(np.exp(1j * (q[0, 7:] - q[1, 7:])))


def seam_blend(phase: np.ndarray, duration: float,
               blend_seconds: float = SEAM_BLEND_SECONDS) -> np.ndarray:
    """(T,) share of the seam mismatch added to a looping clip's hinge angles at `phase`
    (T,) in [0, 1]: -1/2 at a cycle's start, easing (smoothstep) to 0 within `blend_seconds`,
    0 through the middle of the cycle, easing to +1/2 at its end. The last frame plus half the
    mismatch meets the first frame minus half of it, so angles are continuous across seams,
    and no frame is moved by more than half the mismatch."""
    width = min(blend_seconds / duration, 0.5)
    ease = lambda x: x * x * (3.0 - 2.0 * x)  # noqa: E731
    after_start = ease(np.clip(phase / width, 0.0, 1.0))
    before_end = ease(np.clip((phase - (1.0 - width)) / width, 0.0, 1.0))
    return 0.5 * (before_end - (1.0 - after_start))


def keyframes_to_q(kf: Keyframes, seconds: float | None = None, fps: float = FPS) -> np.ndarray:
    """q (T, 35) sampled at exactly `fps` from t = 0 for `seconds` (default: the clip).

    The clips' loops do not close exactly (joint angles differ by up to 0.92 rad between a
    cycle's last and first frame), so a looping clip's hinge angles are blended across each
    seam (`seam_blend`): continuous there, and the source pose elsewhere in the cycle.
    """
    seconds = kf.duration if seconds is None else seconds
    # A clip's duration is a float sum of frame times; allow 1/3 ms of rounding at the end.
    times = np.arange(int(np.floor(seconds * fps + 1e-2)) + 1) / fps
    pose, phase = sample_root_and_joints(kf, times)
    q = pose_to_q(*pose)
    if kf.loop:
        q[:, 7:] += seam_blend(phase, kf.duration)[:, None] * seam_mismatch(kf)
    return q


def middle_angle_extent(clips: list[Keyframes]) -> dict[str, dict[str, float]]:
    """Per spherical link and Euler order, the largest |middle angle| [rad] over the clips.

    The chosen order for each joint (skeleton.py) is the one keeping this smallest, i.e.
    furthest from gimbal lock at pi / 2, with left and right sharing an order.
    """
    out: dict[str, dict[str, float]] = {}
    for k, name in enumerate(spherical_links()):
        matrices = np.concatenate([quat_to_matrix(c.joint_quats[:, k]) for c in clips])
        out[name] = {
            "".join(order): float(np.abs(matrix_to_euler(matrices, "".join(order))[:, 1]).max())
            for order in itertools.permutations("XYZ")
        }
    return out
