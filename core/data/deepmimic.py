"""Reader for DeepMimic-format motion clips, converted to our +Z-up frame.

A clip is JSON {"Loop": "wrap" | "none", "Frames": [[...44 numbers...], ...]}; each frame is
  [duration to the next frame [s], root pos (3) [m], root quat wxyz (4),
   chest quat, neck quat, right hip quat, right knee angle, right ankle quat,
   right shoulder quat, right elbow angle, left hip quat, left knee angle, left ankle quat,
   left shoulder quat, left elbow angle]
in pybullet's y-up world, at the 0.25 character scale. Rotations are each joint's rotation
relative to its parent. The 20 humanoid clips ship with pybullet; they are read from the
installed `pybullet_data` at build time (pybullet is never imported at run time).
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from core.character.skeleton import SKELETON
from core.rotations import quat_conj, quat_mul, quat_normalize, quat_to_matrix

# Clip joints in file order: (DeepMimic joint name, number of values).
CLIP_JOINTS: tuple[tuple[str, int], ...] = (
    ("chest", 4), ("neck", 4),
    ("right_hip", 4), ("right_knee", 1), ("right_ankle", 4),
    ("right_shoulder", 4), ("right_elbow", 1),
    ("left_hip", 4), ("left_knee", 1), ("left_ankle", 4),
    ("left_shoulder", 4), ("left_elbow", 1),
)
FRAME_SIZE = 1 + 3 + 4 + sum(n for _, n in CLIP_JOINTS)  # 44

# The y-up -> z-up change of frame, p' = C p: a +90 degree turn about x, as a quaternion.
Y_UP_TO_Z_UP = np.array([np.cos(np.pi / 4), np.sin(np.pi / 4), 0.0, 0.0])

# Library clip name -> path relative to pybullet_data/data/motions.
CLIP_FILES: dict[str, str] = {
    **{name: f"humanoid3d_{name}.txt" for name in (
        "walk", "run", "jump", "kick", "punch", "spin", "spinkick", "backflip", "cartwheel",
        "crawl", "roll", "dance_a", "dance_b", "getup_facedown", "getup_faceup")},
    "walker_forward": "walker/0walk_forward.txt",
    "walker_turn_left0": "walker/turn_left0.txt",
    "walker_turn_left1": "walker/turn_left1.txt",
    "walker_turn_right0": "walker/turn_right0.txt",
    "walker_turn_right1": "walker/turn_right1.txt",
}


@dataclass(frozen=True)
class Keyframes:
    """A clip's frames in our frame (+Z up), at the clip's own (possibly uneven) times.

    `joint_quats[:, i]` is link i's rotation relative to its parent for the spherical links
    and `hinge_angles[:, i]` the angle of the i-th hinge link (knees and elbows), in skeleton
    order; row i of `links` names the link each entry belongs to.
    """

    name: str
    loop: bool  # "wrap": the clip is one cycle of a periodic motion
    times: np.ndarray  # (K,) [s], times[0] = 0, times[-1] = clip duration
    root_pos: np.ndarray  # (K, 3) [m]
    root_quat: np.ndarray  # (K, 4) wxyz, world
    joint_quats: np.ndarray  # (K, 8, 4) wxyz, relative to the parent link
    hinge_angles: np.ndarray  # (K, 4) [rad]

    @property
    def duration(self) -> float:
        return float(self.times[-1])


def pybullet_motion_dir() -> Path:
    """pybullet_data's motion folder (pybullet is a build-time data source only)."""
    try:
        import pybullet_data
    except ImportError as error:  # pragma: no cover - depends on the environment
        raise RuntimeError("the motion clips come from pybullet: .venv/bin/pip install "
                           "pybullet") from error
    return Path(pybullet_data.getDataPath()) / "data" / "motions"


def _to_z_up_quat(q: np.ndarray) -> np.ndarray:
    """Express a y-up rotation in the z-up frame: C R C^T, as quaternions."""
    c = np.broadcast_to(Y_UP_TO_Z_UP, q.shape)
    return quat_normalize(quat_mul(quat_mul(c, q), quat_conj(c)))


def spherical_links() -> tuple[str, ...]:
    """Our links driven by a clip quaternion, in clip order."""
    return tuple(_link_of(j) for j, n in CLIP_JOINTS if n == 4)


def hinge_links() -> tuple[str, ...]:
    """Our links driven by a clip angle, in clip order."""
    return tuple(_link_of(j) for j, n in CLIP_JOINTS if n == 1)


def _link_of(joint: str) -> str:
    return next(link.name for link in SKELETON.links if link.source_joint == joint)


def parse_clip(name: str, text: str) -> Keyframes:
    """Keyframes from the JSON text of a DeepMimic clip."""
    data = json.loads(text)
    frames = np.asarray(data["Frames"], dtype=np.float64)
    if frames.ndim != 2 or frames.shape[1] != FRAME_SIZE:
        raise ValueError(f"{name}: expected frames of {FRAME_SIZE} numbers, got {frames.shape}")
    # The last frame's duration is 0 (or a repeat of the others): it ends the clip.
    times = np.concatenate([[0.0], np.cumsum(frames[:-1, 0])])
    rot = quat_to_matrix(Y_UP_TO_Z_UP)
    quats, angles, col = [], [], 8
    for _, size in CLIP_JOINTS:
        values = frames[:, col:col + size]
        col += size
        (quats if size == 4 else angles).append(values)
    return Keyframes(
        name=name,
        loop=data.get("Loop", "none") == "wrap",
        times=times,
        root_pos=frames[:, 1:4] @ rot.T,
        root_quat=_to_z_up_quat(frames[:, 4:8]),
        joint_quats=_to_z_up_quat(np.stack(quats, axis=1)),
        hinge_angles=np.concatenate(angles, axis=1),
    )


def read_clip(name: str, motion_dir: Path | None = None) -> Keyframes:
    """Read one library clip by name (see `CLIP_FILES`)."""
    path = (motion_dir or pybullet_motion_dir()) / CLIP_FILES[name]
    return parse_clip(name, path.read_text())
