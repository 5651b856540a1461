"""The committed planner checkpoint (checkpoints/planner) loads and plans what it is told:
walking moves the root, standing still does not, and a plan continues its history where it
ends. 15 DDIM steps and fixed keys keep it fast and reproducible."""

from __future__ import annotations

from pathlib import Path

import jax
import numpy as np
import pytest

from core.data.library import MotionLibrary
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


def test_standing_still_keeps_the_root_within_30_cm(planner: Planner) -> None:
    _, farthest = root_travel(planner, "a person stands still", seed=0)
    assert farthest < 0.3, farthest


@pytest.mark.parametrize("text", ["a person walks forward", "a person stands still"])
def test_a_plan_continues_its_history_without_a_jump(planner: Planner, library: MotionLibrary,
                                                     text: str) -> None:
    """The live loop replans from the last simulated frames: the first planned frame must
    follow on from them (the positions planner put it 0.4-0.9 m away, docs/planner.md)."""
    standing = np.repeat(library.motion("getup_facedown").q[-1:], 10, axis=0)
    standing[:, :2] += [2.0, -1.0]  # anywhere in the world
    q = planner.plan(text, FRAMES, jax.random.PRNGKey(1), ddim_steps=STEPS,
                     history=standing).in_world()
    first_step = float(np.linalg.norm(q[10, :2] - q[9, :2]))
    assert first_step < 0.1, first_step  # walking at 1 m/s is 0.033 m per frame
