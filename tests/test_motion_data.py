"""The motion library: reading, retargeting to 30 fps, velocities, mirroring, loops, contact."""

from __future__ import annotations

import json

import numpy as np
import pytest

from core.character.kinematics import collider_z_extent
from core.character.mjcf import STANDING_ROOT_HEIGHT
from core.character.skeleton import SKELETON
from core.data.deepmimic import CLIP_FILES, parse_clip
from core.data.library import MotionLibrary, build_library, library_path, load_library
from core.data.motion import Motion
from core.data.quality import clip_report, seam_speed_ratio
from core.data.retarget import SEAM_BLEND_SECONDS, pose_to_q, sample_root_and_joints, seam_blend
from core.rotations import heading_angle, quat_rotate, yaw_quat

LOCOMOTION = ("walk", "run", "walker_forward", "walker_turn_left0", "walker_turn_left1",
              "walker_turn_right0", "walker_turn_right1")


def test_reader_rejects_frames_of_the_wrong_size():
    with pytest.raises(ValueError, match="44 numbers"):
        parse_clip("bad", json.dumps({"Loop": "none", "Frames": [[0.1] * 43, [0.0] * 43]}))


def test_library_has_every_clip_mirrored(library: MotionLibrary):
    assert len(library.base_names) == 20 == len(CLIP_FILES)
    assert len(library.names) == 40
    assert 75.0 < library.total_seconds < 85.0  # about 40 s of capture, twice


def test_clips_are_sampled_at_exactly_30_fps(library: MotionLibrary):
    walk = library.motion("walk")
    assert walk.fps == 30.0
    # 1.2666 s of keyframes at 1/30 s: 39 frames (0 .. 38 / 30 s).
    assert walk.num_frames == 39
    kf = library.keyframes["spin"]  # keyframes every 1/24 s, resampled
    assert library.motion("spin").num_frames == int(np.floor(kf.duration * 30 + 1e-2)) + 1


def test_velocities_match_an_analytic_rigid_motion():
    """Root gliding at v and turning at w with a waving elbow: closed-form velocities."""
    fps, v, w, wave = 30.0, np.array([0.8, -0.3, 0.1]), 1.5, 2.0
    t = np.arange(90) / fps
    q = np.zeros((len(t), SKELETON.q_size))
    q[:, :3] = np.array([0, 0, 1.0]) + t[:, None] * v
    q[:, 3:7] = yaw_quat(w * t)
    elbow = SKELETON.q_slices[SKELETON.index("right_forearm")].start
    q[:, elbow] = 0.5 + 0.3 * np.sin(wave * t)
    motion = Motion("analytic", q, fps=fps)
    inner = slice(1, -1)  # central differences (the ends are one-sided)
    omega = np.array([0, 0, w])
    for i in range(SKELETON.num_links):
        if i == SKELETON.index("right_forearm"):
            continue
        lever = motion.link_pos[:, i] - motion.link_pos[:, 0]
        expected = v + np.cross(omega, lever)
        np.testing.assert_allclose(motion.link_vel[inner, i], expected[inner], atol=2e-3)
        np.testing.assert_allclose(motion.link_ang_vel[inner, i], np.broadcast_to(omega, (90, 3))
                                   [inner], atol=1e-6)
    # The forearm adds the elbow rate about its (world) hinge axis.
    axis_world = quat_rotate(motion.link_rot[:, SKELETON.index("right_upper_arm")],
                             np.broadcast_to([0.0, -1.0, 0.0], (90, 3)))
    expected = omega + axis_world * (0.3 * wave * np.cos(wave * t))[:, None]
    np.testing.assert_allclose(motion.link_ang_vel[inner, SKELETON.index("right_forearm")],
                               expected[inner], atol=5e-3)
    np.testing.assert_allclose(motion.qd[inner, :3], np.broadcast_to(v, (90, 3))[inner],
                               atol=1e-9)
    np.testing.assert_allclose(motion.qd[inner, 5], w, atol=1e-6)  # root frame, about z


def test_mirroring_twice_is_the_identity_and_reflects_the_body(library: MotionLibrary):
    walk = library.motion("dance_a")
    twice = walk.mirrored().mirrored()
    np.testing.assert_array_equal(twice.q, walk.q)
    mirror = library.motion("dance_a_mirror")
    np.testing.assert_allclose(mirror.q, walk.mirrored().q)
    # Link i of the mirror sits where link mirror(i) of the original is, reflected in y.
    reflected = walk.link_pos[:, list(SKELETON.mirror_links)] * [1, -1, 1]
    np.testing.assert_allclose(mirror.link_pos, reflected, atol=1e-9)


@pytest.mark.parametrize("turn", ["walker_turn_left0", "walker_turn_left1"])
def test_mirrored_left_turn_turns_right(library: MotionLibrary, turn: str):
    def total_turn(motion: Motion) -> float:
        return float(np.sum(np.diff(np.unwrap(heading_angle(motion.q[:, 3:7])))))

    assert total_turn(library.motion(turn)) > 0.3
    assert total_turn(library.motion(turn + "_mirror")) < -0.3
    right = turn.replace("left", "right")
    assert total_turn(library.motion(right)) < -0.3


def test_clips_are_grounded(library: MotionLibrary):
    for name in library.names:
        assert library.motion(name).lowest_point.min() == pytest.approx(0.0, abs=1e-9)


def test_walk_soles_touch_the_floor_when_planted(library: MotionLibrary):
    for name in ("walk", "walker_forward", "walker_turn_left0"):
        report = clip_report(library, name)
        assert report.planted_frames > 10
        assert not report.floats and not report.sinks


def test_loops_extend_without_jumps_and_keep_their_first_cycle(library: MotionLibrary):
    for name in library.names:
        if not library.is_loop(name):
            continue
        assert seam_speed_ratio(library, name) < 2.0, name
    one, many = library.motion("walk"), library.motion("walk", 10.0)
    assert many.num_frames == 301
    np.testing.assert_allclose(many.q[: one.num_frames - 1], one.q[:-1], atol=1e-12)
    # Ten seconds of walking go far and stay upright at walking height.
    assert np.linalg.norm(many.q[-1, :2] - many.q[0, :2]) > 8.0
    assert np.all(np.abs(many.q[:, 2] - STANDING_ROOT_HEIGHT) < 0.1)


def test_seam_blend_splits_the_mismatch_and_leaves_mid_cycle_alone():
    phase = np.linspace(0.0, 1.0, 201)
    share = seam_blend(phase, duration=2.0)
    assert share[0] == -0.5 and share[-1] == 0.5  # end + m/2 meets start - m/2
    width = SEAM_BLEND_SECONDS / 2.0
    middle = (phase >= width) & (phase <= 1.0 - width)
    assert np.all(share[middle] == 0.0)
    assert np.all(np.diff(share) >= 0.0) and np.all(np.abs(share) <= 0.5)
    # A cycle shorter than two blend spans is blended over its halves.
    assert seam_blend(np.array([0.5]), duration=0.3)[0] == 0.0


def test_loops_keep_the_capture_mid_cycle_and_both_run_soles_reach_the_floor(
        library: MotionLibrary):
    kf = library.keyframes["run"]
    run = library.motion("run")
    times = np.arange(run.num_frames) / run.fps
    pose, phase = sample_root_and_joints(kf, times)
    capture = pose_to_q(*pose)
    width = SEAM_BLEND_SECONDS / kf.duration
    middle = (phase > width) & (phase < 1.0 - width)
    assert middle.sum() >= 5
    np.testing.assert_allclose(run.q[middle, 7:], capture[middle, 7:], atol=1e-9)
    # A whole-cycle ramp used to bend the right knee further than the capture ever does,
    # so that the right sole stayed 4.4 cm above the floor through the whole run.
    low, _ = collider_z_extent(run.link_pos, run.link_rot)
    for foot in ("left_foot", "right_foot"):
        assert low[:, SKELETON.index(foot)].min() < 0.02, foot


def test_one_shot_clips_hold_their_last_frame(library: MotionLibrary):
    kick = library.motion("kick")
    longer = library.motion("kick", kick.duration + 1.0)
    np.testing.assert_allclose(longer.q[kick.num_frames:], np.broadcast_to(
        kick.q[-1], longer.q[kick.num_frames:].shape), atol=1e-9)


def test_build_is_deterministic_and_cache_round_trips(tmp_path, library: MotionLibrary):
    again = build_library()
    assert again.content_hash() == library.content_hash()
    cached = load_library(tmp_path)  # missing: builds and saves
    assert library_path(tmp_path).exists()
    reloaded = load_library(tmp_path)
    assert reloaded.content_hash() == cached.content_hash() == library.content_hash()
    np.testing.assert_array_equal(reloaded.motion("run").q, library.motion("run").q)

