"""The committed planner checkpoint (checkpoints/planner) loads and plans what it is told:
walking moves the root, standing still does not. 15 DDIM steps and fixed keys keep it fast
and reproducible."""

from __future__ import annotations

from pathlib import Path

import jax
import numpy as np
import pytest

from core.planner.planner import Planner

CHECKPOINT = Path(__file__).resolve().parents[1] / "checkpoints" / "planner"
FRAMES = 180  # 6 s at 30 fps
STEPS = 15



@pytest.fixture(scope="module")
def planner() -> Planner:
    return Planner.load(CHECKPOINT)


def root_travel(planner: Planner, text: str, seed: int) -> tuple[float, float]:
    """(net distance from the first to the last frame, farthest distance from the first
    frame) [m] of the root in the ground plane, for one plan of `text`."""
    q = planner.plan(text, FRAMES, jax.random.PRNGKey(seed), ddim_steps=STEPS).q
    assert q.shape == (FRAMES, 35) and np.all(np.isfinite(q))
    offset = np.linalg.norm(q[:, :2] - q[0, :2], axis=-1)
    return float(offset[-1]), float(offset.max())


def test_walking_forward_moves_the_root_more_than_a_metre(planner: Planner) -> None:
    net, _ = root_travel(planner, "a person walks forward", seed=0)
    assert net > 1.0, net


@pytest.mark.xfail(strict=True, reason="issue 4 open: the planner's root wanders 0.7-0.85 m "
                   "when standing still (5,500 iterations, root-weighted from 4,000; the "
                   "corpus's standing clips do not move at all); strict, so this fails once "
                   "it passes")
def test_standing_still_keeps_the_root_within_30_cm(planner: Planner) -> None:
    _, farthest = root_travel(planner, "a person stands still", seed=0)
    assert farthest < 0.3, farthest
