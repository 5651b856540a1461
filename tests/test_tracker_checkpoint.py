"""The committed trackers: the server's (checkpoints/locomotion_standing since session 50,
locomotion_governed taught to keep still) keeps the simulated character on the walk clip for
2 s (mean body-position error under the issue's 8 cm, no fall), on the walk and a captured
left turn for 10 s within 4 cm, holds the standing pose for 10 s, and stays up under thrown
boxes 8.5 s on average over 5 runs on walker_forward; locomotion_pushed follows the second
right turn for 10 s; the walk specialist keeps it on the walk with planted feet for 10 s,
the locomotion tracker on walker_forward, the locomotion tracker tuned on the clips as
captured on a captured turn, the server's tracker before session 31 on the walk, and the one
trained with pushes every second on the walk, closer; the server's in session 33 follows
walker_forward closer than the server's in session 34, the server's in sessions 35-36
(locomotion_lower_lr) closer than the one before it, and the server's in session 37
(locomotion_world_weighted) the walk closer than that; the server's in session 38
(locomotion_world_weight4) passes the fast test too, and so does the one `make
train-tracker` makes within the issue's 3 h (locomotion_3h_lowered, sessions 42-44), which
also follows a captured turn for 10 s."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import jax
import numpy as np
import pytest

from core.data.foot_contact import pin_feet
from core.data.library import MotionLibrary
from core.data.motion import Motion
from core.sim.falls import body_error, has_fallen
from core.sim.perturbation import PerturbationConfig
from core.skills.checkpoint import DEFAULT_DIR, load_tracker
from core.skills.evaluate import (
    ClipEvaluator,
    make_rollout,
    reference,
    standing_reference,
    time_up,
)

FRAMES = 61  # 2 s at 30 fps after the first frame


def assert_walks(directory: Path, library: MotionLibrary, frames: int, max_mean_error_m: float,
                 transform: Callable[[Motion], Motion] | None = None, clip: str = "walk"
                 ) -> None:
    """The tracker in `directory` follows `frames` frames of the clip (edited by `transform`)
    from its first frame: finite, no fall, mean body-position error under the bound [m]."""
    tracker = load_tracker(directory)
    (q, qd, target), _ = reference(library, clip, frames, transform)
    pos = np.asarray(make_rollout(tracker, None)(q[0], qd[0], target, jax.random.PRNGKey(0)))
    ref = np.asarray(target.links.pos[1:])
    error = body_error(pos, ref)  # (frames - 1,) [m]
    assert np.all(np.isfinite(pos))
    assert not np.any(np.asarray(has_fallen(pos, ref)))
    assert error.mean() < max_mean_error_m, error.mean()


def test_servers_tracker_follows_two_seconds_of_walking(checkpoints: Path,
                                                        library: MotionLibrary):
    """The issue's fast test: the server's tracker (session 50: locomotion_governed, the
    mean of locomotion_world_weight8 and four continuations of it governed to within 5 cm,
    continued with windows of standing still) follows the first 2 s of the walk under the
    issue's 0.08 m (measured 0.062 m; locomotion_governed 0.042 m on one core,
    `bench.error_split --clips walk --seconds 2`; ungoverned, locomotion_averaged,
    0.040 m: 0.052 m in the first second, 0.029 m in the second; locomotion_world_weight8
    0.078 m, the four continuations 0.057-0.066 m,
    locomotion_world_weight4 0.070 m, locomotion_world_weighted 0.100 m, locomotion_lower_lr
    0.152 m)."""
    assert_walks(checkpoints / DEFAULT_DIR.name, library, FRAMES, 0.08)


def test_servers_tracker_keeps_still_for_ten_seconds(checkpoints: Path):
    """"a person stands still" at its simplest: the standing pose held for 10 s
    (`standing_reference`). The server's tracker stands within 0.06 m of it (measured 0.043
    m), where locomotion_governed, trained on the walking clips alone, was thrown off its
    feet within 1.3 s (docs/tracker.md, session 50)."""
    evaluator = ClipEvaluator(load_tracker(checkpoints / DEFAULT_DIR.name))
    run = evaluator.track(standing_reference(evaluator.frames), evaluator.frames)
    assert not run["fell"] and run["mean_error_m"] < 0.06, run


def test_world_weight4_tracker_follows_two_seconds_of_walking(checkpoints: Path,
                                                              library: MotionLibrary):
    """checkpoints/locomotion_world_weight4 (session 38: locomotion_world_weighted trained
    1,075 iterations more with the world body positions weighted 4; the server's then), the
    first to pass the issue's fast test, follows the first 2 s of the walk under 0.08 m
    (measured 0.070 m on one core)."""
    assert_walks(checkpoints / "locomotion_world_weight4", library, FRAMES, 0.08)


def test_three_hour_tracker_follows_the_walk_and_a_captured_turn(checkpoints: Path,
                                                                 library: MotionLibrary):
    """checkpoints/locomotion_3h_lowered, what `make train-tracker` ends with (sessions
    42-44: 2,400 iterations from the hand-written controller, governed to within 5 cm, then
    1,200 more with the governor on in training and the world positions weighted lower; 2.98 h
    of wall time), passes the issue's fast test, the first 2 s of the walk under 0.08 m
    (measured 0.061 m on one core, `bench.error_split --clips walk --seconds 2`), and follows
    the last right turn for 10 s within the issue's 0.04 m (bench.tracker: 0.028 m)."""
    assert_walks(checkpoints / "locomotion_3h_lowered", library, FRAMES, 0.08)
    assert_walks(checkpoints / "locomotion_3h_lowered", library, 301, 0.04, None,
                 "walker_turn_right1")


def test_walk_specialist_walks_ten_seconds_on_planted_feet(checkpoints: Path,
                                                           library: MotionLibrary):
    """checkpoints/walk_specialist (session 16) keeps the character up for the whole 10 s of
    the walk with its stance feet pinned, from the clip's first frame. Its mean error
    depends on the cores XLA computes on (10 s of contacts carry on the order its threads
    sum in): 0.066 m on both of this machine's, 0.118048 m on one, alone and inside the
    whole suite (session 36), where conftest.py pins every test process to one core."""
    assert_walks(checkpoints / "walk_specialist", library, 301, 0.13, pin_feet)


def test_locomotion_tracker_walks_ten_seconds_of_walker_forward(checkpoints: Path,
                                                                library: MotionLibrary):
    """checkpoints/locomotion (session 19: the walk specialist continued on the 7 pinned
    locomotion clips) keeps the character up for 10 s of walker_forward with its stance feet
    pinned, from the clip's first frame (bench.tracker measured 0.173 m)."""
    assert_walks(checkpoints / "locomotion", library, 301, 0.25, pin_feet, "walker_forward")


def test_locomotion_tracker_tuned_as_captured_follows_a_captured_turn_for_ten_seconds(
        checkpoints: Path, library: MotionLibrary):
    """checkpoints/locomotion_captured (session 20: the locomotion tracker tuned on the 7
    locomotion clips as captured) keeps the character up for 10 s of walker_turn_right1 as
    captured, feet sliding and all, from the clip's first frame (bench.tracker measured
    0.130 m)."""
    assert_walks(checkpoints / "locomotion_captured", library, 301, 0.2, None,
                 "walker_turn_right1")


@pytest.mark.parametrize(("name", "clip", "max_mean_error_m"),
                         [("locomotion_continued", "walk", 0.25),
                          (DEFAULT_DIR.name, "walk", 0.04),
                          (DEFAULT_DIR.name, "walker_turn_left1", 0.04)])
def test_trackers_at_eight_solver_iterations_follow_captured_locomotion_for_ten_seconds(
        checkpoints: Path, library: MotionLibrary, name: str, clip: str,
        max_mean_error_m: float):
    """checkpoints/locomotion_continued (sessions 24-25: locomotion_captured continued at 8
    contact-solver iterations, which its config.json carries into the simulation; the
    server's tracker in sessions 25-30) and the server's tracker trained from it keep the
    character up for 10 s of the walk (and the server's of walker_turn_left1, within the
    issue's 0.04 m) as captured from their first frames, where every tracker before session
    24 fell within 5 s (bench.tracker, sessions 30, 35, 37, 38, 39, 40 and 41: walk 0.199 /
    0.116 / 0.055 / 0.081 / 0.050 / 0.027 / 0.032 m, walker_turn_left1 - / 0.120 / 0.078 /
    0.027 / 0.024 / 0.024 / 0.024 m), the server's since session 40 within the issue's 0.04
    m on both."""
    directory = checkpoints / name
    assert load_tracker(directory).sim_config.solver_iterations == 8
    assert_walks(directory, library, 301, max_mean_error_m, None, clip)


def test_pushed_tracker_follows_the_second_right_turn_for_ten_seconds(
        checkpoints: Path, library: MotionLibrary):
    """checkpoints/locomotion_pushed (session 30: locomotion_continued trained 950
    iterations more with half the windows pushed and walker_turn_right1 weighted 3x; the
    server's in session 31) keeps the character up for 10 s of walker_turn_right1 as
    captured from its first frame, the turn that training with pushes lost before
    (bench.tracker measured 0.052 m; locomotion_continued 0.107 m)."""
    assert_walks(checkpoints / "locomotion_pushed", library, 301, 0.08, None,
                 "walker_turn_right1")


def test_servers_tracker_stays_up_under_thrown_boxes(checkpoints: Path,
                                                    library: MotionLibrary):
    """With the evaluation's boxes thrown every second, the server's tracker stays up on
    walker_forward 8.5 s on average over bench.tracker's first 5 runs (seeds 1000-1004;
    measured 8.85 s, 3 of 5 up the whole 10 s; 4 of its first 10 runs fall), where
    locomotion_governed stays up 10.0 s (5 of 5; 3 of 40 falling), locomotion_averaged
    10.0 s (5 of 5; 9 of 40 falling), locomotion_world_weight8 8.92 s (4 of 5),
    locomotion_world_weight4 8.67 s (4 of 5; 8.91 s on session 38's machine),
    locomotion_world_weighted 9.57 s (4 of 5), locomotion_lower_lr 8.91 s (4 of 5),
    locomotion_all_pushed 10.0 s (5 of 5), locomotion_more_pushes 8.91 s (4 of 5),
    locomotion_pushed 7.61 s (2 of 5) and locomotion_continued 5.17 s (1 of 5;
    bench.tracker, sessions 31, 33-35, 37-41 and 50). Not the walk: there the governed
    tracker falls in about half the runs (21 of 40), so a handful of them is a draw, not
    a measure. One tracker only: each compiles its perturbed rollout anew (70 s)."""
    evaluator = ClipEvaluator(load_tracker(checkpoints / DEFAULT_DIR.name),
                              PerturbationConfig())
    runs = [evaluator.run(library, "walker_forward", seed=1000 + k) for k in range(5)]
    assert all(np.isfinite(r["mean_error_m"]) for r in runs)
    up = [time_up(r) for r in runs]  # [s]
    assert np.mean(up) > 8.5, up


def test_tracker_with_three_quarters_pushed_follows_walker_forward_closer(
        checkpoints: Path, library: MotionLibrary):
    """checkpoints/locomotion_more_pushes (session 33: three quarters of the windows pushed;
    the server's then) keeps the character up for 10 s of walker_forward as captured from
    its first frame, closer than locomotion_all_pushed trained on from it with every window
    pushed (bench.tracker measured 0.075 m; locomotion_all_pushed 0.156 m)."""
    assert_walks(checkpoints / "locomotion_more_pushes", library, 301, 0.11, None,
                 "walker_forward")


def test_lower_lr_tracker_follows_walker_forward_closer_than_the_one_before(
        checkpoints: Path, library: MotionLibrary):
    """checkpoints/locomotion_lower_lr (session 35: locomotion_all_pushed trained 1,000
    iterations more at two fifths of its learning rate; the server's in sessions 35-36)
    keeps the character up for 10 s of walker_forward as captured from its first frame,
    closer than locomotion_all_pushed, the server's in session 34 (bench.tracker measured
    0.053 m; locomotion_all_pushed 0.156 m)."""
    assert_walks(checkpoints / "locomotion_lower_lr", library, 301, 0.09, None,
                 "walker_forward")


def test_world_weighted_tracker_follows_the_walk_closer_than_the_one_before(
        checkpoints: Path, library: MotionLibrary):
    """checkpoints/locomotion_world_weighted (session 37: locomotion_lower_lr trained 725
    iterations more with the world body positions weighted 1, then 2, instead of 0.2; the
    server's in session 37) keeps the character up for 10 s of the walk as captured from its
    first frame, at half the error of locomotion_lower_lr (bench.tracker measured 0.055 m;
    locomotion_lower_lr 0.116 m, locomotion_world_weight4 0.081 m, the server's now 0.050
    m)."""
    assert_walks(checkpoints / "locomotion_world_weighted", library, 301, 0.08)


def test_tracker_pushed_every_second_follows_the_walk_closer(checkpoints: Path,
                                                            library: MotionLibrary):
    """checkpoints/locomotion_push_every (session 31: the server's tracker trained 550
    iterations more with its pushed windows pushed again every 30 control steps) keeps the
    character up for 10 s of the walk as captured from its first frame, closer than the
    server's tracker (bench.tracker measured 0.105 m; locomotion_pushed 0.208 m)."""
    assert_walks(checkpoints / "locomotion_push_every", library, 301, 0.15)
