"""The committed tracker (checkpoints/tracker) keeps the simulated character on the walk
clip for 2 s: mean body-position error under 8 cm, no fall."""

from __future__ import annotations

from pathlib import Path

import jax
import numpy as np
import pytest

from core.data.library import MotionLibrary
from core.sim.falls import has_fallen
from core.skills.checkpoint import load_tracker
from core.skills.evaluate import make_rollout, reference

FRAMES = 61  # 2 s at 30 fps after the first frame


@pytest.mark.xfail(strict=True, reason="the committed tracker is under-trained (issue 3 open): "
                   "it falls within 2 s of walking; strict, so this fails once it passes")
def test_committed_tracker_follows_two_seconds_of_walking(checkpoints: Path,
                                                          library: MotionLibrary):
    tracker = load_tracker(checkpoints / "tracker")
    (q, qd, target), _ = reference(library, "walk", FRAMES)
    pos = np.asarray(make_rollout(tracker, None)(q[0], qd[0], target, jax.random.PRNGKey(0)))
    ref = np.asarray(target.links.pos[1:])
    error = np.linalg.norm(pos - ref, axis=-1).mean(axis=-1)  # (60,) mean over links
    assert np.all(np.isfinite(pos))
    assert not np.any(np.asarray(has_fallen(pos, ref)))
    assert error.mean() < 0.08, error.mean()
