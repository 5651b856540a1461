"""Checks of the retargeted clips: ground contact and loop seams, reported per clip.

- Contact: after grounding, the lowest collider point over a clip is at z = 0. A foot is
  *planted* on frames where its origin moves slower than 0.2 m/s for at least 3 frames in a
  row (0.1 s); there its sole should touch the floor. A clip whose planted soles hover more
  than 2 cm above it (median over planted frames: a slow foot can be a raised one) "floats";
  one whose soles go 2 cm below "sinks" (impossible after grounding, reported for
  completeness). Floating happens when another frame of the clip dips lower than the
  planted soles, e.g. a landing that sinks into the floor in the original capture.
- Seams: a looping clip continued for three cycles should show no jump where cycles meet;
  the largest link speed at a seam is compared with the largest inside one cycle.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

from core.character.kinematics import collider_z_extent
from core.character.skeleton import SKELETON
from core.data.library import MotionLibrary
from core.data.motion import Motion

PLANTED_SPEED = 0.2  # [m/s] a foot origin slower than this may be planted
PLANTED_FRAMES = 3  # ...if it stays that slow this many frames in a row
CONTACT_TOLERANCE = 0.02  # [m] allowed hover / sink of a planted sole
FEET = ("right_foot", "left_foot")
SEAM_CYCLES = 3


@dataclass(frozen=True)
class ClipReport:
    name: str
    duration_s: float
    frames: int
    loop: bool
    planted_frames: int  # foot-frames with a planted foot (both feet counted)
    sole_clearance_median_m: float  # planted soles' median height [m] (NaN if never planted)
    sole_clearance_min_m: float
    floats: bool
    sinks: bool
    seam_speed_ratio: float | None  # max link speed at seams / max inside a cycle (loops)


def _runs_at_least(flags: np.ndarray, length: int) -> np.ndarray:
    """Mask (T,) of the True entries of `flags` that belong to a run of >= length."""
    out = np.zeros_like(flags)
    start = None
    for i, flag in enumerate([*flags.tolist(), False]):
        if flag and start is None:
            start = i
        elif not flag and start is not None:
            if i - start >= length:
                out[start:i] = True
            start = None
    return out


def planted_sole_clearance(motion: Motion) -> np.ndarray:
    """Sole heights (n,) [m] of the feet on the frames where they are planted."""
    low, _ = collider_z_extent(motion.link_pos, motion.link_rot)
    heights = []
    for foot in FEET:
        i = SKELETON.index(foot)
        slow = np.linalg.norm(motion.link_vel[:, i], axis=-1) < PLANTED_SPEED
        heights.append(low[_runs_at_least(slow, PLANTED_FRAMES), i])
    return np.concatenate(heights)


def seam_speed_ratio(library: MotionLibrary, name: str) -> float:
    """Largest link speed on frames next to a cycle boundary over the largest in one cycle."""
    one = library.motion(name)
    period = library.keyframes[name.removesuffix("_mirror")].duration
    many = library.motion(name, SEAM_CYCLES * period)
    cycle = np.floor(np.arange(many.num_frames) / many.fps / period + 1e-9)
    seams = np.flatnonzero(np.diff(cycle) > 0)
    seam_frames = np.unique(np.concatenate([seams, seams + 1]))
    seam_frames = seam_frames[seam_frames < many.num_frames]
    speed = np.linalg.norm(many.link_vel, axis=-1)
    own = np.linalg.norm(one.link_vel, axis=-1).max()
    return float(speed[seam_frames].max() / own)


def clip_report(library: MotionLibrary, name: str) -> ClipReport:
    motion = library.motion(name)
    clearance = planted_sole_clearance(motion)
    loop = library.is_loop(name)
    return ClipReport(
        name=name,
        duration_s=motion.duration,
        frames=motion.num_frames,
        loop=loop,
        planted_frames=len(clearance),
        sole_clearance_median_m=float(np.median(clearance)) if len(clearance) else float("nan"),
        sole_clearance_min_m=float(clearance.min()) if len(clearance) else float("nan"),
        floats=bool(len(clearance) and np.median(clearance) > CONTACT_TOLERANCE),
        sinks=bool(len(clearance) and clearance.min() < -CONTACT_TOLERANCE),
        seam_speed_ratio=seam_speed_ratio(library, name) if loop else None,
    )


def library_report(library: MotionLibrary) -> list[dict]:
    """One `ClipReport` (as a dict) per base clip."""
    return [asdict(clip_report(library, name)) for name in library.base_names]
