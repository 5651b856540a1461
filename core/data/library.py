"""The motion library: every DeepMimic humanoid clip, retargeted, grounded and mirrored.

`python -m core.data.library` (or `make data`) builds it from the installed pybullet_data into
a cache directory (never the repo) and prints a content hash; `load_library()` reads the cache
and builds it first when missing, so training code needs no separate step. The cache keeps
the clips' keyframes in our frame, so loops extend to any length without pybullet.
"""

from __future__ import annotations

import argparse
import hashlib
import os
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from core.data.deepmimic import CLIP_FILES, Keyframes, pybullet_motion_dir, read_clip
from core.data.motion import Motion
from core.data.npz_cache import read_npz, write_npz
from core.data.retarget import FPS, keyframes_to_q

LIBRARY_VERSION = 2  # 2: loop seams blended over 0.25 s instead of a whole-cycle ramp
MIRROR_SUFFIX = "_mirror"
_KEYFRAME_ARRAYS = ("times", "root_pos", "root_quat", "joint_quats", "hinge_angles")


def default_cache_dir() -> Path:
    """Where derived data lives: $INSACTOR_CACHE_DIR, else ~/.cache/insactor."""
    return Path(os.environ.get("INSACTOR_CACHE_DIR", Path.home() / ".cache" / "insactor"))


@dataclass(frozen=True)
class MotionLibrary:
    """Base clips as keyframes plus the vertical offset that grounds each one."""

    keyframes: dict[str, Keyframes]
    ground_offsets: dict[str, float]  # [m] added to the root height of that clip

    @property
    def base_names(self) -> tuple[str, ...]:
        return tuple(self.keyframes)

    @property
    def names(self) -> tuple[str, ...]:
        """Every clip, the mirrored ones ("<name>_mirror") included."""
        return self.base_names + tuple(n + MIRROR_SUFFIX for n in self.base_names)

    def is_loop(self, name: str) -> bool:
        return self.keyframes[name.removesuffix(MIRROR_SUFFIX)].loop

    def motion(self, name: str, seconds: float | None = None) -> Motion:
        """Clip `name` at 30 fps; a looping clip is continued cycle after cycle up to
        `seconds`, a one-shot clip holds its last frame past its end."""
        base = name.removesuffix(MIRROR_SUFFIX)
        kf = self.keyframes[base]
        motion = Motion(base, keyframes_to_q(kf, seconds, FPS), kf.loop, FPS)
        motion = motion.raised(self.ground_offsets[base])
        return motion.mirrored(name) if name != base else motion

    @property
    def total_seconds(self) -> float:
        """Summed duration of all clips, mirrored ones included [s]."""
        return 2.0 * sum(kf.duration for kf in self.keyframes.values())

    def content_hash(self) -> str:
        """sha256 over every array and offset, in a fixed order (16 hex digits)."""
        digest = hashlib.sha256(f"motion-library-v{LIBRARY_VERSION}".encode())
        for name in sorted(self.keyframes):
            kf = self.keyframes[name]
            digest.update(f"{name}:{kf.loop}:{self.ground_offsets[name]:.9f}".encode())
            for field in _KEYFRAME_ARRAYS:
                digest.update(np.ascontiguousarray(getattr(kf, field), np.float64).tobytes())
        return digest.hexdigest()[:16]

    def save(self, path: Path) -> None:
        arrays = {f"{n}/{f}": getattr(kf, f) for n, kf in self.keyframes.items()
                  for f in _KEYFRAME_ARRAYS}
        meta = {"version": LIBRARY_VERSION, "hash": self.content_hash(),
                "clips": {n: {"loop": kf.loop, "ground_offset": self.ground_offsets[n]}
                          for n, kf in self.keyframes.items()}}
        write_npz(path, meta, arrays)

    @classmethod
    def load(cls, path: Path) -> MotionLibrary:
        meta, data = read_npz(path, LIBRARY_VERSION, "library")
        keyframes = {
            name: Keyframes(name=name, loop=info["loop"],
                            **{f: data[f"{name}/{f}"] for f in _KEYFRAME_ARRAYS})
            for name, info in meta["clips"].items()
        }
        offsets = {n: info["ground_offset"] for n, info in meta["clips"].items()}
        library = cls(keyframes, offsets)
        if library.content_hash() != meta["hash"]:
            raise ValueError(f"{path}: content hash mismatch, rebuild with --rebuild")
        return library


def build_library(motion_dir: Path | None = None) -> MotionLibrary:
    """Read and ground all 20 clips (deterministic: same inputs, same hash)."""
    motion_dir = motion_dir or pybullet_motion_dir()
    keyframes = {name: read_clip(name, motion_dir) for name in CLIP_FILES}
    offsets = {}
    for name, kf in keyframes.items():
        lowest = Motion(name, keyframes_to_q(kf), kf.loop).lowest_point.min()
        offsets[name] = -float(lowest)
    return MotionLibrary(keyframes, offsets)


def library_path(cache_dir: Path | None = None) -> Path:
    return (cache_dir or default_cache_dir()) / f"motion_library_v{LIBRARY_VERSION}.npz"


def load_library(cache_dir: Path | None = None, rebuild: bool = False) -> MotionLibrary:
    """The cached library, built (and cached) first if missing or if `rebuild`."""
    path = library_path(cache_dir)
    if path.exists() and not rebuild:
        return MotionLibrary.load(path)
    library = build_library()
    library.save(path)
    return library


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description="Build the motion library cache.")
    parser.add_argument("--cache-dir", type=Path, default=None)
    parser.add_argument("--rebuild", action="store_true", help="rebuild even if cached")
    args = parser.parse_args(argv)
    start = time.perf_counter()
    library = load_library(args.cache_dir, rebuild=args.rebuild)
    print(f"{len(library.names)} clips ({len(library.base_names)} + mirrored), "
          f"{library.total_seconds:.1f} s of motion, in {time.perf_counter() - start:.1f} s")
    print(f"path {library_path(args.cache_dir)}")
    print(f"hash {library.content_hash()}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
