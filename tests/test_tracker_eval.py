"""The tracker evaluation's clip runs (bench.tracker): what a run reports, and that a start
with joint noise (`--starts`) is a different, seeded start while the seed alone, without
boxes or noise, changes nothing."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from core.data.library import MotionLibrary
from core.sim.assist import AssistConfig
from core.skills.checkpoint import load_tracker
from core.skills.evaluate import EVAL_SECONDS, ClipEvaluator, standing_reference


@pytest.fixture(scope="module")
def evaluator(checkpoints: Path) -> ClipEvaluator:
    return ClipEvaluator(load_tracker(checkpoints / "tracker"))


def test_a_clip_run_reports_errors_and_the_first_fall(evaluator: ClipEvaluator,
                                                      library: MotionLibrary):
    run = evaluator.run(library, "walk")
    assert run["seconds"] == pytest.approx(EVAL_SECONDS)  # the looping walk, extended
    assert 0.0 < run["mean_error_m"] <= run["max_error_m"]
    # Issue 3 is open: the committed tracker falls on the walk, within the 10 s.
    assert run["fell"] and 0.0 < run["first_fall_s"] < EVAL_SECONDS
    assert evaluator.run(library, "walk", seed=3) == run  # no boxes, no noise: seed-free


def test_joint_noise_gives_other_starts_drawn_from_the_seed(evaluator: ClipEvaluator,
                                                            library: MotionLibrary):
    plain = evaluator.run(library, "walk")
    noisy = [evaluator.run(library, "walk", seed=s, joint_noise=0.01) for s in (1, 2)]
    assert evaluator.run(library, "walk", seed=1, joint_noise=0.01) == noisy[0]
    errors = [plain["mean_error_m"]] + [n["mean_error_m"] for n in noisy]
    assert len(set(np.round(errors, 9))) == 3, errors


def test_the_standing_reference_is_the_standing_state_held_still():
    """`standing_reference`: every frame the standing start's links, at rest."""
    from core.sim.simulator import SimConfig, link_frames, load_system, standing_state

    q, qd, ref = standing_reference(4)
    config = SimConfig(solver_iterations=8)
    pos, rot = link_frames(standing_state(config, load_system(config)))
    for frame in range(4):
        np.testing.assert_allclose(ref.links.pos[frame], pos, atol=1e-5)
        np.testing.assert_allclose(ref.links.rot[frame], rot, atol=1e-5)
    assert not np.any(qd) and not np.any(ref.links.vel) and not np.any(ref.links.ang)
    assert np.all(q == q[0])


def test_an_unbounded_root_assist_keeps_the_walk_up(library: MotionLibrary, checkpoints: Path):
    """bench.tracker_assist's last row: held by the 1 Hz spring on the pelvis, the committed
    tracker walks 10 s without falling (unassisted it falls, above), though its legs still
    lag the reference by decimetres (docs/tracker.md, session 10)."""
    assisted = ClipEvaluator(load_tracker(checkpoints / "tracker"),
                             assist=AssistConfig(max_force=1e9, max_torque=1e9))
    run = assisted.run(library, "walk")
    assert not run["fell"]
    assert 0.1 < run["mean_error_m"] < 0.4


def test_the_bench_refuses_clips_the_library_does_not_have(monkeypatch, capsys):
    from bench import tracker as bench_tracker

    monkeypatch.setattr("sys.argv", ["bench.tracker", "--clips", "walk", "moonwalk"])
    with pytest.raises(SystemExit) as exit_info:
        bench_tracker.main()
    assert exit_info.value.code == 2
    assert "unknown clips: ['moonwalk']" in capsys.readouterr().err


def test_perturbed_summary_counts_falls_and_time_up():
    from bench.tracker import perturbed_summary

    runs = [{"fell": True, "first_fall_s": 2.5, "seconds": 10.0},
            {"fell": False, "first_fall_s": None, "seconds": 10.0},
            {"fell": True, "first_fall_s": 0.5, "seconds": 10.0}]
    summary = perturbed_summary(runs)
    assert summary["runs"] == 3 and summary["falls"] == 2
    assert summary["time_up_s"] == [2.5, 10.0, 0.5]  # a run that stays up counts its length
    assert summary["mean_time_up_s"] == pytest.approx(13.0 / 3)


def test_a_box_hit_is_the_first_velocity_jump_near_a_link_after_each_throw():
    """bench.box_hits: one hit per throw, on the link nearest the box; a jump far from the
    body or on the floor is not a hit, nor a second jump in the same second."""
    from bench.box_hits import first_hits

    steps, period = 60, 30
    pos = np.zeros((steps, 13, 3))
    pos[:, :, 2] = 0.9  # every link origin at the pelvis's height, at x = 0 ...
    pos[:, 4, 0] = 0.3  # ... but the right forearm, 0.3 m ahead
    pos[:, 10, 1], pos[:, 7, 1] = 0.1, -0.1  # the hips across +y: the body faces +x
    box = np.tile([3.0, 0.0, 1.0], (steps, 1))
    velocity = np.zeros((steps, 3))
    velocity[5:] = [-5.0, 0.0, 0.0]  # thrown at step 5: a jump 3 m away, not a hit
    box[10] = [0.5, 0.0, 1.0]
    velocity[10:] = [1.0, 0.0, 0.0]  # bounces off near the forearm: the hit
    box[12] = [0.6, 0.0, 1.0]
    velocity[12:] = [2.0, 0.0, 0.0]  # a second jump in the same second: not counted
    box[40] = [0.0, 0.0, 0.1]
    velocity[40:] = [0.0, 0.0, 0.0]  # lands on the floor under the pelvis: not a hit
    hits = first_hits(pos, box, velocity, period)
    assert [(t, link) for t, link, *_ in hits] == [(10, 4)]
    _, _, impulse, height, bearing = hits[0]
    assert impulse == pytest.approx(2.0 * 6.0)  # the 2 kg box's change of momentum [N s]
    assert height == pytest.approx(0.1)
    assert bearing == pytest.approx(0.0, abs=1e-3)  # it flew at the body from straight ahead


def test_a_box_s_bearing_is_where_it_comes_from_seen_by_the_body():
    from bench.box_hits import bearing

    pos = np.zeros((13, 3))
    pos[10, :2], pos[7, :2] = [-0.1, 0.0], [0.1, 0.0]  # the left hip at -x: facing +y
    assert bearing(pos, np.array([0.0, -5.0, -1.0])) == pytest.approx(0.0, abs=1e-3)
    assert bearing(pos, np.array([0.0, 5.0, 0.0])) == pytest.approx(180.0, abs=1e-3)
    assert bearing(pos, np.array([3.0, 3.0, 0.0])) == pytest.approx(135.0, abs=1e-3)
    assert bearing(pos, np.array([-4.0, 0.0, 0.0])) == pytest.approx(90.0, abs=1e-3)


def test_a_falls_story_dates_the_stray_the_hit_before_it_and_the_floors_throw():
    """bench.box_hits.fall_story: astray from the first step of the last stretch above
    0.1 m that runs into the fall (not an earlier stretch the body came back from), the
    latest hit by then, the lowest foot, and the step at which the pelvis's upward velocity
    jumps by more than 2 m/s (a steady climb is no throw)."""
    from bench.box_hits import FEET, fall_story

    steps = 90
    pos = np.zeros((steps, 13, 3))
    pos[:, :, 2] = 0.9
    pos[:, list(FEET), 2] = 0.05
    pos[40, FEET[1], 2] = -0.06  # a foot sunk 11 cm
    pos[41:, 0, 2] = 0.9 + 0.1 * np.arange(1, steps - 40)  # thrown up at 3 m/s from step 41
    error = np.full(steps, 0.05)
    error[10:20] = 0.2  # astray and back
    error[30:] = 0.3  # astray for good from step 30
    story = fall_story(pos, error, 80, [5, 25, 35], 30.0)
    assert story["astray_s"] == pytest.approx(1.0)
    assert story["last_hit_s"] == pytest.approx(25 / 30)
    assert story["lowest_foot_m"] == pytest.approx(-0.06)
    assert story["launches_s"] == [pytest.approx(41 / 30)]
    assert story["fall_s"] == pytest.approx(80 / 30)
    assert fall_story(pos, error, 80, [35], 30.0)["last_hit_s"] is None


def test_slow_starts_start_every_phase_in_the_clip_pose_at_the_asked_speed(
        library: MotionLibrary, checkpoints: Path):
    from bench.slow_starts import phase_starts, slowed_references, track_slowed

    cycle = library.motion("walk").num_frames
    clip = library.motion("walk", 3.0)
    segments = phase_starts(clip, cycle, 4, 31)
    for k, (q, qd) in enumerate(segments):
        start = k * cycle // 4
        np.testing.assert_array_equal(q, clip.q[start: start + 31])
        np.testing.assert_array_equal(qd, clip.qd[start])
    with pytest.raises(ValueError, match="fewer than"):
        phase_starts(clip, cycle, 4, clip.num_frames)
    # At rest under a walking reference the body lags from the first step: the error over
    # the first second is several times that of the start on the clip's own velocities.
    tracker = load_tracker(checkpoints / "walk_specialist")
    runs = track_slowed(tracker, slowed_references(segments[:1], [1.0, 0.0], 31))
    (own,), (rest,) = runs[1.0], runs[0.0]
    assert own["time_up_s"] == pytest.approx(1.0)  # 30 steps, no fall
    assert rest["first_second_error_m"] > 3 * own["first_second_error_m"]
    # A reference re-timed from rest starts at rest: the same start lags far less.
    ramped = slowed_references(phase_starts(clip, cycle, 4, 61)[:1], [1.0, 0.0], 31, 30)
    plain = slowed_references(segments[:1], [1.0], 31)[1.0][0][2]
    np.testing.assert_allclose(ramped[1.0][0][2].links.pos, plain.links.pos, atol=1e-5)
    (ramped_rest,) = track_slowed(tracker, {0.0: ramped[0.0]})[0.0]
    assert ramped_rest["first_second_error_m"] < 0.5 * rest["first_second_error_m"]


def test_the_instruction_bench_counts_falls_and_times_the_first():
    """bench.instructions' summary: falls in all, episodes without one, and the first fall's
    time [s] (an episode without one counts its length)."""
    from bench.instructions import first_fall_s, summarise

    fell_twice = [{"type": "plan", "frame": 0}, {"type": "fell", "frame": 45},
                  {"type": "plan", "frame": 45}, {"type": "fell", "frame": 120}]
    upright = [{"type": "plan", "frame": 0}, {"type": "planning", "frame": 40}]
    assert first_fall_s(fell_twice, 10.0) == pytest.approx(1.5)
    assert first_fall_s(upright, 10.0) == 10.0
    assert summarise([fell_twice, upright], 10.0) == {
        "episodes": 2, "falls": 2, "episodes_without_fall": 1,
        "mean_first_fall_s": pytest.approx(5.75)}
