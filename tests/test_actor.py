"""InsActor's live loop: plans tracked in physics, replanning, flags, pushes, falls, NaNs."""

from __future__ import annotations

import argparse
import copy
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import replace
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from bench.actor import actor_config, add_actor_flags, falls_in_plans
from bench.choice_rules import summarise as summarise_rules
from bench.live_actor import Episode as LiveEpisode
from bench.live_actor import stand_by_spells
from bench.live_actor import summarise as summarise_live
from bench.plan_choice import best_of
from bench.tracker_plans import (
    jitter,
    standing_plans,
    summarise,
    track_plans,
    with_pinned_feet,
)
from core.actor.actor import Actor, ActorConfig
from core.actor.collect_plans import (
    collect_plans,
    collect_standing_plans,
    save_plans,
    standing_pose_held,
)
from core.actor.offline import Rollout, generate
from core.actor.plan_choice import (
    Score,
    best_candidate,
    candidate_key,
    choice_key,
    choose_plan,
    executed_rows,
    simulated_score,
)
from core.actor.session import Session, first_plan_key, sample_plan
from core.actor.targets import (
    blend_seam,
    history_pace,
    plan_targets,
    ramp_clock,
    smooth_plan,
    waypoint_request,
)
from core.data.foot_contact import planted_sliding
from core.data.library import MotionLibrary
from core.eval.benchmark_tasks import WAYPOINT_TEXT, waypoint_targets
from core.planner.planner import Planner
from core.rotations import heading_angle, yaw_quat
from core.sim.assist import AssistConfig
from core.sim.perturbation import has_landed
from core.sim.simulator import humanoid_q
from core.skills.arbiter import ArbiterConfig, Candidates
from core.skills.checkpoint import load_tracker
from core.skills.evaluate import make_rollout
from core.skills.references import load_plans

# Short plans and few DDIM steps: these tests check the loop, not the motion quality.
FAST = ActorConfig(plan_frames=40, execute_frames=20, history_frames=5, lookahead_frames=5,
                   ddim_steps=4, min_plan_frames=30, push_frames=20)


@pytest.fixture(scope="module")
def actor(checkpoints: Path) -> Actor:
    return Actor(Planner.load(checkpoints / "planner"), load_tracker(checkpoints / "tracker"),
                 FAST)


def _standing_q(x: float, y: float, yaw: float) -> np.ndarray:
    q = np.zeros(35)
    q[:3] = (x, y, 0.88)
    q[3:7] = yaw_quat(np.array(yaw))
    return q


def test_waypoint_request_sizes_the_plan_and_clamps_far_flags():
    history = np.stack([_standing_q(1.0, 2.0, np.pi / 2)] * 3)  # facing +y
    # 1.8 m straight ahead (world +y) is +x in the canonical frame.
    waypoint, frames = waypoint_request(history, np.array([1.0, 3.8]), 1.2, 196, 45)
    np.testing.assert_allclose(waypoint, [1.8, 0.0], atol=1e-5)
    assert frames == 3 + 60  # 1.8 m at 1.2 m/s reached by 75% of the new frames
    far, frames = waypoint_request(history, np.array([1.0 - 40.0, 2.0]), 1.2, 196, 45)
    reach = 1.2 * 0.75 * (196 - 3) / 30
    np.testing.assert_allclose(far, [0.0, reach], atol=1e-4)  # world -x = canonical +y
    assert frames == 196
    _, frames = waypoint_request(history, np.array([1.0, 2.1]), 1.2, 196, 45)
    assert frames == 45
    # An eased path (15 frames in, 15 out) loses 15 frames against the cruise: added.
    _, frames = waypoint_request(history, np.array([1.0, 3.8]), 1.2, 196, 45, ease_frames=15)
    assert frames == 3 + (45 + 15) / 0.75


def test_plan_targets_follow_the_plan():
    q = np.stack([_standing_q(0.03 * t, 0.0, 0.0) for t in range(10)])
    targets = plan_targets(q)
    np.testing.assert_allclose(targets.joints, q[:, 7:])
    np.testing.assert_allclose(targets.links.pos[:, 0], q[:, :3], atol=1e-6)
    np.testing.assert_allclose(targets.links.vel[:, :, 0], 0.9, atol=1e-4)  # 0.03 m x 30 fps
    # Entry i is stepped to from plan frame i - 1, whose links the balance feedback reads.
    np.testing.assert_allclose(targets.current.pos[1:, 0], q[:-1, :3], atol=1e-6)
    np.testing.assert_allclose(targets.current.pos[0, 0], q[0, :3], atol=1e-6)
    bending = q.copy()
    bending[:, 7 + 17] = -0.02 * np.arange(10)  # the right knee bends at 0.6 rad/s
    np.testing.assert_allclose(plan_targets(bending).rates[:, 17], -0.6, atol=1e-5)


def test_a_blended_seam_eases_the_plan_out_of_its_history():
    """blend_seam: a plan that jumps after its history (turned 0.6 rad, knees bent by 0.5
    rad, 5 cm lower) leaves the history smoothly and is the plan again after the blend."""
    history = np.stack([_standing_q(0.0, 0.0, 0.0)] * 3)
    new = np.stack([_standing_q(0.03 * t, 0.0, 0.6) for t in range(1, 41)])
    new[:, 7:] = 0.5 + 0.01 * np.arange(40)[:, None]  # moving at 0.3 rad/s
    new[:, 2] -= 0.05
    plan = np.concatenate([history, new])
    blended = blend_seam(plan, 3, 15)
    np.testing.assert_array_equal(blended[:3], plan[:3])  # the history is kept
    np.testing.assert_allclose(blended[3 + 15:], plan[3 + 15:], atol=1e-12)  # then the plan
    np.testing.assert_array_equal(blended[:, :2], plan[:, :2])  # the path is untouched
    hinge_steps = np.abs(np.diff(blended[2:20, 7:], axis=0)).max(axis=1)
    assert hinge_steps.max() < 0.06  # 0.5 rad spread over the blend, not one frame
    turns = [2 * np.arccos(min(abs(float(np.dot(a, b))), 1.0))
             for a, b in zip(blended[2:20, 3:7], blended[3:21, 3:7], strict=True)]
    assert max(turns) < 0.07 and abs(float(heading_angle(blended[20, 3:7])) - 0.6) < 1e-6
    assert np.all(np.abs(np.diff(blended[2:20, 2])) < 0.006)
    np.testing.assert_allclose(np.linalg.norm(blended[:, 3:7], axis=1), 1.0)
    np.testing.assert_array_equal(blend_seam(plan, 3, 0), plan)


def test_a_ramped_clock_starts_the_plan_at_the_historys_pace():
    """ramp_clock: a plan walking off at 1.2 m/s from a standing history starts at rest
    and reaches its own pace after the ramp; same path, same end, history kept."""
    history = np.stack([_standing_q(0.0, 0.0, 0.0)] * 2)
    new = np.stack([_standing_q(0.04 * t, 0.0, 0.3) for t in range(1, 61)])
    new[:, 7:] = 0.01 * np.arange(60)[:, None]
    plan = np.concatenate([history, new])
    assert history_pace(history) == 0.0 and history_pace(history[:1]) == 0.0
    assert history_pace(plan[1:12]) == pytest.approx(1.2)  # 0.4 m in 10 steps
    ramped = ramp_clock(plan, 2, 30, start_pace_m_s=0.0)
    np.testing.assert_array_equal(ramped[:2], plan[:2])  # the history is kept
    np.testing.assert_allclose(ramped[-1], plan[-1], atol=1e-12)  # and the plan's end
    speed = np.linalg.norm(np.diff(ramped[1:, :2], axis=0), axis=1) * 30.0
    assert speed[0] < 0.05  # from rest, where the plan's first step is at 1.2 m/s
    assert np.all(np.diff(speed[:30]) > -1e-9)  # speeding up over the ramp
    np.testing.assert_allclose(speed[31:-1], 1.2, atol=1e-9)  # then the plan's own pace
    assert len(ramped) == len(plan) + 15  # a smoothstep ramp loses half its frames
    np.testing.assert_allclose(ramped[:, 1], 0.0)  # along the plan's path
    np.testing.assert_allclose(np.linalg.norm(ramped[:, 3:7], axis=1), 1.0)
    hinge = np.interp(ramped[2:, 0], plan[1:, 0], plan[1:, 7])  # the pose goes with the path
    np.testing.assert_allclose(ramped[2:, 7], hinge, atol=1e-9)
    # At the plan's own pace, without a ramp, or for a plan that stays put: the plan.
    np.testing.assert_allclose(ramp_clock(plan, 2, 30, start_pace_m_s=1.2), plan, atol=1e-12)
    np.testing.assert_array_equal(ramp_clock(plan, 2, 0, start_pace_m_s=0.0), plan)
    still = np.stack([_standing_q(0.0, 0.0, 0.0)] * 20)
    np.testing.assert_array_equal(ramp_clock(still, 2, 30, start_pace_m_s=0.0), still)


def test_smoothing_a_plan_removes_its_jitter_and_keeps_the_seam_and_the_path():
    """smooth_plan: frame-to-frame noise on a walking plan is filtered out (second
    differences, as `bench.tracker_plans.jitter` measures them, drop several times), the
    history is kept, the first new frame continues it, and the path is the plan's."""
    history = np.stack([_standing_q(0.0, 0.0, 0.0)] * 3)
    clean = np.stack([_standing_q(0.04 * t, 0.0, 0.02 * t) for t in range(1, 91)])
    clean[:, 7:] = 0.3 * np.sin(2.0 * np.pi * np.arange(90) / 30.0)[:, None]
    plan = np.concatenate([history, clean])
    noisy = plan.copy()
    noisy[3:, 7:] += np.random.default_rng(0).normal(0.0, 0.02, (90, 28))
    noisy[3:, :3] += np.random.default_rng(1).normal(0.0, 0.005, (90, 3))
    smoothed = smooth_plan(noisy, 3, 2.0)
    np.testing.assert_array_equal(smoothed[:3], noisy[:3])  # the history is kept
    before, after = jitter([noisy[2:]]), jitter([smoothed[2:]])
    assert after["hinge_second_difference_rad"] < 0.2 * before["hinge_second_difference_rad"]
    assert after["root_second_difference_m"] < 0.3 * before["root_second_difference_m"]
    # The first new frame continues the history (no step larger than a plan frame's)...
    assert np.linalg.norm(smoothed[3, :2] - smoothed[2, :2]) < 0.06
    # ...and the whole plan stays on the clean one's path and pose.
    np.testing.assert_allclose(smoothed[10:-5, :3], plan[10:-5, :3], atol=0.01)
    # A 1 s cycle keeps 92% of its amplitude under sigma = 2 frames (0.024 rad off at most).
    assert np.abs(smoothed[10:-5, 7:] - plan[10:-5, 7:]).mean() < 0.02
    np.testing.assert_allclose(np.linalg.norm(smoothed[:, 3:7], axis=1), 1.0)
    np.testing.assert_array_equal(smooth_plan(noisy, 3, 0.0), noisy)


def test_generate_is_continuous_across_replans(actor: Actor):
    rollout = generate(actor, "a person walks forward", seconds=2.0, seed=0)
    assert rollout.q.shape == (61, 35) and np.all(np.isfinite(rollout.q))
    assert len(rollout.plans) >= 3  # 60 frames, a new plan every 20
    # Each plan starts from the simulated history: its first frames are simulated frames
    # (after a fall and reset, the history is the one reset frame).
    for plan in rollout.plans[1:]:
        start = plan["start_frame"]
        np.testing.assert_allclose(plan["q"][plan["history_frames"] - 1], rollout.q[start],
                                   atol=1e-5)
    # No jumps: the pelvis moves less than 0.2 m (6 m/s) over the ground between frames
    # (a fall's reset to standing lifts it, but where it lay).
    assert np.max(np.linalg.norm(np.diff(rollout.q[:, :2], axis=0), axis=1)) < 0.2


def test_commands_take_effect_from_the_current_state(actor: Actor):
    session = Session(actor, seed=1)
    for _ in range(5):
        session.step()
    session.instruct("a person runs")
    frame = session.step()
    kinds = [e["type"] for e in frame.events]
    assert kinds[:2] == ["planning", "plan"] and session.instruction == "a person runs"
    session.push()
    frame = session.step()
    assert "push" in [e["type"] for e in frame.events]
    box_speed = float(jnp.linalg.norm(session.state.qd[34:37]))
    assert box_speed > 3.0  # thrown at ~5 m/s
    session.reset()
    frame = session.step()
    assert [e["type"] for e in frame.events][:1] == ["reset"]
    assert np.linalg.norm(frame.q[:2]) < 0.05


def test_flags_are_followed_in_order(actor: Actor):
    session = Session(actor, seed=2)
    session.set_waypoints([(0.1, 0.0), (30.0, 0.0)])  # the first is where it stands
    frame = session.step()
    reached = [e for e in frame.events if e["type"] == "flag_reached"]
    assert [e["index"] for e in reached] == [0] and frame.flag_index == 1
    next_frame = session.step()
    plans = [e for e in next_frame.events if e["type"] == "plan"]
    assert plans and plans[-1]["flag"] == 1


def test_non_finite_states_and_falls_reset_the_character(actor: Actor):
    session = Session(actor, seed=3)
    session.step()
    session.state = session.state.replace(qd=session.state.qd.at[6].set(jnp.nan))
    frame = session.step()
    assert any(e["type"] == "reset" and "non-finite" in e["reason"] for e in frame.events)
    assert np.all(np.isfinite(frame.q)) and np.all(np.isfinite(frame.link_pos))
    lying = Session(Actor(actor.planner, actor.tracker, replace(FAST, fall_frames=1)), seed=4)
    lying.step()
    q = lying.state.q.at[2].set(0.15).at[3:7].set(jnp.array([0.7071, 0.0, 0.7071, 0.0]))
    lying.state = lying.state.replace(q=q)
    events = [e["type"] for _ in range(3) for e in lying.step().events]
    assert "fell" in events


def test_background_planning_joins_at_the_elapsed_frame(actor: Actor):
    """With a planner pool the character stands by (unsimulated) for its first plan, then
    walks on while the next plans are sampled in the background (joins by elapsed time
    are not repeatable, so a fall and a second stand-by may come in the 60 frames)."""
    with ThreadPoolExecutor(1) as pool:
        session = Session(actor, seed=5, instruction="a person walks forward",
                          planner_pool=pool)
        frames = [session.step()]
        deadline = time.monotonic() + 120
        while session.plan is None and time.monotonic() < deadline:
            frames.append(session.step())
        waiting = len(frames) - 1
        frames += [session.step() for _ in range(60)]
    plans = [e for f in frames for e in f.events if e["type"] == "plan"]
    assert len(plans) >= 2
    assert not any(f.simulated for f in frames[:waiting])
    assert frames[waiting].simulated  # the first plan's first frame (a fall may stand by again)
    assert [f.index for f in frames] == list(range(1, len(frames) + 1))
    assert all(np.all(np.isfinite(f.q)) for f in frames)


def test_the_box_is_simulated_from_a_push_until_it_has_landed(actor: Actor):
    """Characters are simulated without the box (a cheaper step) except after a push, until
    the box lands or `push_frames` have passed."""
    session = Session(actor, seed=9)
    session.step()
    assert not actor.has_box(session.state) and session.step().box is None
    session.push()
    frames = [session.step()]
    while actor.has_box(session.state):
        frames.append(session.step())
    assert 11 <= len(frames) <= FAST.push_frames
    start, end = frames[0].box[0], frames[10].box[0]
    assert np.linalg.norm(end - start) > 1.0  # thrown at ~5 m/s: > 1 m in 1/3 s
    # The last box frame shows it landed, unless the frames ran out first.
    assert len(frames) == FAST.push_frames or bool(has_landed(frames[-1].box[0]))
    # That frame hands the humanoid back to the box-free system, exactly as it is.
    np.testing.assert_allclose(np.asarray(session.state.q), frames[-1].q, atol=1e-6)
    assert session.step().box is None


def test_offline_rollouts_make_the_frames_single_steps_make(actor: Actor):
    """`Session.advance` runs the frames up to the next replanning point as one compiled
    rollout: the same frames, events and plans as stepping one by one."""
    one_by_one = Session(actor, seed=6, instruction="a person walks forward")
    single = [one_by_one.step() for _ in range(45)]
    chunked = Session(actor, seed=6, instruction="a person walks forward")
    frames = []
    while len(frames) < 45:
        frames.extend(chunked.advance(45 - len(frames)))
    assert [f.index for f in frames] == list(range(1, 46))
    assert [[e["type"] for e in f.events] for f in frames] == \
        [[e["type"] for e in f.events] for f in single]
    np.testing.assert_allclose(np.stack([f.q for f in frames]),
                               np.stack([f.q for f in single]), atol=2e-3)
    assert chunked.plans_made == one_by_one.plans_made >= 2


def _drifting(actor: Actor, threshold_m: float) -> Actor:
    """The test actor (same compiled functions) with drift replanning at threshold_m."""
    drifting = copy.copy(actor)
    drifting.config = replace(actor.config, drift_replan_m=threshold_m, drift_min_frames=4)
    return drifting


def _drift_frames(frames) -> list[int]:
    return [e["frame"] for f in frames for e in f.events
            if e["type"] == "planning" and e["reason"] == "drift"]


def test_a_plan_the_body_drifts_from_is_replaced_from_the_simulated_state(actor: Actor):
    """drift_replan_m: once a plan has run drift_min_frames and the body error against it
    exceeds the threshold, the next plan is sampled from the simulated state and takes over
    at its first frame; the chunked offline rollout stops at that frame, so it makes the
    frames single steps make. A threshold the body never reaches changes nothing."""
    drifting = _drifting(actor, 0.02)  # every plan of a walk drifts 2 cm within 4 frames
    one_by_one = Session(drifting, seed=6, instruction="a person walks forward")
    single = [one_by_one.step() for _ in range(30)]
    drifts = _drift_frames(single)
    assert len(drifts) >= 3 and min(np.diff(drifts)) >= 4
    for frame in drifts:  # sampled from the state there, and joined there
        assert any(e["type"] == "plan" for e in single[frame].events)
    chunked = Session(drifting, seed=6, instruction="a person walks forward")
    frames = []
    while len(frames) < 30:
        frames.extend(chunked.advance(30 - len(frames)))
    assert _drift_frames(frames) == drifts
    np.testing.assert_allclose(np.stack([f.q for f in frames]),
                               np.stack([f.q for f in single]), atol=2e-3)
    steady = Session(_drifting(actor, 100.0), seed=6, instruction="a person walks forward")
    plain = Session(actor, seed=6, instruction="a person walks forward")
    for _ in range(25):
        a, b = steady.step(), plain.step()
        assert not _drift_frames([a])
        np.testing.assert_array_equal(a.q, b.q)


def test_generate_samples_plans_ahead_and_is_still_deterministic(actor: Actor):
    """/generate samples the next plan while frames simulate; it is joined where it is due,
    whatever the timing, so one seed gives one motion."""
    first = generate(actor, "a person walks forward", seconds=1.5, seed=4)
    again = generate(actor, "a person walks forward", seconds=1.5, seed=4)
    np.testing.assert_array_equal(first.q, again.q)
    assert [p["start_frame"] for p in first.plans] == [p["start_frame"] for p in again.plans]
    # Without falls, each continuation is requested lookahead_frames before its switch.
    starts = [p["start_frame"] for p in first.plans]
    if "fell" not in [e["type"] for e in first.events]:
        assert starts[1] == FAST.execute_frames - FAST.lookahead_frames


def test_offline_rollouts_stop_at_the_frame_a_flag_is_reached(actor: Actor):
    session = Session(actor, seed=8, instruction="a person walks forward")
    session.step()
    session.set_waypoints([(0.2, 0.0), (9.0, 0.0)])  # the first is within reach at once
    frames = session.advance(20)
    assert len(frames) == 1
    assert [e["index"] for e in frames[0].events if e["type"] == "flag_reached"] == [0]
    assert session.flag_index == 1


def test_the_root_assist_holds_the_character_up(actor: Actor):
    """The server's opt-in assist (`--assist-force`, `--assist-torque`): unbounded, a walk
    plan that the committed tracker falls on (issue 3 open) is followed without a fall."""
    held = Actor(actor.planner, actor.tracker,
                 replace(FAST, assist=AssistConfig(max_force=1e9, max_torque=1e9)))
    falls = {name: sum(e["type"] == "fell" for e in generate(a, "a person walks forward", 4.0,
                                                             seed=1).events)
             for name, a in (("plain", actor), ("held", held))}
    assert falls["plain"] >= 1 and falls["held"] == 0, falls


def test_collected_plans_start_where_tracking_them_starts(actor: Actor, tmp_path: Path):
    """Plans of the waypoint task for tracker training: each from its last history frame,
    the first one from the standing start, saved and read back as motions."""
    with pytest.raises(ValueError, match="seed 0"):
        collect_plans(actor, episodes=1, seed=0, progress=False)
    plans, summary = collect_plans(actor, episodes=2, seed=1, seconds=1.5, progress=False)
    again, _ = collect_plans(actor, episodes=2, seed=1, seconds=1.5, progress=False)
    assert len(plans) >= 4 and summary["falls"] >= 0  # two episodes, each replanned
    for plan, same in zip(plans, again, strict=True):
        np.testing.assert_array_equal(plan, same)  # seeded: the same plans
    # An episode's first plan starts at the standing state (its one history frame).
    np.testing.assert_allclose(plans[0][0], np.asarray(humanoid_q(actor.standing())),
                               atol=1e-5)
    # A continuation's first frame is a simulated frame of the episode: the rollout's.
    rollout = generate(actor, WAYPOINT_TEXT, 1.5,
                       [tuple(map(float, waypoint_targets(1, np.random.default_rng(1))[0]))],
                       seed=1000)
    plan = rollout.plans[1]
    np.testing.assert_allclose(plans[1][0], rollout.q[plan["start_frame"]], atol=1e-5)
    save_plans(tmp_path / "plans.npz", plans, {"plans": len(plans)})
    motions, about = load_plans(tmp_path / "plans.npz")
    assert about == {"plans": len(plans)} and [m.name for m in motions][:2] == \
        ["plan_0000", "plan_0001"]
    for motion, plan in zip(motions, plans, strict=True):
        np.testing.assert_allclose(motion.q, plan, atol=1e-6)


def test_plans_from_standing_are_the_sessions_first_plans(actor: Actor):
    """`collect_plans --from-standing`: plan k is the first plan of a session given the
    instruction with seed 1000 x seed + k, from the standing pose; `--hold-frames` is that
    pose, still."""
    text = "a person stands still"
    with pytest.raises(ValueError, match="seed 0"):
        collect_standing_plans(actor, text, 1, seed=0, progress=False)
    plans = collect_standing_plans(actor, text, 2, seed=1, progress=False)
    standing = np.asarray(humanoid_q(actor.standing()))
    for k, plan in enumerate(plans):
        session = Session(actor, seed=1000 + k, instruction=text)
        session.step()
        np.testing.assert_allclose(plan, session.plan.q, atol=1e-6)
        np.testing.assert_allclose(plan[0], standing, atol=1e-6)
    assert np.abs(plans[0] - plans[1]).max() > 1e-3  # two keys, two plans
    held = standing_pose_held(actor, 5)
    assert held.shape == (5, 35) and np.all(held == standing.astype(np.float32))


def test_the_plan_bench_tracks_the_waypoint_tasks_first_plans(actor: Actor):
    """bench.tracker_plans: its plan k is the first plan of the waypoint episode generated
    with flag k and seed + k, and trackers follow each plan from rest to its end."""
    flags = np.array([[0.3, 0.0], [2.5, -2.0]], np.float32)
    plans = standing_plans(actor, flags, seed=3, progress=False)
    for k, flag in enumerate(flags):
        rollout = generate(actor, WAYPOINT_TEXT, 0.5, [tuple(map(float, flag))], seed=3 + k)
        np.testing.assert_allclose(plans[k], rollout.plans[0]["q"], atol=1e-5)
    assert len(plans[1]) > len(plans[0])  # sized to the flag's distance
    # A plan that stands still is followed to its end, reaching only a flag within 0.5 m.
    still = np.repeat(plans[0][:1], 40, axis=0)
    rollout = make_rollout(actor.tracker, None)
    rows = track_plans(actor.tracker, [still, still, plans[1]],
                       np.concatenate([flags, flags[1:]]), progress=False, rollout=rollout)
    for row in rows[:2]:
        assert not row["fell"] and row["up_at_execute"] and row["execute_error_m"] < 0.05
        assert row["time_up_s"] == row["plan_s"] == 39 / 30
    assert [row["reached"] for row in rows[:2]] == [True, False]
    walk = rows[2]
    assert walk["plan_s"] == (len(plans[1]) - 1) / 30
    assert 0 < walk["time_up_s"] <= walk["plan_s"]
    assert walk["fell"] or walk["time_up_s"] == walk["plan_s"]
    summary = summarise(rows)
    assert summary["followed_to_end"] == 2 + (not walk["fell"])
    assert summary["flags_reached"] == 1 + walk["reached"]
    # Started with the plan's own velocity: a still plan's is zero, a walking one's is not.
    # Padded further by the same rollout (as the bench does for several plan sets), each
    # plan's rows are the same: what follows a plan's end is cut off.
    moving = track_plans(actor.tracker, [still, plans[1]], flags, progress=False,
                         start_speed=1.0, rollout=rollout, padded_frames=len(plans[1]) + 15)
    assert moving[0] == rows[0]
    with pytest.raises(ValueError, match="shorter than the longest plan"):
        track_plans(actor.tracker, [plans[1]], flags[:1], progress=False, rollout=rollout,
                    padded_frames=len(plans[1]) - 1)
    assert moving[1]["execute_error_m"] != walk["execute_error_m"]
    # Without a waypoint: the plan of the same key for the instruction alone.
    free = standing_plans(actor, flags[:1], seed=3, progress=False, waypoints=False)
    assert len(free[0]) == actor.config.plan_frames
    np.testing.assert_allclose(free[0][0], plans[0][0], atol=1e-6)  # from the same standing


def test_plan_choice_takes_per_flag_the_plan_the_tracker_stays_up_on_longest():
    """bench.plan_choice: flag by flag, the candidate with the longest time up, ties to the
    lower error; its summary counts the chosen rows only."""
    def row(up: float, error: float, reached: bool = False) -> dict:
        return {"time_up_s": up, "fell": up < 2.0, "up_at_execute": up >= 2.0,
                "execute_error_m": error, "reached": reached, "plan_s": 2.0}

    first = [row(1.0, 0.1), row(2.0, 0.3), row(1.5, 0.2, True)]
    second = [row(1.4, 0.5), row(2.0, 0.2), row(0.5, 0.1)]
    chosen = best_of([first, second])
    assert chosen == [second[0], second[1], first[2]]
    best = summarise(chosen)
    assert best["mean_time_up_s"] == pytest.approx((1.4 + 2.0 + 1.5) / 3)
    assert best["up_at_execute"] == 1 and best["flags_reached"] == 1
    assert best_of([first]) == first
    with pytest.raises(ValueError):
        best_of([first, second[:2]])  # every candidate set has one row per flag


def test_the_rule_bench_scores_the_candidate_each_rule_picks():
    """bench.choice_rules: per rule, the means of the picked candidates' scores; the
    session's rule takes a followed plan over a fall that ends nearer the flag."""
    decisions = [{"standing": True, "scores": [Score(10, 20, 0.5, 0.1), Score(20, 20, 0.6, 0.2),
                                              Score(15, 20, 0.2, 0.9)],
                  "plan_progress": [1.0, 2.0, 3.0]},
                 {"standing": True, "scores": [Score(20, 20, 0.3, 0.4), Score(20, 20, 0.1, 0.0),
                                              Score(5, 20, 0.4, -0.1)],
                  "plan_progress": [1.0, 2.0, 3.0]}]
    summary = summarise_rules(decisions)
    assert summary["progress only"]["plan_progress_m_mean"] == pytest.approx(2.0)  # 3, 1
    assert summary["candidate 0 (no choice)"]["progress_m_mean"] == pytest.approx(0.25)
    assert summary["up longest, then error (session 20)"]["progress_m_mean"] == pytest.approx(0.1)
    session_rule = summary["followed, then progress (the session's)"]
    assert session_rule["progress_m_mean"] == pytest.approx(0.3)
    assert session_rule["followed_fraction"] == 1.0
    assert summary["progress only"]["progress_m_mean"] == pytest.approx(0.65)
    assert summary["progress only"]["followed_fraction"] == 0.5


def test_the_waypoint_bench_counts_each_fall_in_the_plan_it_came_in():
    """bench.actor: a fall belongs to the last plan that took over before it, from standing
    (one history frame) or continuing a history."""
    def plan(start: int, history: int) -> dict:
        return {"start_frame": start, "history_frames": history}

    events = [{"type": "fell", "frame": 40}, {"type": "plan", "frame": 41},
              {"type": "fell", "frame": 130}, {"type": "fell", "frame": 200}]
    rollout = Rollout(np.zeros((1, 35)), np.zeros((1, 13, 3)), np.zeros((1, 13, 4)),
                      [plan(0, 1), plan(40, 1), plan(85, 10), plan(130, 1), plan(175, 10)],
                      [None], events)
    assert falls_in_plans(rollout) == ["standing", "continuing", "continuing"]


def test_the_waypoint_benches_set_actor_config_fields_from_their_flags():
    parser = argparse.ArgumentParser()
    add_actor_flags(parser)
    assert actor_config(parser.parse_args([])) == ActorConfig()
    args = parser.parse_args(["--drift-replan", "1.25", "--execute-frames", "30",
                              "--smooth", "2"])
    config = actor_config(args, assist=AssistConfig(max_force=5.0))
    assert (config.drift_replan_m, config.execute_frames, config.plan_smoothing_frames) == \
        (1.25, 30, 2.0)
    assert config.assist.max_force == 5.0 and config.seam_blend_frames == 30
    live = argparse.ArgumentParser()
    add_actor_flags(live, ("--drift-replan",))
    with pytest.raises(SystemExit):
        live.parse_args(["--smooth", "2"])  # only the flags asked for


def test_the_live_waypoint_bench_counts_flags_falls_and_standing_by():
    """bench.live_actor on made-up episodes: a spell is a run of frames stood by."""
    assert stand_by_spells([False, False, True, True, False, True]) == 2
    assert stand_by_spells([True, True]) == 0
    episodes = [LiveEpisode(60, 2, 300, 45, 3, 10.0), LiveEpisode(None, 1, 300, 15, 2, 10.0)]
    summary = summarise_live(episodes)
    assert summary["waypoint_success_live"] == 0.5
    assert summary["median_seconds_to_reach"] == 2.0 and summary["falls"] == 3
    assert summary["stood_by_share"] == 0.1
    assert summary["stood_by_s_per_plan"] == pytest.approx(60 / 30 / 5)
    assert summary["fps"] == 30.0


def test_choosing_among_plans_keeps_the_one_the_tracker_does_best_on(actor: Actor):
    """core.actor.plan_choice: a plan whose head is 1 m above the character's is a fall from
    the first frame (the rollout stops after `fall_frames`); a still one is followed for
    all its executed frames, and is chosen, with or without a flag. Progress is how much
    nearer the flag the pelvis ends. One candidate is taken as sampled. Taken over later,
    fewer rows are scored."""
    state = actor.standing()
    still = np.repeat(np.asarray(humanoid_q(state))[None], 30, axis=0)
    raised = still.copy()
    raised[1:, 2] += 1.0
    fall, stand = (simulated_score(actor, state, q, 1) for q in (raised, still))
    assert fall.frames_up == actor.config.fall_frames and not fall.followed
    assert fall.error_m > 0.9 and fall.progress_m == 0.0  # no flag: no progress
    assert stand.frames_up == stand.frames == actor.config.execute_frames and stand.followed
    assert stand.error_m < 0.05
    # A flag 5 m away: progress is its distance from the start less that from where the
    # pelvis ends after the fall; standing still, the pelvis only sways.
    flag = np.array([3.0, 4.0])
    targets = jax.tree.map(lambda x: x[1:1 + actor.config.execute_frames], plan_targets(raised))
    fallen_xy = actor.rollout(state, targets, 0, None)[1][-1, :2]
    towards = simulated_score(actor, state, raised, 1, flag_xy=flag)
    assert towards.progress_m == pytest.approx(5.0 - np.linalg.norm(fallen_xy - flag), abs=1e-5)
    assert towards.frames_up == fall.frames_up  # the rollout does not stop at the flag
    assert abs(simulated_score(actor, state, still, 1, flag_xy=flag).progress_m) < 0.05

    # Towards a flag: followed first, then the most progress; without: up longest, then error.
    followed, ahead, farther = Score(20, 20, 0.3, 0.1), Score(20, 20, 0.5, 0.4), Score(
        12, 20, 0.1, 2.0)
    assert sorted([farther, followed, ahead], key=lambda x: choice_key(x, True)) == [
        ahead, followed, farther]
    assert choice_key(Score(12, 20, 0.1, 0.5), True) < choice_key(Score(15, 20, 0.1, 0.2), True)
    assert sorted([ahead, farther, followed], key=lambda x: choice_key(x, False)) == [
        followed, ahead, farther]
    assert best_candidate([(20, 0.3), (20, 0.1), (15, 0.0)]) == 1

    keys = []

    def sample(key: jax.Array) -> tuple[np.ndarray, int]:
        keys.append(key)
        return (raised, still)[len(keys) - 1], len(keys) - 1

    for towards_flag in (None, flag):
        keys.clear()
        q, tag, chosen = choose_plan(actor, state, 1, sample, jax.random.PRNGKey(7), 2,
                                     flag_xy=towards_flag)
        assert (chosen, tag) == (1, 1) and q is still
        np.testing.assert_array_equal(keys[0], jax.random.PRNGKey(7))  # candidate 0: the key
    keys.clear()
    assert choose_plan(actor, state, 1, sample, jax.random.PRNGKey(7), 1)[2] == 0
    assert len(keys) == 1
    # Taken over 5 frames after its history ended: rows 6 .. execute_frames (20 with FAST).
    np.testing.assert_array_equal(executed_rows(actor, 30, 1, 5), np.arange(6, 21))
    assert simulated_score(actor, state, still, 1, 5).frames_up == 15
    assert simulated_score(actor, state, still[:5], 1, 5) == Score(0, 0, 0.0, 0.0)


def test_a_session_from_standing_executes_the_candidate_the_tracker_does_best_on(actor: Actor):
    """Session(standing_candidates=3): the first plan, from standing, is the best by
    `choice_key` towards the flag of the three plans sampled with `candidate_key`, by the
    tracker's own rollouts from the standing state; plans that continue a history are
    sampled once."""
    made = []
    session = Session(actor, seed=4, instruction=WAYPOINT_TEXT, on_plan=made.append,
                      standing_candidates=3)
    flag = np.array([2.0, 1.0])
    session.set_waypoints([tuple(flag)])
    frames = []
    while len(frames) < 45:
        frames += session.advance(45 - len(frames))
    assert len(made) >= 2
    for plan in made:
        assert plan.candidates == (3 if plan.history_frames == 1 else 1)
    events = [e for f in frames for e in f.events if e["type"] == "plan"]
    assert events[0]["candidates"] == 3 and "candidates" not in events[1]
    history = np.asarray(humanoid_q(actor.standing()))[None]
    plans = [sample_plan(actor, WAYPOINT_TEXT, history, flag,
                         candidate_key(first_plan_key(4), j))[0] for j in range(3)]
    keys = [choice_key(simulated_score(actor, actor.standing(), q, 1, flag_xy=flag), True)
            for q in plans]
    expected = min(range(3), key=lambda j: keys[j])
    assert made[0].candidate == expected == events[0]["candidate"]
    np.testing.assert_allclose(made[0].q, plans[expected], atol=1e-6)
    with pytest.raises(ValueError, match="standing_candidates"):
        Session(actor, standing_candidates=0)


def test_a_live_session_stands_by_while_its_plan_from_standing_is_chosen(actor: Actor):
    """Stepped live (`step`, a planner pool), a session choosing among 2 plans from standing
    streams its standing pose unsimulated until the plan is there, and the plan takes over
    at its first frame: the plan and the first simulated frame are the ones a session
    planning synchronously makes."""
    flag = (2.0, 1.0)
    made, reference = [], []
    gate = threading.Event()
    with ThreadPoolExecutor(1) as pool:
        session = Session(actor, seed=4, instruction=WAYPOINT_TEXT, planner_pool=pool,
                          standing_candidates=2, on_plan=made.append)
        session.set_waypoints([flag])
        pool.submit(gate.wait)  # the planner is busy: the plan cannot come yet
        standing = session.q.copy()
        frames = [session.step() for _ in range(8)]
        assert session.standing_by and session.simulated_frames == 0
        assert [f.index for f in frames] == list(range(1, 9))
        assert not any(f.simulated for f in frames)
        assert all(np.array_equal(f.q, standing) for f in frames)
        assert frames[0].events[0]["type"] == "planning"
        gate.set()
        deadline = time.monotonic() + 120
        while not made and time.monotonic() < deadline:
            frames.append(session.step())
    assert frames[-1].simulated and session.simulated_frames == 1
    assert session.plan_cursor == 1  # the plan's first frame after its history
    synchronous = Session(actor, seed=4, instruction=WAYPOINT_TEXT, standing_candidates=2,
                          on_plan=reference.append)
    synchronous.set_waypoints([flag])
    first = synchronous.step()
    assert made[0].candidates == 2 and made[0].candidate == reference[0].candidate
    np.testing.assert_allclose(made[0].q, reference[0].q, atol=1e-6)
    np.testing.assert_allclose(frames[-1].q, first.q, atol=1e-5)


def test_a_session_chooses_a_continuation_from_the_state_it_will_take_over_from(
        actor: Actor):
    """Session(continuation_candidates=2) with a planner pool: the plan requested
    `lookahead_frames` before the switch is scored from the state the current plan's
    remaining frames are simulated ahead to, and that is the state the session is in when
    the plan takes over (`elapsed` frames later). Without the option nothing is simulated."""
    chosen_from = []

    def recording(actor, state, history_frames, sample, key, count, elapsed=0, flag_xy=None):
        chosen_from.append((state, count, elapsed))
        return choose_plan(actor, state, history_frames, sample, key, count, elapsed, flag_xy)

    joined = []
    with ThreadPoolExecutor(1) as pool:
        session = Session(actor, seed=2, planner_pool=pool, continuation_candidates=2,
                          chooser=recording,
                          on_plan=lambda plan: joined.append((plan, session.state,
                                                              session._cursor)))
        frames = []
        while len(joined) < 3 and len(frames) < 80:
            frames += session.advance(80 - len(frames))
    assert not any(e["type"] == "fell" for f in frames for e in f.events)
    (_, first_count, _), (state, count, elapsed) = chosen_from[:2]
    plan, state_at_join, cursor = joined[1]
    assert (first_count, count, elapsed) == (1, 2, actor.config.lookahead_frames)
    assert plan.history_frames == actor.config.history_frames
    assert cursor == plan.history_frames - 1 + elapsed  # taken over where it was scored
    for predicted, actual in zip(jax.tree.leaves(state), jax.tree.leaves(state_at_join),
                                 strict=True):
        np.testing.assert_allclose(np.asarray(predicted), np.asarray(actual), atol=1e-5)
    chosen_from.clear()
    plain = Session(actor, seed=2, chooser=recording)
    plain.advance(40)
    assert all(count == 1 and elapsed == 0 for _, count, elapsed in chosen_from)
    with pytest.raises(ValueError, match="continuation_candidates"):
        Session(actor, continuation_candidates=0)


def test_plan_bench_started_in_a_walks_own_state_follows_it(library: MotionLibrary,
                                                            checkpoints: Path):
    """bench.tracker_plans --start-speed 1 on the pinned walk instead of the planner's
    plans: started in the clip's own pose and velocity the walk specialist follows it, as
    bench.slow_starts has it; started at rest in the same pose it falls within 1.5 s."""
    from core.data.foot_contact import pin_feet

    cycle = library.motion("walk").num_frames
    clip = pin_feet(library.motion("walk", (cycle + 91) / 30.0))
    plans = [np.asarray(clip.q[s: s + 91], np.float32) for s in (0, cycle // 8)]
    flags = np.zeros((2, 2), np.float32)
    tracker = load_tracker(checkpoints / "walk_specialist")
    rollout = make_rollout(tracker, None)
    moving = track_plans(tracker, plans, flags, progress=False, start_speed=1.0,
                         rollout=rollout)
    resting = track_plans(tracker, plans, flags, progress=False, rollout=rollout)
    assert all(not row["fell"] for row in moving)  # 3 s, no fall
    assert all(row["fell"] and row["time_up_s"] < 1.5 for row in resting)


def test_plan_bench_measures_and_pins_the_plans_sliding_feet(library: MotionLibrary):
    """bench.tracker_plans --pin-feet: two walk pieces of different lengths as plans. Their
    right stance ankle slides (the capture's, docs/tracker.md session 12); pinned, it holds,
    each plan keeps its length and dtype, and only the leg hinges change."""
    walk = library.motion("walk", 3.0).q.astype(np.float32)
    plans = [walk[:90], walk[:60]]
    assert planted_sliding(plans)["right_foot_planted_m_s"] > 0.03
    pinned = with_pinned_feet(plans, progress=False)
    assert [len(q) for q in pinned] == [90, 60] and all(q.dtype == np.float32 for q in pinned)
    sliding = planted_sliding(pinned)
    assert sliding["right_foot_planted_m_s"] < 0.01 and sliding["left_foot_planted_m_s"] < 0.01
    for before, after in zip(plans, pinned, strict=True):
        np.testing.assert_array_equal(after[:, :7], before[:, :7])  # root untouched
        assert np.abs(after - before).max() > 0.01  # the legs did move


def test_after_a_push_the_arbiter_tracks_the_plan_the_tracker_would(actor: Actor):
    """With candidates, the frames simulated with the box are the look-ahead arbiter's: it
    follows the same plan frames as the tracker alone (two copies of the tracker as
    candidates make the tracker's own frames), compares them at every choice (`hold`
    frames apart, trigger 0) and reports each comparison; without the box it is idle."""
    arbiter = ArbiterConfig(horizon=5, hold=3, trigger_error_m=0.0)
    config = replace(FAST, arbiter=arbiter)
    twice = Candidates([actor.tracker, actor.tracker])
    arbitrated = Session(Actor(actor.planner, actor.tracker, config, twice), seed=11,
                         instruction="a person walks forward")
    alone = Session(actor, seed=11, instruction="a person walks forward")
    frames = {}
    for name, session in (("arbitrated", arbitrated), ("alone", alone)):
        frames[name] = [session.step() for _ in range(8)]
        session.push()
        frames[name] += [session.step() for _ in range(FAST.push_frames + 5)]
    for mine, theirs in zip(frames["arbitrated"], frames["alone"], strict=True):
        np.testing.assert_allclose(mine.q, theirs.q, atol=2e-3)
        assert (mine.box is None) == (theirs.box is None)
    looked = [i for i, f in enumerate(frames["arbitrated"])
              for e in f.events if e["type"] == "look_ahead"]
    boxed = [i for i, f in enumerate(frames["arbitrated"]) if f.box is not None]
    assert looked == boxed[::arbiter.hold]  # at the box's first frame, then every `hold`
    assert not any(e["type"] == "look_ahead" for f in frames["alone"] for e in f.events)
    with pytest.raises(ValueError, match="root assist"):
        Actor(actor.planner, actor.tracker,
              replace(FAST, assist=AssistConfig(max_force=100.0)), twice)
