"""The text-motion corpus: (motion, caption) pairs cut and composed from the motion library.

Deterministic from a seed: `build_corpus(library, CorpusConfig(seed=...))` always gives the
same pairs and the same content hash. `python -m core.data.corpus` builds it into the cache
directory and prints counts and the hash; `load_corpus()` reads the cache and builds it
first when missing (like `load_library`). See docs/data.md ("Text-motion corpus").

Each pair is one to three concept segments (`CONCEPTS`), composed as follows:
- every segment is cut from a library clip (mirrored or not, which swaps the side words of
  its caption): looping locomotion starts at a random phase and runs a random length,
  skills play whole (optionally twice), "stand" holds the last pose of a get-up clip;
- straight walking / running / crawling get their loop's heading drift removed (the walk
  clip curves 6.9 degrees per cycle, crawl 21) so "forward" means straight;
- consecutive segments overlap by `blend_frames` frames and are cross-faded in the root's
  heading frame: yaw rate and planar velocity (in the heading frame) are blended and then
  integrated, root height and hinge angles lerped, root tilt slerped. So the next segment
  is root-aligned to the previous one by construction (its heading frame continues where
  the previous one is) and the root velocity during a blend is a convex mix of the two:
  no position jump and no back-sliding;
- a free-phase segment starts at the phase whose pose best matches the previous segment's
  end (one of the best `phase_candidates`), and a free-length segment ending before a skill
  ends where its pose best matches the skill's first frames: short blends then look right;
- the pair is moved so it starts at the origin, facing +x if it starts upright (a lying
  start has no well-defined heading: it keeps the clip's own yaw; the get-up clips stand up
  facing within 26 degrees of +x and the crawl heads along +x).
There is no re-grounding of whole pairs: every clip is already grounded by the library and
a constant shift of a composition would only undo that for the other segments. Two local
exceptions: held poses ("stand") are lowered onto the floor (the get-up clips end with the
soles 2-3 cm up, which for seconds of standing would be a character floating in the air),
and blend frames whose lerped pose dips below the floor are raised (`_lift_blends`).
With `CorpusConfig.pin_feet` (`--pin-feet`) every finished pair then has its stance feet
pinned by leg IK (`core.data.foot_contact`); pelvis, upper body and captions are unchanged.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import math
import sys
import time
from collections import Counter
from dataclasses import asdict, dataclass
from itertools import pairwise, product
from pathlib import Path

import numpy as np

from core.data import captions
from core.data.foot_contact import pin_feet_many, planted_sliding
from core.data.library import MIRROR_SUFFIX, MotionLibrary, default_cache_dir, load_library
from core.data.motion import Motion
from core.data.npz_cache import read_npz, write_npz
from core.data.retarget import FPS, cycle_shift
from core.rotations import (
    heading_angle,
    quat_mul,
    quat_normalize,
    quat_rotate,
    quat_slerp,
    yaw_quat,
)

# Bumped whenever the recipe (CONCEPTS, captions, composing) changes, which the cache's
# config key does not see. 2: "stand" held for 1-6.5 s instead of 1-3 s, so that a plan of
# a whole 196-frame window of standing still is in the training distribution.
CORPUS_VERSION = 2
SPLITS = ("train", "test")
# How a concept's segment is cut from its clip.
MODES = (
    "seconds",  # loop from a random phase, for lo..hi seconds
    "cycles",  # loop from a random phase, for lo..hi cycles (turning clips: sets the angle)
    "clip",  # the whole clip from its start; a repeatable loop may play two cycles
    "hold",  # the clip's last frame, held still for lo..hi seconds
)


@dataclass(frozen=True)
class ConceptSpec:
    """One captioned concept and how its segments are cut from the library."""

    name: str  # key into captions.CONCEPT_PHRASES
    sources: tuple[tuple[str, str], ...]  # (base clip, the side it shows: "left"/"right"/"")
    mode: str  # one of MODES
    lo: float = 0.0  # shortest segment: [s] ("seconds", "hold") or [cycles] ("cycles")
    hi: float = 0.0  # longest segment, same unit
    position: str = "any"  # "any"; "first": only opens a composition; "alone": never composed
    straighten: bool = False  # remove the loop's heading drift (it should go straight)
    repeatable: bool = False  # "clip" loops that may play twice ("twice" in the caption)
    ccw_side: str = "left"  # the side value whose motion turns counterclockwise from above

    def __post_init__(self) -> None:
        if self.mode not in MODES or self.position not in ("any", "first", "alone"):
            raise ValueError(f"{self.name}: bad mode {self.mode!r} or position "
                             f"{self.position!r}")


# Sides and figures measured on the library (see docs/data.md): the kick and punch clips use
# the right leg / hand, the spin kick kicks with the right leg while spinning
# counterclockwise, the cartwheel travels to the left (+y), dance_a turns clockwise. Per
# cycle the turning clips turn: walker_turn_left0 +30, left1 +56, right1 -53, right0 -99 deg.
CONCEPTS: tuple[ConceptSpec, ...] = (
    ConceptSpec("walk", (("walk", ""), ("walker_forward", "")), "seconds", 1.2, 4.0,
                straighten=True),
    ConceptSpec("run", (("run", ""),), "seconds", 0.8, 3.0, straighten=True),
    ConceptSpec("stand", (("getup_facedown", ""), ("getup_faceup", "")), "hold", 1.0, 6.5),
    # 0.9-1.3 cycles of the gentler turning walks: 27 to 73 degrees.
    ConceptSpec("turn_gentle", (("walker_turn_left0", "left"), ("walker_turn_left1", "left"),
                                ("walker_turn_right1", "right")), "cycles", 0.9, 1.3),
    # 0.85-1.25 cycles of the -99 degree walk: 84 to 124 degrees.
    ConceptSpec("turn_sharp", (("walker_turn_right0", "right"),), "cycles", 0.85, 1.25),
    # 1.8-3 cycles of the 53-56 degree walks: a 95 to 167 degree curve over 2.2-3.7 s.
    ConceptSpec("arc", (("walker_turn_left1", "left"), ("walker_turn_right1", "right")),
                "cycles", 1.8, 3.0),
    # 3.2-4.5 cycles of the -99 degree walk: 317 to 446 degrees, radius about 0.5 m.
    ConceptSpec("circle", (("walker_turn_right0", "right"),), "cycles", 3.2, 4.5),
    ConceptSpec("jump", (("jump", ""),), "clip", repeatable=True),
    ConceptSpec("kick", (("kick", "right"),), "clip"),
    ConceptSpec("punch", (("punch", "right"),), "clip"),
    ConceptSpec("spin", (("spin", "left"),), "clip"),
    ConceptSpec("spinkick", (("spinkick", "right"),), "clip", repeatable=True,
                ccw_side="right"),
    ConceptSpec("backflip", (("backflip", ""),), "clip", repeatable=True),
    ConceptSpec("cartwheel", (("cartwheel", "left"),), "clip", repeatable=True),
    # Crawling starts and ends on all fours: a 9-frame blend to or from standing is no
    # transition, so crawl only appears alone.
    ConceptSpec("crawl", (("crawl", ""),), "seconds", 2.0, 5.5, position="alone",
                straighten=True),
    ConceptSpec("roll", (("roll", ""),), "clip", repeatable=True),
    # At least one 1.6 s cycle, so the full turn the captions mention is always there.
    ConceptSpec("dance_a", (("dance_a", "right"),), "seconds", 1.7, 4.0),
    ConceptSpec("dance_b", (("dance_b", ""),), "seconds", 1.5, 4.0),
    ConceptSpec("getup_facedown", (("getup_facedown", ""),), "clip", position="first"),
    ConceptSpec("getup_faceup", (("getup_faceup", ""),), "clip", position="first"),
)
CONCEPT_BY_NAME: dict[str, ConceptSpec] = {c.name: c for c in CONCEPTS}


@dataclass(frozen=True)
class CorpusConfig:
    """What to build; every field enters the content hash."""

    seed: int = 0  # all randomness comes from numpy Generators seeded with (seed, ...)
    max_frames: int = 196  # longest pair [frames at 30 fps]
    min_frames: int = 36  # shortest pair [frames]; single-concept pairs are cut at least this
    blend_frames: int = 9  # cross-fade overlap between consecutive segments [frames]
    singles_per_concept: int = 40  # single-concept pairs per concept
    pair_instances: int = 5  # pairs per two-concept composition (all feasible ones are used)
    triple_sequences: int = 400  # three-concept compositions, sampled from the feasible ones
    triple_instances: int = 4  # pairs per three-concept composition
    heldout_composition_fraction: float = 0.18  # of the distinct compositions, per arity
    single_test_every: int = 6  # every 6th single-concept pair is a test pair
    paraphrase_test_every: int = 8  # every 8th pair of a training composition is a test pair
    repeat_probability: float = 0.25  # a repeatable skill plays twice (if the length allows)
    phase_candidates: int = 3  # a matched start phase is drawn among this many best ones
    end_search_frames: int = 12  # a segment before a skill may end up to this much earlier
    lift_slope: float = 0.01  # [m / frame] how fast a blend's anti-penetration lift may vary
    # Every finished pair with its stance feet pinned (core.data.foot_contact): captured
    # stance feet slide, and so does a straightened walk's (the drift is undone about the
    # first frame, which moves a foot planted metres away by centimetres per stance).
    pin_feet: bool = False

    def key(self) -> str:
        """JSON of the fields; one added since version 2 enters only when set, so the
        corpora (and hashes) of earlier configs stay what they were."""
        fields = asdict(self)
        if not self.pin_feet:
            del fields["pin_feet"]
        return json.dumps(fields, sort_keys=True)


@dataclass(frozen=True, eq=False)
class CorpusPair:
    """One (motion, caption) pair."""

    q: np.ndarray  # (T, 35) float32 [m, rad]: root pos, root quat wxyz, 28 hinge angles
    caption: str
    concepts: tuple[str, ...]  # concept names in temporal order (1 to 3)
    sides: tuple[str, ...]  # per concept "left" / "right", or "" where it has no side
    clips: tuple[str, ...]  # per concept the library clip it was cut from
    repeats: tuple[int, ...]  # per concept how many times a "clip" skill plays (else 1)
    segment_starts: tuple[int, ...]  # per concept its first frame in q (blend included)
    pattern_id: int  # index into captions.PATTERNS[len(concepts)]
    paraphrase_ids: tuple[int, ...]  # per concept the index into its CONCEPT_PHRASES
    subject_id: int  # index into captions.SUBJECTS
    split: str  # "train" or "test"
    holdout: str  # test pairs: "composition" (a test-only one) or "paraphrase"; train: ""

    @property
    def composition(self) -> str:
        """The side-free concept sequence, e.g. "walk>turn_sharp": what the split holds out."""
        return ">".join(self.concepts)

    @property
    def num_frames(self) -> int:
        return len(self.q)

    def record(self) -> dict:
        """Everything but q, as JSON-ready values."""
        out = {k: v for k, v in self.__dict__.items() if k != "q"}
        return {k: list(v) if isinstance(v, tuple) else v for k, v in out.items()}


@dataclass(frozen=True, eq=False)
class Corpus:
    """All pairs, the config that built them and the library they came from."""

    pairs: tuple[CorpusPair, ...]
    config: CorpusConfig
    library_hash: str

    def __len__(self) -> int:
        return len(self.pairs)

    def split(self, name: str) -> tuple[CorpusPair, ...]:
        return tuple(p for p in self.pairs if p.split == name)

    def compositions(self, split: str) -> set[str]:
        """Distinct multi-concept compositions among the pairs of `split`."""
        return {p.composition for p in self.pairs if p.split == split and len(p.concepts) > 1}

    def content_hash(self) -> str:
        """sha256 over the config, the library hash, every q and every record (16 hex)."""
        digest = hashlib.sha256(f"text-motion-corpus-v{CORPUS_VERSION}".encode())
        digest.update(self.config.key().encode())
        digest.update(self.library_hash.encode())
        for pair in self.pairs:
            digest.update(np.ascontiguousarray(pair.q, np.float32).tobytes())
            digest.update(json.dumps(pair.record(), sort_keys=True).encode())
        return digest.hexdigest()[:16]

    def save(self, path: Path) -> None:
        """One npz: q of all pairs stacked (sum T, 35), offsets (P + 1,), JSON metadata."""
        lengths = [p.num_frames for p in self.pairs]
        meta = {"version": CORPUS_VERSION, "hash": self.content_hash(),
                "config": asdict(self.config), "library_hash": self.library_hash,
                "pairs": [p.record() for p in self.pairs]}
        write_npz(path, meta, {
            "q": np.concatenate([p.q for p in self.pairs]).astype(np.float32),
            "offsets": np.concatenate([[0], np.cumsum(lengths)]).astype(np.int64)})

    @classmethod
    def load(cls, path: Path) -> Corpus:
        meta, data = read_npz(path, CORPUS_VERSION, "corpus")
        q, offsets = data["q"], data["offsets"]
        pairs = tuple(
            CorpusPair(q=q[offsets[i]:offsets[i + 1]],
                       **{k: tuple(v) if isinstance(v, list) else v for k, v in rec.items()})
            for i, rec in enumerate(meta["pairs"]))
        corpus = cls(pairs, CorpusConfig(**meta["config"]), meta["library_hash"])
        if corpus.content_hash() != meta["hash"]:
            raise ValueError(f"{path}: content hash mismatch, rebuild with --rebuild")
        return corpus


# ----------------------------------------------------------------------------- composing


def _upright(quat: np.ndarray) -> bool:
    """Whether the root's up axis points more up than sideways (heading is well defined)."""
    return bool(quat_rotate(quat, np.array([0.0, 0.0, 1.0]))[2] > 0.5)


def _rotate_xy(xy: np.ndarray, angle: np.ndarray) -> np.ndarray:
    """Planar vectors (..., 2) turned by angle (...) [rad] about +z."""
    c, s = np.cos(angle), np.sin(angle)
    return np.stack([c * xy[..., 0] - s * xy[..., 1], s * xy[..., 0] + c * xy[..., 1]], -1)


def _smoothstep(x: np.ndarray) -> np.ndarray:
    return x * x * (3.0 - 2.0 * x)


def _local(q: np.ndarray) -> dict[str, np.ndarray]:
    """A segment q (L, 35) as heading-frame quantities that can be blended and integrated:
    yaw steps dh (L-1,) [rad], planar steps in the heading frame dp (L-1, 2) [m], root
    height z (L,), root tilt (the rotation with the heading removed) (L, 4), hinges (L, 28).
    Integrating dh and dp from q[0]'s heading and position gives q back exactly, whatever
    heading_angle does on non-upright frames (its value only has to be consistent)."""
    h = np.unwrap(heading_angle(q[:, 3:7]))
    return {
        "h0": h[0],
        "dh": np.diff(h),
        "dp": _rotate_xy(np.diff(q[:, :2], axis=0), -h[:-1]),
        "z": q[:, 2],
        "tilt": quat_mul(yaw_quat(-h), q[:, 3:7]),
        "hinge": q[:, 7:],
    }


def compose(segments: list[np.ndarray], blend_frames: int) -> tuple[np.ndarray, list[int]]:
    """Concatenate segments q (L_i, 35) with `blend_frames`-frame cross-fades; returns
    q (sum L_i - (n-1) * blend_frames, 35), starting at the origin (facing +x if the first
    frame is upright), and each segment's first frame in it.

    Blend weights follow a smoothstep over the overlap. Hinge angles of the next segment are
    first shifted by whole turns to the branch nearest the previous segment (the clips'
    angles are unwrapped in time, so the same pose can differ by 2 pi)."""
    F = blend_frames
    parts = [_local(q) for q in segments]
    w_frames = _smoothstep(np.arange(1, F + 1) / (F + 1))
    w_steps = 0.5 * (w_frames[:-1] + w_frames[1:])
    out = dict(parts[0])
    starts = [0]
    for nxt in parts[1:]:
        n = len(out["z"])
        starts.append(n - F)
        hinge = nxt["hinge"] + 2 * np.pi * np.round((out["hinge"][n - F] - nxt["hinge"][0])
                                                     / (2 * np.pi))
        for key, w in (("dh", w_steps), ("dp", w_steps), ("z", w_frames), ("hinge", w_frames)):
            a = out[key]
            b = hinge if key == "hinge" else nxt[key]
            k = len(w)
            wk = w.reshape((-1,) + (1,) * (a.ndim - 1))
            mixed = (1 - wk) * a[len(a) - k:] + wk * b[:k]
            out[key] = np.concatenate([a[:len(a) - k], mixed, b[k:]])
        tilt_a, tilt_b = out["tilt"], nxt["tilt"]
        mixed = quat_slerp(tilt_a[n - F:], tilt_b[:F], w_frames)
        out["tilt"] = np.concatenate([tilt_a[:n - F], mixed, tilt_b[F:]])
    h0 = 0.0 if _upright(segments[0][0, 3:7]) else out["h0"]
    h = h0 + np.concatenate([[0.0], np.cumsum(out["dh"])])
    xy = np.concatenate([np.zeros((1, 2)), np.cumsum(_rotate_xy(out["dp"], h[:-1]), axis=0)])
    quat = quat_normalize(quat_mul(yaw_quat(h), out["tilt"]))
    q = np.concatenate([xy, out["z"][:, None], quat, out["hinge"]], axis=1)
    return q, starts


# ----------------------------------------------------------------------------- cutting


@dataclass(frozen=True)
class _Clip:
    """A library clip ready for cutting."""

    q: np.ndarray  # (N, 35) from t = 0; loops continued past max_frames + one cycle
    period: float  # [frames] one cycle (the clip's duration at 30 fps)
    drift: float  # [rad / frame] heading change per frame of the loop continuation
    hold: np.ndarray  # (35,) the last frame, lowered so its lowest point touches the floor


def _clip_bank(library: MotionLibrary, max_frames: int) -> dict[str, _Clip]:
    bank = {}
    for name in library.names:
        base = name.removesuffix(MIRROR_SUFFIX)
        kf = library.keyframes[base]
        period = kf.duration * FPS
        seconds = (math.ceil(period) + max_frames + 2) / FPS if kf.loop else None
        motion = library.motion(name, seconds)
        drift = cycle_shift(kf)[0] / period if kf.loop else 0.0
        hold = motion.q[-1].copy()
        hold[2] -= Motion(name, hold[None]).lowest_point[0]
        bank[name] = _Clip(motion.q, period, -drift if name != base else drift, hold)
    return bank


def _straightened(q: np.ndarray, drift: float) -> np.ndarray:
    """q (L, 35) with the constant heading drift [rad/frame] undone about its first frame."""
    angle = -drift * np.arange(len(q))
    out = q.copy()
    out[:, :2] = q[0, :2] + _rotate_xy(q[:, :2] - q[0, :2], angle)
    out[:, 3:7] = quat_mul(yaw_quat(angle), q[:, 3:7])
    return out


def _pose_cost(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Pose mismatch (...) of q rows a, b (..., 35): squared wrapped hinge differences [rad^2]
    plus the root height difference weighted like 1 rad per 10 cm."""
    d = np.angle(np.exp(1j * (a[..., 7:] - b[..., 7:])))
    return (d * d).sum(-1) + 100.0 * (a[..., 2] - b[..., 2]) ** 2


@dataclass
class _Segment:
    """A segment being planned (mutable while the pair is assembled)."""

    spec: ConceptSpec
    clip: str
    side: str
    reps: int
    lo: int  # [frames]
    hi: int  # [frames]
    length: int = 0  # [frames]
    start: int = 0  # first frame in the clip's q

    @property
    def free_phase(self) -> bool:
        return self.spec.mode in ("seconds", "cycles")

    @property
    def fixed_start(self) -> bool:
        return self.spec.mode in ("clip", "hold")


def _frame_range(spec: ConceptSpec, clip: _Clip, reps: int) -> tuple[int, int]:
    """Shortest and longest segment [frames] of `spec` cut from `clip`."""
    if spec.mode in ("seconds", "hold"):
        return round(spec.lo * FPS), round(spec.hi * FPS)
    if spec.mode == "cycles":
        return round(spec.lo * clip.period) + 1, round(spec.hi * clip.period) + 1
    # Frames from t = 0 to the end of the last cycle, counted as the library counts them.
    n = min(math.floor(reps * clip.period + 1e-2) + 1, len(clip.q))
    return n, n


def _min_frames(spec: ConceptSpec, bank: dict[str, _Clip]) -> int:
    """The shortest segment of `spec` over its sources, played once [frames]."""
    return max(_frame_range(spec, bank[clip], 1)[0] for clip, _ in spec.sources)


def _blend_padding(spec: ConceptSpec, index: int, count: int, blend_frames: int) -> int:
    """Frames [frames] added to a variable-length segment per neighbour it blends with.

    Within a blend a segment counts about half, so each blend costs it half the overlap:
    padding by that keeps its effective length, and so a turn's angle, at the nominal
    range (without it a short sharp turn between two skills lost a third of its angle)."""
    if spec.mode not in ("seconds", "cycles", "hold"):
        return 0
    neighbours = (index > 0) + (index < count - 1)
    return neighbours * ((blend_frames + 1) // 2)


def _segment_q(seg: _Segment, bank: dict[str, _Clip]) -> np.ndarray:
    clip = bank[seg.clip]
    if seg.spec.mode == "hold":
        return np.repeat(clip.hold[None], seg.length, axis=0)
    q = clip.q[seg.start:seg.start + seg.length]
    return _straightened(q, clip.drift) if seg.spec.straighten else q


def _plan(concepts: list[ConceptSpec], bank: dict[str, _Clip], config: CorpusConfig,
          rng: np.random.Generator) -> list[_Segment]:
    """Clips, repetitions and lengths of the segments of one pair (total <= max_frames)."""
    budget = config.max_frames + (len(concepts) - 1) * config.blend_frames
    segments = []
    for k, spec in enumerate(concepts):
        base, side = spec.sources[rng.integers(len(spec.sources))]
        if rng.random() < 0.5:
            base, side = base + MIRROR_SUFFIX, {"left": "right", "right": "left"}.get(side, "")
        lo, hi = _frame_range(spec, bank[base], 1)
        pad = _blend_padding(spec, k, len(concepts), config.blend_frames)
        lo, hi = lo + pad, hi + pad
        if len(concepts) == 1 and lo < hi:
            lo = min(max(lo, config.min_frames), hi)
        segments.append(_Segment(spec, base, side, 1, lo, hi))
    for seg in segments:
        if seg.spec.repeatable and rng.random() < config.repeat_probability:
            lo2, _ = _frame_range(seg.spec, bank[seg.clip], 2)
            if sum(s.lo for s in segments) - seg.lo + lo2 <= budget:
                seg.reps, seg.lo, seg.hi = 2, lo2, lo2
    for seg in segments:
        seg.length = int(rng.integers(seg.lo, seg.hi + 1))
    excess = sum(s.length for s in segments) - budget
    if excess > 0:  # shorten the variable segments in proportion to their slack
        slack = sum(s.length - s.lo for s in segments)
        for seg in segments:
            seg.length -= math.ceil(excess * (seg.length - seg.lo) / slack)
    return segments


def _assemble(segments: list[_Segment], bank: dict[str, _Clip], config: CorpusConfig,
              rng: np.random.Generator) -> tuple[np.ndarray, list[int]]:
    """Pick phases (matched to the previous segment) and exact lengths (matched to the next
    skill), cut the segments and compose them."""
    F = config.blend_frames
    cut: list[np.ndarray] = []
    for i, seg in enumerate(segments):
        clip = bank[seg.clip]
        if seg.free_phase:
            phases = np.arange(int(clip.period))
            if cut:
                tail = cut[-1][-F:]
                costs = _pose_cost(clip.q[phases[:, None] + np.arange(F)], tail).sum(-1)
                best = np.argsort(costs, kind="stable")[:config.phase_candidates]
                seg.start = int(phases[best[rng.integers(len(best))]])
            else:
                seg.start = int(rng.integers(len(phases)))
        nxt = segments[i + 1] if i + 1 < len(segments) else None
        if nxt is not None and nxt.fixed_start and seg.free_phase:
            head = _segment_q(_Segment(nxt.spec, nxt.clip, nxt.side, nxt.reps, nxt.lo, nxt.hi,
                                       length=F), bank)
            lengths = np.arange(max(seg.lo, seg.length - config.end_search_frames),
                                seg.length + 1)
            ends = seg.start + lengths[:, None] - F + np.arange(F)
            costs = _pose_cost(clip.q[ends], head).sum(-1)
            seg.length = int(lengths[np.argmin(costs)])
        cut.append(_segment_q(seg, bank))
    return compose(cut, F)


def _lift_blends(qs: list[np.ndarray], starts: list[list[int]], blend_frames: int,
                 slope: float) -> list[np.ndarray]:
    """Each q (T, 35) raised where one of its blends (starting at starts[i][1:], the
    segments' first frames) pushes a collider below the floor.

    A cross-fade lerps joint angles and root height independently, so between poses of
    different heights a foot can dip up to 7 cm into the floor. Each blend frame's lowest
    point (by FK) gives the lift it needs; the lift applied is the smallest curve above
    those needs whose slope stays within `slope` [m / frame], so it fades in and out
    smoothly. It only ever raises: everything outside the blends is as the library has it.
    One FK call for all pairs' blend frames (FK's cost is mostly per call)."""
    frames = [np.array([t for s in seams[1:] for t in range(s, s + blend_frames)], dtype=int)
              for seams in starts]
    rows = np.concatenate([q[f] for q, f in zip(qs, frames, strict=True)])
    lowest = Motion("blends", rows.astype(np.float64)).lowest_point
    out, offset = [], 0
    for q, f in zip(qs, frames, strict=True):
        need = np.maximum(0.0, -lowest[offset:offset + len(f)])
        offset += len(f)
        if need.any():
            t = np.arange(len(q))
            lift = np.max(need[:, None] - slope * np.abs(t[None] - f[:, None]), axis=0)
            q = q.copy()
            q[:, 2] += np.maximum(lift, 0.0)
        out.append(q)
    return out


# ----------------------------------------------------------------------------- captions


def _caption(segments: list[_Segment], heldout: bool, rng: np.random.Generator
             ) -> tuple[str, int, tuple[int, ...], int]:
    """Caption, pattern id, phrase ids and subject id. Without `heldout` the caption uses
    only trained templates; with it at least one test-only template (pattern or phrase)."""
    n = len(segments)
    lists = [len(captions.PATTERNS[n])] + [len(captions.CONCEPT_PHRASES[s.spec.name])
                                           for s in segments]
    use_test = np.zeros(len(lists), bool)
    if heldout:
        use_test = rng.random(len(lists)) < 0.5
        if not use_test.any():
            use_test[rng.integers(len(lists))] = True
    ids = [int(rng.choice(captions.held_out(m) if t else captions.trained(m)))
           for m, t in zip(lists, use_test, strict=True)]
    phrases = []
    for seg, index in zip(segments, ids[1:], strict=True):
        suffix = captions.REPEAT_SUFFIXES[rng.integers(3)] if seg.reps > 1 else ""
        slots = captions.side_slots(seg.side, seg.spec.ccw_side)
        phrases.append(captions.verb_phrase(seg.spec.name, index, slots, suffix))
    subject = int(rng.integers(len(captions.SUBJECTS)))
    return captions.render(ids[0], subject, phrases), ids[0], tuple(ids[1:]), subject


# ----------------------------------------------------------------------------- the corpus


def feasible_compositions(bank: dict[str, _Clip], config: CorpusConfig, arity: int
                          ) -> list[tuple[str, ...]]:
    """Concept sequences that can be composed within max_frames, in CONCEPTS order: no
    concept twice in a row, "first" concepts only first, "alone" ones never."""
    budget = config.max_frames + (arity - 1) * config.blend_frames
    minimum = {c.name: _min_frames(c, bank) for c in CONCEPTS}
    out = []
    for seq in product([c for c in CONCEPTS if c.position != "alone"], repeat=arity):
        if any(c.position == "first" for c in seq[1:]):
            continue
        if any(a.name == b.name for a, b in pairwise(seq)):
            continue
        padding = sum(_blend_padding(c, k, arity, config.blend_frames)
                      for k, c in enumerate(seq))
        if sum(minimum[c.name] for c in seq) + padding <= budget:
            out.append(tuple(c.name for c in seq))
    return out


def heldout_compositions(compositions: list[tuple[str, ...]], fraction: float) -> set[str]:
    """The test-only compositions: the ceil(fraction * n) whose sha256 of the key (e.g.
    "walk>jump") is smallest. Fixed by the names alone, so it does not depend on the seed
    or on the order the compositions were listed in."""
    keys = {">".join(c) for c in compositions}
    ranked = sorted(keys, key=lambda k: hashlib.sha256(f"heldout:{k}".encode()).hexdigest())
    return set(ranked[:math.ceil(fraction * len(keys))])


def build_corpus(library: MotionLibrary, config: CorpusConfig | None = None) -> Corpus:
    """All pairs: `singles_per_concept` per concept, `pair_instances` per feasible
    two-concept composition, `triple_instances` per sampled three-concept one."""
    config = config or CorpusConfig()
    bank = _clip_bank(library, config.max_frames)
    motions: list[np.ndarray] = []
    records: list[dict] = []  # CorpusPair fields but q

    def make(names: tuple[str, ...], split: str, holdout: str, key: list[int]) -> None:
        rng = np.random.default_rng([config.seed, *key])
        segments = _plan([CONCEPT_BY_NAME[n] for n in names], bank, config, rng)
        q, starts = _assemble(segments, bank, config, rng)
        caption, pattern, phrase_ids, subject = _caption(segments, holdout == "paraphrase", rng)
        motions.append(q)
        records.append(dict(
            caption=caption, concepts=names, sides=tuple(s.side for s in segments),
            clips=tuple(s.clip for s in segments), repeats=tuple(s.reps for s in segments),
            segment_starts=tuple(starts), pattern_id=pattern, paraphrase_ids=phrase_ids,
            subject_id=subject, split=split, holdout=holdout))

    for c, spec in enumerate(CONCEPTS):
        for j in range(config.singles_per_concept):
            test = j % config.single_test_every == config.single_test_every - 1
            make((spec.name,), "test" if test else "train", "paraphrase" if test else "",
                 [1, c, j])
    doubles = feasible_compositions(bank, config, 2)
    triples = feasible_compositions(bank, config, 3)
    pick = np.random.default_rng([config.seed, 3]).choice(
        len(triples), size=min(config.triple_sequences, len(triples)), replace=False)
    triples = [triples[i] for i in sorted(pick)]
    counter = 0
    for arity, seqs, instances in ((2, doubles, config.pair_instances),
                                   (3, triples, config.triple_instances)):
        heldout = heldout_compositions(seqs, config.heldout_composition_fraction)
        for s, seq in enumerate(seqs):
            for j in range(instances):
                if ">".join(seq) in heldout:
                    make(seq, "test", "composition", [arity, s, j])
                    continue
                counter += 1
                test = counter % config.paraphrase_test_every == 0
                make(seq, "test" if test else "train", "paraphrase" if test else "",
                     [arity, s, j])
    lifted = _lift_blends(motions, [list(r["segment_starts"]) for r in records],
                          config.blend_frames, config.lift_slope)
    if config.pin_feet:
        lifted = pin_feet_many([Motion(f"pair_{i}", q.astype(np.float64))
                                for i, q in enumerate(lifted)])
    pairs = tuple(CorpusPair(q=q.astype(np.float32), **r)
                  for q, r in zip(lifted, records, strict=True))
    return Corpus(pairs, config, library.content_hash())


def corpus_path(cache_dir: Path | None = None, config: CorpusConfig | None = None) -> Path:
    """The cache file; its name carries a hash of the config, so configs do not collide."""
    key = hashlib.sha256((config or CorpusConfig()).key().encode()).hexdigest()[:8]
    return (cache_dir or default_cache_dir()) / f"corpus_v{CORPUS_VERSION}_{key}.npz"


def load_corpus(cache_dir: Path | None = None, rebuild: bool = False,
                config: CorpusConfig | None = None) -> Corpus:
    """The cached corpus, built (and cached) first if missing, if built from another
    library version, or if `rebuild`."""
    config = config or CorpusConfig()
    library = load_library(cache_dir)
    path = corpus_path(cache_dir, config)
    if path.exists() and not rebuild:
        corpus = Corpus.load(path)
        if corpus.library_hash == library.content_hash() and corpus.config == config:
            return corpus
    corpus = build_corpus(library, config)
    corpus.save(path)
    return corpus


def summary(corpus: Corpus) -> list[str]:
    """Counts as printable lines: pairs per split and arity, per concept, compositions."""
    lines = []
    by = Counter((p.split, len(p.concepts)) for p in corpus.pairs)
    lines.append(f"{len(corpus)} pairs: " + ", ".join(
        f"{split} {sum(by[split, n] for n in (1, 2, 3))} "
        f"({' / '.join(str(by[split, n]) for n in (1, 2, 3))} with 1 / 2 / 3 concepts)"
        for split in SPLITS))
    holdout = Counter(p.holdout for p in corpus.pairs if p.split == "test")
    lines.append(f"test pairs by reason: composition {holdout['composition']}, "
                 f"paraphrase {holdout['paraphrase']}")
    for arity in (2, 3):
        train = {p.composition for p in corpus.split("train") if len(p.concepts) == arity}
        test = {p.composition for p in corpus.split("test") if len(p.concepts) == arity}
        lines.append(f"{arity}-concept compositions: {len(train | test)} distinct, "
                     f"{len(test - train)} test-only "
                     f"({100 * len(test - train) / len(train | test):.1f}%)")
    frames = np.array([p.num_frames for p in corpus.pairs])
    lines.append(f"frames per pair: min {frames.min()}, mean {frames.mean():.1f}, "
                 f"max {frames.max()} ({frames.sum() / FPS / 3600:.2f} h in all)")
    walks = planted_sliding([p.q for p in corpus.pairs if p.concepts == ("walk",)])
    every = planted_sliding([p.q for p in corpus.pairs])
    lines.append("planted ankles slide (median over stance frames, right / left): walk alone "
                 f"{walks['right_foot_planted_m_s']:.3f} / {walks['left_foot_planted_m_s']:.3f}"
                 f" m/s, all pairs {every['right_foot_planted_m_s']:.3f} / "
                 f"{every['left_foot_planted_m_s']:.3f} m/s")
    lines.append("pairs per concept (alone / in a composition):")
    alone = Counter(p.concepts[0] for p in corpus.pairs if len(p.concepts) == 1)
    within = Counter(c for p in corpus.pairs if len(p.concepts) > 1 for c in set(p.concepts))
    lines.extend(f"  {c.name:15s} {alone[c.name]:4d} / {within[c.name]:4d}" for c in CONCEPTS)
    return lines


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description="Build the text-motion corpus cache.")
    parser.add_argument("--cache-dir", type=Path, default=None)
    parser.add_argument("--rebuild", action="store_true", help="rebuild even if cached")
    parser.add_argument("--seed", type=int, default=CorpusConfig.seed)
    parser.add_argument("--pin-feet", action="store_true",
                        help="pin every pair's stance feet (CorpusConfig.pin_feet)")
    args = parser.parse_args(argv)
    config = CorpusConfig(seed=args.seed, pin_feet=args.pin_feet)
    cached = corpus_path(args.cache_dir, config).exists() and not args.rebuild
    start = time.perf_counter()
    corpus = load_corpus(args.cache_dir, rebuild=args.rebuild, config=config)
    elapsed = time.perf_counter() - start
    print("\n".join(summary(corpus)))
    print(f"{'loaded (or rebuilt if stale)' if cached else 'built'} in {elapsed:.1f} s")
    print(f"path {corpus_path(args.cache_dir, config)}")
    print(f"hash {corpus.content_hash()}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
