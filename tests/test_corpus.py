"""The text-motion corpus: determinism, size, split rules, caption/motion agreement, seams."""

from __future__ import annotations

import re
from dataclasses import replace

import numpy as np
import pytest

from core.character.skeleton import SKELETON
from core.data import captions
from core.data.corpus import (
    CONCEPTS,
    Corpus,
    CorpusConfig,
    CorpusPair,
    build_corpus,
    load_corpus,
)
from core.data.foot_contact import planted_sliding
from core.data.library import MotionLibrary
from core.data.motion import Motion
from core.rotations import heading_angle

SMALL = CorpusConfig(seed=1, singles_per_concept=2, pair_instances=1, triple_sequences=10,
                     triple_instances=1)
TURNING = ("turn_gentle", "turn_sharp", "arc", "circle")


@pytest.fixture(scope="module")
def corpus(library: MotionLibrary) -> Corpus:
    return build_corpus(library)


def singles(corpus: Corpus, concept: str) -> list[CorpusPair]:
    return [p for p in corpus.pairs if p.concepts == (concept,)]


def segment_q(pair: CorpusPair, k: int) -> np.ndarray:
    """Frames (L, 35) of the pair's k-th segment, from the middle of the blend into it to the
    middle of the blend out of it (within a blend both segments count half)."""
    half = CorpusConfig().blend_frames // 2
    starts = (*pair.segment_starts, pair.num_frames - 1 - half)
    first = starts[k] + (half if k > 0 else 0)
    return pair.q[first:starts[k + 1] + half + 1].astype(np.float64)


def heading_change(q: np.ndarray) -> float:
    """Net yaw change [deg] over q (T, 35) (upright motions: heading is well defined)."""
    h = np.unwrap(heading_angle(q[:, 3:7]))
    return float(np.degrees(h[-1] - h[0]))


def test_deterministic(library: MotionLibrary, corpus: Corpus) -> None:
    assert build_corpus(library).content_hash() == corpus.content_hash()
    assert build_corpus(library, SMALL).content_hash() != corpus.content_hash()
    # The hash docs/data.md gives for the default corpus on this library: options added
    # since (pin_feet) leave the default's corpus as it was.
    assert library.content_hash() == "7314ac99af3233ca"
    assert corpus.content_hash() == "6521f6f6ae699271"


def test_pinned_feet_corpus_keeps_pairs_and_plants_feet(library: MotionLibrary) -> None:
    """--pin-feet: the same pairs, captions and root paths; only the legs change, and the
    walking and turning pairs' stance ankles, which slide in the plain corpus, stay put."""
    few = replace(SMALL, pair_instances=0, triple_sequences=6)  # singles mostly: pinning costs
    plain = build_corpus(library, few)
    pinned = build_corpus(library, replace(few, pin_feet=True))
    assert pinned.content_hash() != plain.content_hash()
    assert [p.record() for p in pinned.pairs] == [p.record() for p in plain.pairs]
    for a, b in zip(plain.pairs, pinned.pairs, strict=True):
        np.testing.assert_allclose(b.q[:, :21], a.q[:, :21], atol=1e-6)  # root, upper body
    walking = [i for i, p in enumerate(plain.pairs) if set(p.concepts) & {"walk", *TURNING}]
    assert len(walking) >= 8
    before = planted_sliding([plain.pairs[i].q for i in walking])
    after = planted_sliding([pinned.pairs[i].q for i in walking])
    for foot in ("right_foot_planted_m_s", "left_foot_planted_m_s"):
        assert after[foot] < 0.01 and before[foot] > 3 * after[foot], (before, after)


def test_size_and_lengths(corpus: Corpus) -> None:
    config = corpus.config
    assert len(corpus) >= 2000
    for pair in corpus.pairs:
        assert pair.q.dtype == np.float32 and pair.q.shape[1] == 35
        assert config.min_frames <= pair.num_frames <= config.max_frames
        assert np.isfinite(pair.q).all()
        assert np.allclose(np.linalg.norm(pair.q[:, 3:7], axis=1), 1.0, atol=1e-5)
        assert np.allclose(pair.q[0, :2], 0.0, atol=1e-6)  # every pair starts at the origin


def test_every_concept_present(corpus: Corpus) -> None:
    for spec in CONCEPTS:
        for split in ("train", "test"):
            assert any(spec.name in p.concepts for p in corpus.split(split)), (spec.name, split)
        if spec.position != "alone":
            assert any(len(p.concepts) > 1 and spec.name in p.concepts for p in corpus.pairs)


def test_heldout_compositions(corpus: Corpus) -> None:
    for arity in (2, 3):
        train = {p.composition for p in corpus.split("train") if len(p.concepts) == arity}
        every = {p.composition for p in corpus.pairs if len(p.concepts) == arity}
        test_only = every - train
        assert len(test_only) >= 0.15 * len(every)
        for pair in corpus.pairs:
            if pair.composition in test_only:
                assert pair.split == "test" and pair.holdout == "composition"


def template_ids(pair: CorpusPair) -> list[tuple[int, int]]:
    """(list length, index) of every template the caption used: pattern, then phrases."""
    lists = [len(captions.PATTERNS[len(pair.concepts)])]
    lists += [len(captions.CONCEPT_PHRASES[c]) for c in pair.concepts]
    return list(zip(lists, (pair.pattern_id, *pair.paraphrase_ids), strict=True))


def test_heldout_paraphrases(corpus: Corpus) -> None:
    for pair in corpus.pairs:
        used = template_ids(pair)
        if pair.holdout == "paraphrase":
            assert any(i in captions.held_out(n) for n, i in used), pair.caption
        else:  # training pairs and test-only compositions use trained wording only
            assert all(i in captions.trained(n) for n, i in used), pair.caption
    train_captions = {p.caption for p in corpus.split("train")}
    assert not any(p.caption in train_captions for p in corpus.split("test"))
    assert any(p.holdout == "paraphrase" and len(p.concepts) == 1 for p in corpus.pairs)


def test_templates() -> None:
    for lists in (captions.CONCEPT_PHRASES.values(), captions.PATTERNS.values()):
        for entries in lists:
            assert len(entries) >= 5 and len(set(entries)) == len(entries)
            assert len(captions.trained(len(entries))) >= 4
            assert set(captions.trained(len(entries))).isdisjoint(
                captions.held_out(len(entries)))
    assert set(captions.CONCEPT_PHRASES) == {c.name for c in CONCEPTS}
    verbs = {v for ps in captions.CONCEPT_PHRASES.values() for p in ps
             for v in re.findall(r"<([a-z]+)>", p)}
    assert verbs == set(captions.VERB_FORMS)
    sided = {c.name for c in CONCEPTS if any(side for _, side in c.sources)}
    for name, phrases in captions.CONCEPT_PHRASES.items():
        if name not in sided:
            assert not any("{" in p for p in phrases), name


def test_captions_are_clean_and_name_the_side(corpus: Corpus) -> None:
    for pair in corpus.pairs:
        assert not re.search(r"[<>{}]", pair.caption) and pair.caption[0].isupper()
        assert pair.caption.endswith(".")
        if len(pair.concepts) == 1:
            other = {"left": "right", "right": "left"}.get(pair.sides[0])
            if other:  # the one side word a single-concept caption may use is its own
                assert not re.search(rf"\b{other}\b", pair.caption), pair.caption
                rot = captions.side_slots(pair.sides[0], "left")["rot"]
                if pair.concepts[0] in TURNING and "clockwise" in pair.caption:
                    assert rot in pair.caption, pair.caption


def link_travel(q: np.ndarray, link: str) -> float:
    """Path length [m] of a link's origin relative to the pelvis."""
    pos = Motion("pair", q.astype(np.float64)).link_pos
    rel = pos[:, SKELETON.index(link)] - pos[:, 0]
    return float(np.linalg.norm(np.diff(rel, axis=0), axis=1).sum())


@pytest.mark.parametrize(("concept", "limb"), [("kick", "foot"), ("spinkick", "foot"),
                                               ("punch", "forearm")])
def test_mirrored_motion_matches_side(corpus: Corpus, concept: str, limb: str) -> None:
    """A "kicks with the left leg" pair's left foot moves more than its right (and so on)."""
    sides = set()
    for pair in singles(corpus, concept):
        side, other = pair.sides[0], {"left": "right", "right": "left"}[pair.sides[0]]
        assert link_travel(pair.q, f"{side}_{limb}") > link_travel(pair.q, f"{other}_{limb}")
        sides.add(side)
    assert sides == {"left", "right"}  # mirrored variants are there


def test_cartwheel_and_spin_direction(corpus: Corpus) -> None:
    for pair in singles(corpus, "cartwheel"):  # sideways travel, the start facing +x
        assert np.sign(pair.q[-1, 1]) == (1 if pair.sides[0] == "left" else -1)
    for pair in singles(corpus, "spin") + singles(corpus, "spinkick") + singles(corpus,
                                                                               "dance_a"):
        ccw = pair.sides[0] == CONCEPTS[[c.name for c in CONCEPTS].index(pair.concepts[0])
                                        ].ccw_side
        assert np.sign(heading_change(pair.q.astype(np.float64))) == (1 if ccw else -1)


def test_turns(corpus: Corpus) -> None:
    """Left turns turn counterclockwise (positive yaw) in every pair they appear in, by at
    least the concept's angle (circles more than 270 degrees); sharp turns turn faster than
    gentle ones; straight walks and runs stay straight."""
    least = {"turn_gentle": 15, "turn_sharp": 60, "arc": 80, "circle": 270}  # [deg]
    checked = 0
    for pair in corpus.pairs:
        for k, concept in enumerate(pair.concepts):
            if concept in TURNING:
                turn = heading_change(segment_q(pair, k))
                assert np.sign(turn) == (1 if pair.sides[k] == "left" else -1), pair.caption
                assert abs(turn) > least[concept], pair.caption
                checked += 1
    assert checked > 500
    rate = {c: np.median([abs(heading_change(p.q.astype(np.float64))) / p.num_frames
                          for p in singles(corpus, c)]) for c in ("turn_gentle", "turn_sharp")}
    assert rate["turn_sharp"] > 1.5 * rate["turn_gentle"]
    for concept in ("walk", "run"):  # the path's direction, first half vs second half
        for pair in singles(corpus, concept):
            xy = pair.q[:, :2].astype(np.float64)
            a, b = xy[len(xy) // 2] - xy[0], xy[-1] - xy[len(xy) // 2]
            assert abs(np.degrees(np.arctan2(a[0] * b[1] - a[1] * b[0], a @ b))) < 15


def root_speed(pair: CorpusPair) -> float:
    """Mean planar root speed [m/s]."""
    return float(np.linalg.norm(np.diff(pair.q[:, :2], axis=0), axis=1).mean() * 30.0)


def test_stand_run_walk(corpus: Corpus) -> None:
    for pair in singles(corpus, "stand"):
        assert np.linalg.norm(np.diff(pair.q[:, :3], axis=0), axis=1).sum() < 0.3
    # Standing still is held for up to a whole plan window (6.5 s), not only a few seconds:
    # a 6 s plan of it must be in the training data.
    assert max(p.num_frames for p in singles(corpus, "stand")) > 180
    walk = [root_speed(p) for p in singles(corpus, "walk")]
    run = [root_speed(p) for p in singles(corpus, "run")]
    assert min(run) > 2.0 * max(walk)


def test_seams_are_smooth_and_aligned(corpus: Corpus) -> None:
    """Within the blends (and the step into them) the largest per-frame hinge change stays
    within 2x, and the root displacement per frame within 1.25x, of the largest elsewhere in
    the same pair: no pose pop, no root jump at a seam."""
    F = corpus.config.blend_frames
    composed = [p for p in corpus.pairs if len(p.concepts) > 1]
    for pair in composed:
        q = pair.q.astype(np.float64)
        joint_step = np.abs(np.diff(q[:, 7:], axis=0)).max(axis=1)
        root_step = np.linalg.norm(np.diff(q[:, :3], axis=0), axis=1)
        seam = np.zeros(len(q) - 1, bool)
        for s in pair.segment_starts[1:]:
            seam[s - 1:s + F] = True
        assert joint_step[seam].max() <= 2.0 * joint_step[~seam].max(), pair.caption
        assert root_step[seam].max() <= 1.25 * root_step[~seam].max() + 1e-3, pair.caption


def test_no_floor_penetration(corpus: Corpus) -> None:
    for pair in corpus.pairs[::7]:
        assert Motion("pair", pair.q.astype(np.float64)).lowest_point.min() > -0.015


def test_save_load(corpus: Corpus, tmp_path) -> None:
    path = tmp_path / "corpus.npz"
    corpus.save(path)
    loaded = Corpus.load(path)
    assert loaded.content_hash() == corpus.content_hash() and len(loaded) == len(corpus)
    assert loaded.pairs[5].caption == corpus.pairs[5].caption
    assert np.array_equal(loaded.pairs[-1].q, corpus.pairs[-1].q)


def test_load_corpus_builds_when_missing(tmp_path) -> None:
    first = load_corpus(tmp_path, config=SMALL)
    assert any(tmp_path.glob("corpus_v*.npz"))
    assert load_corpus(tmp_path, config=SMALL).content_hash() == first.content_hash()
