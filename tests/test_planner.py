"""The diffusion planner: features, denoiser masking and guidance, training, export, plan()."""

from __future__ import annotations

import math
from dataclasses import replace
from itertools import pairwise
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from core.character.kinematics import forward_kinematics
from core.checkpoint import load_json
from core.data.library import MotionLibrary
from core.planner.features import (
    FEATURE_SIZE,
    LAYOUT,
    ROOT_XY,
    CanonicalFrame,
    FeatureStats,
    canonicalize,
    decode_root,
    encode_root,
    encode_root_known,
    features_from_q,
    q_from_features,
)
from core.planner.model import Denoiser, DenoiserConfig, init_params
from core.planner.planner import (
    Planner,
    guidance_scales,
    inpainting_targets,
    path_steps,
    place_in_world,
    waypoint_pinned_frames,
)
from core.planner.schedule import Schedule, ScheduleConfig
from core.planner.train import (
    PathTerm,
    TrainConfig,
    checkpoint_params,
    export_checkpoint,
    feature_weights,
    make_validation,
    masked_mse,
    prepare_data,
    read_log,
    root_path_error,
    sequence_features,
    train,
)
from core.rotations import heading_angle
from core.text.encoder import TextEncoder

TINY = DenoiserConfig(latent=32, layers=1, heads=2, ff=64, text_tokens=16, text_latent=32,
                      text_layers=1, text_heads=2, text_ff=64)
CAPTIONS = {"walk": "a person walks forward", "run": "someone runs ahead",
            "jump": "a person jumps up", "kick": "the character kicks with the right leg",
            "punch": "a person punches", "crawl": "a person crawls on all fours"}


@pytest.fixture(scope="module")
def encoder() -> TextEncoder:
    return TextEncoder()


def moved(q: np.ndarray, xy: tuple[float, float], yaw: float) -> np.ndarray:
    """q (T, 35) turned by yaw about +z through the origin, then shifted by xy."""
    return np.asarray(CanonicalFrame(np.asarray(xy), np.asarray(yaw)).to_world(q))


def test_layout_is_contiguous_and_root_xy_first() -> None:
    blocks = sorted(LAYOUT.values(), key=lambda s: s.start)
    assert blocks[0] == ROOT_XY == slice(0, 2)
    assert all(a.stop == b.start for a, b in pairwise(blocks))
    assert blocks[-1].stop == FEATURE_SIZE


def test_features_round_trip_reproduces_link_positions(library: MotionLibrary) -> None:
    """Every clip (flips, rolls and dance_a's winding shoulders included), float32 and JAX."""
    clips = []
    for name in library.names:
        q = moved(library.motion(name).q, (1.3, -0.7), 2.5).astype(np.float32)
        canonical, _ = canonicalize(q)
        pos = forward_kinematics(canonical.astype(np.float64))[0]
        back = q_from_features(features_from_q(canonical))
        assert back.shape == q.shape and back.dtype == np.float32
        err = np.abs(forward_kinematics(back.astype(np.float64))[0] - pos).max()
        assert err < 1e-4, (name, err)
        # Unwrapped in time: no whole-turn jumps between frames.
        assert np.abs(np.diff(back[:, 7:], axis=0)).max() < math.pi, name
        clips.append(canonical)
    # The same maps inside jit (one compilation: all clips as one sequence).
    every = np.concatenate(clips)
    back_jax = jax.jit(lambda q: q_from_features(features_from_q(q)))(jnp.asarray(every))
    err = np.abs(forward_kinematics(np.asarray(back_jax, np.float64))[0]
                 - forward_kinematics(every.astype(np.float64))[0]).max()
    assert err < 1e-4


def test_canonical_start_is_at_the_origin_facing_plus_x(library: MotionLibrary) -> None:
    q = library.motion("walk").q
    world = moved(q, (2.0, -3.0), -2.2)
    canonical, frame = canonicalize(world)
    assert np.abs(canonical[0, :2]).max() < 1e-9
    assert abs(heading_angle(canonical[0, 3:7])) < 1e-9
    np.testing.assert_allclose(canonical[:, 2], world[:, 2])
    np.testing.assert_allclose(frame.to_world(canonical), world, atol=1e-9)
    # The canonical sequence does not depend on where the motion was in the world.
    np.testing.assert_allclose(canonicalize(q)[0], canonical, atol=1e-9)
    np.testing.assert_allclose(sequence_features(world), sequence_features(q), atol=1e-5)
    np.testing.assert_allclose(frame.xy_to_world(frame.xy_to_canonical(world[:, :2])),
                               world[:, :2], atol=1e-9)
    np.testing.assert_allclose(place_in_world(canonical, world[0, :3], world[0, 3:7]), world,
                               atol=1e-9)


def test_root_steps_invert_exactly_and_standing_is_zero(library: MotionLibrary) -> None:
    features = sequence_features(library.motion("walk").q[:120])
    steps = encode_root(features, "steps")
    np.testing.assert_array_equal(steps[:, 2:], features[:, 2:])
    np.testing.assert_array_equal(steps[0, ROOT_XY], features[0, ROOT_XY])
    np.testing.assert_allclose(steps[1:, ROOT_XY].sum(0), features[-1, ROOT_XY], atol=1e-5)
    np.testing.assert_allclose(decode_root(steps, "steps"), features, atol=1e-5)
    np.testing.assert_allclose(np.asarray(jax.jit(lambda f: decode_root(
        encode_root(f, "steps"), "steps"))(features)), features, atol=1e-5)
    # Walking forward is ~1 m/s along +x; standing is zero at every frame.
    assert 0.02 < np.median(steps[1:, 0]) < 0.05
    standing = np.repeat(features[:1], 30, axis=0)
    assert not encode_root(standing, "steps")[:, ROOT_XY].any()
    assert encode_root(features, "positions") is features
    with pytest.raises(ValueError, match="root encoding"):
        encode_root(features, "velocity")
    # A step is known where both of its frames' positions are.
    known = np.zeros((1, 12, FEATURE_SIZE), bool)
    known[0, :4, ROOT_XY] = known[0, 8:, ROOT_XY] = known[0, :, 50] = True
    steps_known = encode_root_known(known, "steps")
    assert steps_known[0, :, 0].tolist() == [True] * 4 + [False] * 5 + [True] * 3
    np.testing.assert_array_equal(steps_known[..., 2:], known[..., 2:])


def test_feature_stats_floor_and_round_trip() -> None:
    x = np.stack([np.linspace(0, 1, 50), np.full(50, 3.0)], axis=1)
    stats = FeatureStats.from_sequences([x[:20], x[20:]], std_floor=0.01)
    np.testing.assert_allclose(stats.mean, [0.5, 3.0], atol=1e-6)
    assert stats.std[1] == pytest.approx(0.01)
    np.testing.assert_allclose(stats.denormalize(stats.normalize(x)), x, atol=1e-5)
    again = FeatureStats.from_tensors(stats.tensors())
    np.testing.assert_array_equal(again.std, stats.std)


def _random_params(config: DenoiserConfig, seed: int = 0) -> dict:
    """Parameters of the right shapes, every leaf noise: zero-initialised layers would make
    the output trivially independent of everything."""
    shapes = jax.eval_shape(lambda key: init_params(config, key), jax.random.PRNGKey(0))
    rng = np.random.default_rng(seed)
    return jax.tree_util.tree_map(
        lambda s: jnp.asarray(0.3 * rng.standard_normal(s.shape), jnp.float32), shapes)


def _inputs(config: DenoiserConfig, batch: int = 2, seed: int = 0):
    keys = jax.random.split(jax.random.PRNGKey(seed), 3)
    x = jax.random.normal(keys[0], (batch, config.max_frames, config.feature_size))
    tokens = jax.random.normal(keys[1], (batch, config.text_tokens, config.text_input))
    token_mask = jnp.arange(config.text_tokens)[None] < jnp.array([[7], [11]])[:batch]
    frame_mask = jnp.arange(config.max_frames)[None] < jnp.array([[37], [150]])[:batch]
    t = jnp.array([10, 700])[:batch]
    return x, jnp.asarray(t), tokens, token_mask, frame_mask


def test_config_json_round_trip() -> None:
    assert DenoiserConfig.from_json(TINY.to_json()) == TINY
    with pytest.raises(ValueError, match="multiple"):
        DenoiserConfig(max_frames=195, frames_per_token=2)


def test_padding_does_not_influence_valid_outputs() -> None:
    params = _random_params(TINY)
    apply = jax.jit(Denoiser(TINY).apply)
    x, t, tokens, token_mask, frame_mask = _inputs(TINY)
    drop = jnp.zeros(2, bool)
    out = apply(params, x, t, tokens, token_mask, frame_mask, drop)
    assert out.shape == x.shape
    assert np.all(np.asarray(out)[~np.asarray(frame_mask)] == 0.0)
    # Garbage (even NaN) in padded frames and padded text tokens changes nothing.
    x2 = jnp.where(frame_mask[..., None], x, jnp.nan)
    tokens2 = jnp.where(token_mask[..., None], tokens, 1e3 * jnp.sign(tokens))
    tokens2 = tokens2.at[0, -1].set(jnp.nan)
    out2 = apply(params, x2, t, tokens2, token_mask, frame_mask, drop)
    np.testing.assert_array_equal(np.asarray(out2), np.asarray(out))
    # While valid frames do matter.
    x3 = x.at[:, 5].add(1.0)
    assert not np.allclose(apply(params, x3, t, tokens, token_mask, frame_mask, drop), out)


def test_drop_cond_makes_the_output_independent_of_the_text() -> None:
    params = _random_params(TINY)
    apply = jax.jit(Denoiser(TINY).apply)
    x, t, tokens, token_mask, frame_mask = _inputs(TINY)
    other = jax.random.normal(jax.random.PRNGKey(9), tokens.shape)
    other_mask = jnp.ones_like(token_mask)

    def run(tok: jax.Array, mask: jax.Array, drop: bool) -> np.ndarray:
        return np.asarray(apply(params, x, t, tok, mask, frame_mask, jnp.full(2, drop)))

    np.testing.assert_array_equal(run(tokens, token_mask, True), run(other, other_mask, True))
    assert not np.allclose(run(tokens, token_mask, False), run(other, other_mask, False))
    assert not np.allclose(run(tokens, token_mask, False), run(tokens, token_mask, True))


def test_waypoint_inpainting_pins_a_straight_path_and_guides_the_heading() -> None:
    target = np.array([3.0, 4.0], np.float32)  # 5 m away
    known, raw, _, _, release = inpainting_targets(1, 196, 100, None, target, 50)
    n = waypoint_pinned_frames(100)  # 25
    assert known[0, :100, ROOT_XY].all() and not known[0, 100:].any()
    np.testing.assert_array_equal(raw[0, :n, ROOT_XY], 0.0)
    np.testing.assert_array_equal(raw[0, 100 - n:100, ROOT_XY], np.broadcast_to(target, (n, 2)))
    path = raw[0, n - 1:100 - n + 1, ROOT_XY]  # from the last start frame to the first end one
    steps = np.linalg.norm(np.diff(path, axis=0), axis=1)
    np.testing.assert_allclose(steps, 5.0 / (100 - 2 * n + 1), rtol=1e-4)  # constant speed
    heading = LAYOUT["heading_cos_sin"]
    np.testing.assert_allclose(raw[0, n:100 - n, heading], np.broadcast_to([0.6, 0.8],
                                                                          (100 - 2 * n, 2)))
    assert (release[0, n:100 - n, heading] == 50).all()  # a guide, released at t < 50
    assert (release[0][known[0]] != 0).sum() == 2 * (100 - 2 * n)  # the rest is hard
    # With a history the path starts at its last frame.
    history = np.zeros((10, 35))
    history[:, 0] = np.linspace(0.0, 0.9, 10)
    history[:, 2], history[:, 3] = 0.9, 1.0
    known, raw, _, _, _ = inpainting_targets(1, 196, 100, history, target, 50)
    assert known[0, :100, ROOT_XY].all()
    step = np.linalg.norm(raw[0, 10, ROOT_XY] - raw[0, 9, ROOT_XY])
    assert step == pytest.approx(np.linalg.norm(target - [0.9, 0.0]) / (100 - n - 9), rel=1e-4)
    # Guidance leaves the path to the text-free prediction only in waypoint plans.
    scales = guidance_scales(2, 2.5, target)
    assert scales.shape == (2, 1, FEATURE_SIZE)
    assert (scales[..., ROOT_XY] == 0).all() and (scales[..., heading] == 0).all()
    assert (scales[..., 11:] == 2.5).all()
    assert (guidance_scales(2, 2.5, None) == 2.5).all()


def test_an_eased_path_starts_at_the_historys_pace_and_stops_at_the_target() -> None:
    """path_ease: the path leaves the history at its pace (at rest after a reset), eases to
    a cruise and comes to rest at the target; it still covers the distance exactly."""
    steps = path_steps(100, 3.0, 0.0, 15)
    assert steps.sum() == pytest.approx(3.0)
    assert steps[0] < 0.002 and steps[-1] < 0.002  # from rest, to rest [m per frame]
    np.testing.assert_allclose(steps[15:85], steps[50])  # one cruise between the ramps
    assert np.all(np.diff(steps[:16]) > 0) and steps[50] > 3.0 / 100
    moving = path_steps(100, 3.0, 0.04, 15)  # 1.2 m/s in the history
    assert moving[0] == pytest.approx(0.04, rel=0.02) and moving.sum() == pytest.approx(3.0)
    np.testing.assert_allclose(path_steps(100, 3.0, 0.04, 0), 0.03)  # ease 0: constant
    short = path_steps(10, 3.0, 0.0, 15)  # ramps of at most half the path each
    assert short.sum() == pytest.approx(3.0) and short[0] < short[4]
    # In the inpainted root path: a standing history's first planned steps are small.
    target = np.array([3.0, 4.0], np.float32)
    history = np.zeros((1, 35))
    history[0, 2], history[0, 3] = 0.9, 1.0
    _, raw, _, _, _ = inpainting_targets(1, 196, 100, history, target, 50, path_ease=15)
    n = waypoint_pinned_frames(100)
    path = np.linalg.norm(np.diff(raw[0, :100 - n + 1, ROOT_XY], axis=0), axis=1)
    assert path[0] < 0.002 and path[-1] < 0.002 and path.sum() == pytest.approx(5.0, rel=1e-4)
    np.testing.assert_allclose(raw[0, 100 - n:100, ROOT_XY], np.broadcast_to(target, (n, 2)))


def test_root_weight_emphasises_root_trajectory_errors() -> None:
    weights = feature_weights(10.0)
    assert weights[LAYOUT["root_xy"]].tolist() == [10.0, 10.0]
    assert weights[LAYOUT["heading_cos_sin"]].tolist() == [10.0, 10.0]
    assert weights.sum() == FEATURE_SIZE - 4 + 40
    frame_mask = jnp.array([[True, True, False]])
    target = jnp.zeros((1, 3, FEATURE_SIZE))
    root_error = target.at[:, :, 0].set(1.0)
    joint_error = target.at[:, :, 50].set(1.0)
    plain = float(masked_mse(root_error, target, frame_mask))
    # Uniform weights are the plain MSE; the padded third frame never counts.
    assert plain == pytest.approx(1.0 / FEATURE_SIZE)
    assert float(masked_mse(root_error, target, frame_mask, jnp.ones(FEATURE_SIZE))) == plain
    weighted = jnp.asarray(weights)
    assert float(masked_mse(root_error, target, frame_mask, weighted)) == pytest.approx(
        10.0 / weights.sum())
    assert float(masked_mse(joint_error, target, frame_mask, weighted)) == pytest.approx(
        1.0 / weights.sum())


def test_root_path_error_charges_drift_that_the_step_mse_barely_sees() -> None:
    frames = 100
    term = PathTerm(1.0, jnp.array([0.02, 0.0]), jnp.array([0.04, 0.02]))
    frame_mask = jnp.arange(120)[None] < frames
    target = jnp.zeros((1, 120, FEATURE_SIZE))
    # A bias of 0.1 std in every y step: 2 mm per frame, 0.2 m over the 100 frames.
    biased = target.at[:, :, 1].set(0.1)
    drift = 0.002 * np.arange(1, frames + 1)
    expected = float(np.mean(drift ** 2)) / 2  # y only, averaged over x and y
    assert float(root_path_error(biased, target, frame_mask, term)) == pytest.approx(
        expected, rel=1e-4)
    assert float(masked_mse(biased, target, frame_mask)) == pytest.approx(0.01 / FEATURE_SIZE)
    # Alternating errors cancel along the path; padded frames never count.
    wobble = target.at[:, :, 1].set(jnp.where(jnp.arange(120) % 2 == 0, 0.1, -0.1))
    assert float(root_path_error(wobble, target, frame_mask, term)) == pytest.approx(
        0.002 ** 2 / 4, rel=1e-3)
    padded = biased.at[:, frames:, :2].set(50.0)
    assert float(root_path_error(padded, target, frame_mask, term)) == pytest.approx(
        expected, rel=1e-4)


def test_tiny_training_export_and_plan(library: MotionLibrary, encoder: TextEncoder,
                                       tmp_path: Path) -> None:
    pairs = [(library.motion(name).q[:196].astype(np.float32), caption)
             for name, caption in CAPTIONS.items()]
    config = TrainConfig(iterations=40, batch=8, learning_rate=2e-3, warmup=5,
                         checkpoint_every=20, val_every=20, path_weight=1.0)
    run_dir = tmp_path / "run"
    state = train(config, TINY, run_dir, pairs=pairs, val_pairs=pairs[:2], encoder=encoder,
                  progress=False)
    assert state.iteration == 40
    # Resuming continues from the saved iteration (here with the root trajectory emphasised).
    state = train(replace(config, iterations=45, root_weight=10.0), TINY, run_dir, pairs=pairs,
                  val_pairs=pairs[:2], encoder=encoder, progress=False)
    log = read_log(run_dir)
    assert [r["iteration"] for r in log] == list(range(1, 46))
    assert all(np.isfinite(r["loss"]) for r in log)
    # The loss went down: the same fixed-noise loss before and after training.
    assert config.root_encoding == "steps"
    stats = FeatureStats.from_sequences([encode_root(sequence_features(q), "steps")
                                         for q, _ in pairs])
    data = prepare_data(pairs, stats, TINY, encoder, None, "steps")
    schedule = Schedule.from_config(ScheduleConfig())
    fixed_loss = make_validation(Denoiser(TINY), schedule, data, seed=3)
    before = float(fixed_loss(init_params(TINY, jax.random.PRNGKey(config.seed))))
    after = float(fixed_loss(state.params))
    assert after < 0.8 * before, (before, after)

    out = tmp_path / "export"
    export_checkpoint(run_dir, out, curve_png=tmp_path / "curve.png")
    assert (tmp_path / "curve.png").stat().st_size > 0
    card = (out / "card.md").read_text()
    assert "--iterations 40 --run-dir" in card and "--root-weight 10 --export" in card
    assert "1 from iteration 0, 10 from iteration 40" in card and "encoded as steps" in card
    assert "--run-dir " + str(run_dir) + " --root-encoding steps --path-weight 1`" in card
    info = load_json(out / "config.json")
    assert info["iterations"] == 45 and info["features"]["size"] == FEATURE_SIZE
    assert info["features"]["root_encoding"] == "steps"
    assert np.isfinite(info["final_loss_last_100"]) and info["final_val_loss"] is not None

    planner = Planner.load(out, encoder=encoder)  # rebuilt from the files alone
    assert planner.config == TINY
    key = jax.random.PRNGKey(0)
    plan = planner.plan("a person walks forward", 60, key, ddim_steps=4)
    assert plan.q.shape == (60, 35) and np.all(np.isfinite(plan.q))
    batch = planner.plan(["a person jumps up", "a person punches"], 50, key, ddim_steps=4,
                         guidance=1.0)
    assert batch.q.shape == (2, 50, 35) and np.all(np.isfinite(batch.q))

    # History in some world frame, plus a waypoint in its canonical frame.
    history = moved(pairs[0][0][:12], (0.4, 2.0), 1.0)
    target = np.array([1.5, -0.5], np.float32)
    plan = planner.plan("a person walks forward", 60, key, ddim_steps=4, history=history,
                        waypoint=target)
    assert plan.q.shape == (60, 35) and np.all(np.isfinite(plan.q))
    canonical_history = canonicalize(history.astype(np.float64))[0].astype(np.float32)
    np.testing.assert_array_equal(plan.q[:12], canonical_history)
    np.testing.assert_array_equal(plan.in_world()[:12], history.astype(np.float32))
    np.testing.assert_array_equal(plan.q[-15:, :2], np.broadcast_to(target, (15, 2)))
    assert np.abs(np.diff(plan.q[11:13, 7:], axis=0)).max() < math.pi  # no 2 pi jump
    # Without a history the start is pinned at the origin for the first 25% of the frames.
    plan = planner.plan("a person walks forward", 60, key, ddim_steps=4, waypoint=target)
    np.testing.assert_array_equal(plan.q[:15, :2], 0.0)
    np.testing.assert_array_equal(plan.q[-15:, :2], np.broadcast_to(target, (15, 2)))
    with pytest.raises(ValueError, match="num_frames"):
        planner.plan("a person walks", 197, key)

    # A new run can start from the export (fine-tuning, here into absolute positions): its
    # first loss is that of a trained network, and its card says where it came from.
    fresh = read_log(run_dir)[0]["loss"]
    tuned_dir = tmp_path / "tuned"
    # (pin_feet picks the corpus when no pairs are given; here it only reaches the card.)
    train(replace(config, iterations=2, root_encoding="positions", path_weight=0.0,
                  pin_feet=True), TINY, tuned_dir, pairs=pairs, encoder=encoder, init_from=out,
          progress=False)
    assert read_log(tuned_dir)[0]["loss"] < 0.8 * fresh
    export_checkpoint(tuned_dir, tmp_path / "tuned_export", curve_png=tmp_path / "c2.png")
    card = (tmp_path / "tuned_export" / "card.md").read_text()
    assert f"--init-from {out}" in card and "encoded as positions" in card
    assert "--root-encoding positions --pin-feet" in card and "stance feet pinned" in card
    tuned = Planner.load(tmp_path / "tuned_export", encoder=encoder)
    assert tuned.root_encoding == "positions"
    plan = tuned.plan("a person walks forward", 60, key, ddim_steps=4, waypoint=target)
    np.testing.assert_array_equal(plan.q[-15:, :2], np.broadcast_to(target, (15, 2)))
    with pytest.raises(ValueError, match="shape"):
        checkpoint_params(out, init_params(replace(TINY, latent=16), jax.random.PRNGKey(0)))
