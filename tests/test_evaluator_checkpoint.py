"""The committed evaluator (checkpoints/evaluator) retrieves held-out captions for their
motions far above chance, and ranks a motion's own caption above a mismatched one."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from core.data.corpus import load_corpus
from core.eval.evaluator import Evaluator
from core.eval.metrics import r_precision


def test_committed_evaluator_matches_test_captions_to_their_motions(checkpoints: Path):
    evaluator = Evaluator.load(checkpoints / "evaluator")
    pairs = load_corpus().split("test")
    pick = np.random.default_rng(0).choice(len(pairs), 64, replace=False)
    chosen = [pairs[i] for i in sorted(pick)]
    text = evaluator.embed_texts([p.caption for p in chosen])
    motion = evaluator.embed_motions([p.q for p in chosen])
    scores = r_precision(text, motion, np.random.default_rng(1))
    assert scores[3] > 0.8  # chance: 3 / 32
    # A walking motion is nearer "walks" than "does a backflip".
    walk = next(p for p in chosen if "walk" in p.caption.lower() and "then" not in p.caption)
    captions = evaluator.embed_texts(["a person walks forward", "a person does a backflip"])
    (own,) = evaluator.embed_motions([walk.q])
    distances = np.linalg.norm(captions - own, axis=-1)
    assert distances[0] < distances[1]
