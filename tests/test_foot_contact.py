"""Foot pinning (core/data/foot_contact.py): stance detection on a made-up ankle path, and
on the walk, stance ankles that stop sliding while the rest of the body stays as captured."""

from __future__ import annotations

import numpy as np
import pytest

from core.data.foot_contact import (
    FEET,
    leg_of,
    pin_feet,
    pin_feet_many,
    pinned_ankle_path,
    planted_sliding,
    stance_phases,
)
from core.data.library import MotionLibrary
from core.data.motion import Motion, linear_velocity
from core.rotations import quat_to_matrix
from core.skills.references import build_bank


def test_stance_is_low_slow_and_long_enough():
    height = np.array([0.10, 0.06, 0.06, 0.06, 0.06, 0.12, 0.06, 0.06, 0.20, 0.06, 0.06, 0.06])
    speed = np.array([0.0, 0.1, 0.1, 0.1, 0.1, 0.0, 0.1, 0.1, 0.0, 0.1, 2.0, 0.1])
    # Frames 1-4 are a stance; 6-7 is too short; at 10 the foot moves too fast.
    assert stance_phases(height, speed) == [(1, 5)]


def test_a_sliding_stance_is_held_where_the_foot_settles():
    # 30 fps: the ankle slides 5 cm sideways over the first half of a stance, then stays.
    y = np.concatenate([np.zeros(5), np.linspace(0.0, 0.05, 6), np.full(10, 0.05), np.zeros(5)])
    z = np.full(len(y), 0.06)
    z[:3], z[-3:] = 0.2, 0.2
    ankle = np.stack([np.zeros(len(y)), y, z], axis=-1)
    goal, weight = pinned_ankle_path(ankle, 30.0)
    stance = weight == 1.0
    assert stance.sum() >= 10
    np.testing.assert_allclose(goal[stance, 1], 0.05)
    np.testing.assert_allclose(goal[:, 2], ankle[:, 2])  # heights as captured
    assert np.all(np.diff(weight[:6]) >= 0)  # the pin fades in


@pytest.fixture(scope="module")
def walk(library: MotionLibrary):
    captured = library.motion("walk", 3.0)
    return captured, pin_feet(captured)


def test_pinned_walk_ankles_stop_sliding(walk):
    captured, pinned = walk
    for name in FEET:
        foot, _ = leg_of(name)
        speed = [np.linalg.norm(linear_velocity(m.link_pos[:, foot, :2], 1 / 30), axis=-1)
                 for m in (captured, pinned)]
        frames = np.concatenate([np.arange(s, e) for s, e in
                                 stance_phases(captured.link_pos[:, foot, 2], speed[0])])
        assert len(frames) > 20
        assert np.median(speed[1][frames]) < 0.01, name
    # The capture's right ankle does slide (docs/tracker.md, session 12).
    right, _ = leg_of("right_foot")
    right_speed = np.linalg.norm(linear_velocity(captured.link_pos[:, right, :2], 1 / 30),
                                 axis=-1)
    right_stance = stance_phases(captured.link_pos[:, right, 2], right_speed)
    assert max(np.ptp(captured.link_pos[s:e, right, 1]) for s, e in right_stance) > 0.04


def test_pinning_moves_only_the_legs_and_keeps_the_feet_turned_as_captured(walk):
    captured, pinned = walk
    # Root and upper body as captured (up to the float32 the IK runs in).
    np.testing.assert_allclose(pinned.q[:, :21], captured.q[:, :21], atol=1e-6)
    changed = np.abs(pinned.q[:, 21:] - captured.q[:, 21:]).max()
    assert 0.02 < changed < 0.3
    for name in FEET:
        foot, _ = leg_of(name)
        turn = (quat_to_matrix(pinned.link_rot[:, foot])
                - quat_to_matrix(captured.link_rot[:, foot]))
        assert np.abs(turn).max() < 0.05, name
        assert np.abs(pinned.link_pos[:, foot, 2] - captured.link_pos[:, foot, 2]).max() < 0.02


def test_a_training_bank_can_be_built_from_pinned_clips(library: MotionLibrary, walk):
    # core.skills.train --pin-feet trains on exactly these frames.
    _, pinned = walk
    bank = build_bank(library, loop_seconds=3.0, names=("walk",), transform=pin_feet)
    np.testing.assert_allclose(np.asarray(bank.q), pinned.q, atol=1e-6)
    np.testing.assert_allclose(np.asarray(bank.links.pos), pinned.link_pos, atol=1e-5)


def test_many_motions_are_pinned_each_on_its_own_stances(walk):
    # Two pieces of the walk solved together, in chunks smaller than either (so across
    # chunk and motion boundaries, with a padded last chunk), as pin_feet solves each alone.
    captured, pinned = walk
    piece = Motion("piece", captured.q[20:70])
    together = pin_feet_many([captured, piece], chunk_frames=64, progress=False)
    assert [len(q) for q in together] == [captured.num_frames, piece.num_frames]
    np.testing.assert_allclose(together[0], pinned.q, atol=1e-5)
    np.testing.assert_allclose(together[1], pin_feet(piece).q, atol=1e-5)
    sliding = planted_sliding(together)
    assert sliding["right_foot_planted_m_s"] < 0.01 < planted_sliding(
        [captured.q])["right_foot_planted_m_s"]
