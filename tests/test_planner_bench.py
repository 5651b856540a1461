"""The planner benchmark's tasks (core/eval/benchmark_tasks.py) on constructed cases, and
`Planner.plan` with one frame count per text, which the batched sampling relies on."""

from __future__ import annotations

from types import SimpleNamespace

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from core.eval.benchmark_tasks import (
    WAYPOINT_HALF_SIDE,
    batched_plans,
    caption_top_k,
    heading_alignment,
    last_free_frame,
    peak_root_speed,
    root_travel,
    summarise,
    text_motion_scores,
    waypoint_success,
    waypoint_targets,
)
from core.planner.features import FEATURE_SIZE, FeatureStats
from core.planner.model import DenoiserConfig, init_params
from core.planner.planner import Planner, waypoint_pinned_frames
from core.planner.schedule import ScheduleConfig
from core.text.encoder import TextEncoder

TEXTS = [f"caption {i}" for i in range(11)]


class RecordingPlanner:
    """Stands in for Planner: its plan writes, per row, which text, which frame, which
    waypoint and the call's key into q, and it records every call's batch and key."""

    def __init__(self) -> None:
        self.calls: list[tuple[int, tuple[int, ...]]] = []

    def plan(self, texts, num_frames, key, *, ddim_steps, guidance, waypoint=None):
        lengths = np.asarray(num_frames)
        q = np.full((len(texts), lengths.max(), 35), np.nan)
        q[..., 0] = np.array([TEXTS.index(t) for t in texts])[:, None]
        q[..., 1] = np.arange(lengths.max())
        if waypoint is not None:
            q[..., 2:4] = np.asarray(waypoint)[:, None]
        q[..., 4] = float(jax.random.uniform(key))
        self.calls.append((len(texts), tuple(int(n) for n in lengths)))
        return SimpleNamespace(q=q)


def test_batched_plans_pads_the_last_batch_and_returns_each_text_once() -> None:
    stub = RecordingPlanner()
    lengths = [5 + 3 * i for i in range(len(TEXTS))]
    waypoints = np.arange(2 * len(TEXTS), dtype=np.float32).reshape(-1, 2)
    plans = batched_plans(stub, TEXTS, lengths, jax.random.PRNGKey(0), batch=4, ddim_steps=3,
                          guidance=2.0, waypoints=waypoints, progress=False)
    # 11 texts: three calls of exactly 4 (one compiled shape), the last padded with its first.
    assert [size for size, _ in stub.calls] == [4, 4, 4]
    assert stub.calls[-1][1] == (lengths[8], lengths[9], lengths[10], lengths[8])
    assert len(plans) == len(TEXTS)
    for i, q in enumerate(plans):
        assert q.shape == (lengths[i], 35)  # cut to its own length
        np.testing.assert_array_equal(q[:, 0], i)  # its own text
        np.testing.assert_array_equal(q[:, 1], np.arange(lengths[i]))
        np.testing.assert_array_equal(q[:, 2:4], np.broadcast_to(waypoints[i], (lengths[i], 2)))
    # Each batch gets its own key.
    assert len({q[0, 4] for q in plans[::4]}) == 3
    with pytest.raises(ValueError, match="one entry per text"):
        batched_plans(stub, TEXTS, lengths[:-1], jax.random.PRNGKey(0), batch=4,
                      ddim_steps=3, guidance=2.0, progress=False)


def test_text_motion_scores_on_constructed_embeddings() -> None:
    rng = np.random.default_rng(0)
    text = rng.normal(size=(40, 8))
    text /= np.linalg.norm(text, axis=1, keepdims=True)
    # Motions equal to their captions: perfect retrieval, zero distance, zero FID.
    perfect = text_motion_scores(text, text, text, np.random.default_rng(1), 40)
    assert perfect["top1"] == perfect["top3"] == 1.0
    assert perfect["mm_dist"] == pytest.approx(0.0, abs=1e-6)
    assert perfect["fid"] == pytest.approx(0.0, abs=1e-6)
    assert perfect["diversity"] > 0.5
    # The same motions given to the wrong captions (a cyclic shift): the set, and so FID, is
    # unchanged (diversity only draws other pairs), but retrieval fails and matched pairs
    # are far apart.
    shifted = text_motion_scores(text, np.roll(text, 1, axis=0), text,
                                 np.random.default_rng(1), 40)
    assert shifted["top1"] < 0.1 and shifted["top3"] < 0.3
    assert shifted["mm_dist"] > 0.5
    assert shifted["fid"] == pytest.approx(0.0, abs=1e-6)
    assert shifted["diversity"] == pytest.approx(perfect["diversity"], rel=0.3)
    summary = summarise([perfect, shifted])
    assert summary["top1"].values == (1.0, shifted["top1"])
    assert summary["top1"].mean == pytest.approx((1.0 + shifted["top1"]) / 2)
    assert summary["top1"].half_width > 0.5 and summary["fid"].half_width < 1e-6


def test_waypoint_targets_fill_the_square_reproducibly() -> None:
    targets = waypoint_targets(2000, np.random.default_rng(3))
    assert targets.shape == (2000, 2)
    assert np.abs(targets).max() <= WAYPOINT_HALF_SIDE
    assert np.abs(targets).max() > 0.95 * WAYPOINT_HALF_SIDE  # reaches the corners' sides
    np.testing.assert_allclose(targets.mean(0), 0.0, atol=0.15)
    np.testing.assert_array_equal(targets, waypoint_targets(2000, np.random.default_rng(3)))


def test_waypoint_success_at_the_final_and_the_last_free_frame() -> None:
    frames = 100
    free = last_free_frame(frames)
    assert free == frames - waypoint_pinned_frames(frames) - 1 == 74
    # Plan 0 walks to (2, 1) at a steady 0.8 m/s; plan 1 stands at the origin and then
    # jumps onto the pinned frames at (2, 1).
    q = np.zeros((2, frames, 35))
    q[0, :, :2] = np.linspace(0, 1, frames)[:, None] * [2.0, 1.0]
    q[1, free + 1:, :2] = [2.0, 1.0]
    near, far = np.array([[2.3, 1.1], [2.3, 1.1]]), np.array([[2.6, 1.0], [2.6, 1.0]])
    np.testing.assert_array_equal(waypoint_success(q, near), [True, True])
    np.testing.assert_array_equal(waypoint_success(q, far), [False, False])
    # At the last free frame the walker is 25/99 of its 2.24 m path (0.56 m) short of
    # (2, 1); the jumper is still 2.24 m away.
    target = np.array([[2.0, 1.0], [2.0, 1.0]])
    np.testing.assert_array_equal(waypoint_success(q, target, free), [False, False])
    np.testing.assert_array_equal(waypoint_success(q, target, free, radius=0.6), [True, False])
    speed = peak_root_speed(q)
    np.testing.assert_allclose(speed[0], np.hypot(2.0, 1.0) / (frames - 1) * 30.0, rtol=1e-9)
    np.testing.assert_allclose(speed[1], np.hypot(2.0, 1.0) * 30.0, rtol=1e-9)


def test_root_travel_is_net_and_farthest_distance_from_the_start() -> None:
    q = np.zeros((2, 30, 35))
    q[0, :, 0] = 5.0 + np.arange(30) * 0.04  # walks 1.16 m along +x from x = 5
    q[1, :15, 1] = np.arange(15) * 0.02  # wanders 0.28 m along +y and comes back
    q[1, 15:, 1] = q[1, 14, 1] - np.arange(15) * 0.02
    net, farthest = root_travel(q)
    np.testing.assert_allclose(net, [1.16, 0.0], atol=1e-9)
    np.testing.assert_allclose(farthest, [1.16, 0.28], atol=1e-9)


def test_heading_alignment_tells_forward_sideways_and_backwards() -> None:
    q = np.zeros((3, 20, 35))
    q[:, :, 3] = 1.0  # all face +x
    q[0, :, 0] = np.arange(20) * 0.04  # walks forward
    q[1, :, 1] = np.arange(20) * 0.04  # sidesteps
    q[2, :, 0] = -np.arange(20) * 0.04  # backs up
    cos = heading_alignment(q, 2, 18).reshape(3, -1)
    np.testing.assert_allclose(cos, np.array([1.0, 0.0, -1.0])[:, None] * np.ones((3, 16)),
                               atol=1e-9)
    q[0, 5:, 0] = q[0, 5, 0]  # standing still from frame 5: not counted
    assert heading_alignment(q[:1], 2, 18).shape == (3,)


def test_caption_top_k_ranks_one_caption_among_distractors() -> None:
    rng = np.random.default_rng(0)
    caption = np.array([1.0, 0.0, 0.0])
    distractors = rng.normal(size=(64, 3)) * 0.1 + [0.0, 1.0, 0.0]
    near = np.tile(caption, (10, 1)) + rng.normal(size=(10, 3)) * 0.01
    far = np.tile([0.0, 1.0, 0.0], (10, 1))
    assert caption_top_k(near, caption, distractors, rng) == 1.0
    assert caption_top_k(far, caption, distractors, rng) == 0.0


TINY = DenoiserConfig(latent=32, layers=1, heads=2, ff=64, text_tokens=16, text_latent=32,
                      text_layers=1, text_heads=2, text_ff=64, max_frames=64)


@pytest.fixture(scope="module")
def tiny_planner() -> Planner:
    """An untrained tiny planner with noise weights (zero-initialised layers would make its
    output independent of the text and the frame mask)."""
    shapes = jax.eval_shape(lambda key: init_params(TINY, key), jax.random.PRNGKey(0))
    rng = np.random.default_rng(0)
    params = jax.tree_util.tree_map(
        lambda s: jnp.asarray(0.3 * rng.standard_normal(s.shape), jnp.float32), shapes)
    stats = FeatureStats(np.zeros(FEATURE_SIZE, np.float32), np.ones(FEATURE_SIZE, np.float32))
    return Planner(TINY, ScheduleConfig(), params, stats, TextEncoder())


def test_plan_with_one_length_per_text_matches_plans_of_each_length(
        tiny_planner: Planner) -> None:
    texts, key = ["a person walks forward", "a person jumps up"], jax.random.PRNGKey(4)
    target = np.array([[1.0, -0.5], [-2.0, 0.3]], np.float32)

    def plan(lengths):
        return tiny_planner.plan(texts, lengths, key, ddim_steps=3, waypoint=target).q

    mixed, short, long = plan([30, 60]), plan(30), plan(60)
    assert mixed.shape == (2, 60, 35) and short.shape == (2, 30, 35)
    # Row i of the mixed batch is what a batch of row i's length gives it.
    np.testing.assert_allclose(mixed[0, :30], short[0], atol=1e-5)
    np.testing.assert_allclose(mixed[1], long[1], atol=1e-5)
    assert not np.allclose(long[0, :30], short[0], atol=1e-3)  # the length does matter
    # Each row's waypoint frames are pinned at its own end.
    np.testing.assert_array_equal(mixed[0, 30 - 8:30, :2], np.broadcast_to(target[0], (8, 2)))
    np.testing.assert_array_equal(mixed[1, 60 - 15:, :2], np.broadcast_to(target[1], (15, 2)))
    with pytest.raises(ValueError, match="num_frames"):
        tiny_planner.plan(texts, [30, 65], key, ddim_steps=3)
    with pytest.raises(ValueError, match="one text"):
        tiny_planner.plan(texts[0], [30], key, ddim_steps=3)
