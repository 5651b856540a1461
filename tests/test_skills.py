"""The skill CVAE and its training through physics."""

from __future__ import annotations

import json
from dataclasses import asdict, replace

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from core.checkpoint import load_json, save_json
from core.data.library import MotionLibrary
from core.rotations import quat_mul, quat_rotate, yaw_quat
from core.sim.simulator import SimConfig, humanoid_q, humanoid_qd, init, load_system
from core.skills.checkpoint import (
    SIM_FLAGS,
    SKILL_FLAGS,
    TRAIN_FLAGS,
    _data_line,
    command_flags,
    export_checkpoint,
    load_tracker,
)
from core.skills.model import SkillConfig, SkillCVAE, kl_to_standard_normal, reparameterize
from core.skills.observation import STATE_SIZE, LinkState, observe
from core.skills.push_schedule import (
    is_push,
    make_push,
    push_step,
    strike_timed_push_step,
    tracking_share,
)
from core.skills.references import (
    after_foot_strikes,
    build_bank,
    load_plans,
    make_start_sampler,
    normalizer_from_bank,
    window_starts,
)
from core.skills.train import init_params, make_optimizer, train
from core.skills.train_config import TrainConfig, argument_parser
from core.skills.warm_start import warm_start
from core.skills.window_loss import (
    balance_error,
    make_lead_in,
    make_rollout_loss,
    pose_error,
    slow_start,
)

TINY_SKILL = SkillConfig(hidden=(32, 32), latent=8)
FAST_SIM = SimConfig(substeps=4)



def saved_progress(train: TrainConfig, skill: SkillConfig | None = None,
                   sim: SimConfig | None = None) -> dict:
    """A run's progress.json as `command_flags` and `_data_line` read it (tuples as lists,
    the way JSON stores them)."""
    return {"train": json.loads(json.dumps(asdict(train))),
            "skill": asdict(skill or SkillConfig()), "sim": asdict(sim or SimConfig()),
            "library_hash": "0123", "iteration": 10}

def test_kl_matches_the_closed_form_and_a_monte_carlo_estimate():
    mean = jnp.array([0.3, -1.2, 0.0])
    log_var = jnp.array([0.2, -0.5, 0.0])
    var = jnp.exp(log_var)
    expected = 0.5 * jnp.sum(var + mean**2 - 1 - log_var)
    assert float(kl_to_standard_normal(mean, log_var)) == pytest.approx(float(expected))
    z = reparameterize(jax.random.PRNGKey(0), jnp.broadcast_to(mean, (200_000, 3)),
                       jnp.broadcast_to(log_var, (200_000, 3)))
    np.testing.assert_allclose(np.asarray(z.mean(0)), np.asarray(mean), atol=0.01)
    np.testing.assert_allclose(np.asarray(z.var(0)), np.asarray(var), rtol=0.02)
    # KL = E_q[log q - log p], estimated from the samples.
    log_q = -0.5 * jnp.sum((z - mean) ** 2 / var + log_var, axis=-1)
    log_p = -0.5 * jnp.sum(z**2, axis=-1)
    assert float(jnp.mean(log_q - log_p)) == pytest.approx(float(expected), abs=0.02)
    assert float(kl_to_standard_normal(jnp.zeros(5), jnp.zeros(5))) == 0.0


def test_observation_is_invariant_to_the_heading_frame(library: MotionLibrary):
    walk = library.motion("walk")
    state = LinkState(*(jnp.asarray(x[5], jnp.float32) for x in (
        walk.link_pos, walk.link_rot, walk.link_vel, walk.link_ang_vel)))
    target = LinkState(*(jnp.asarray(x[6], jnp.float32) for x in (
        walk.link_pos, walk.link_rot, walk.link_vel, walk.link_ang_vel)))
    # Move and turn the whole world: the observation must not change.
    spin = jnp.asarray(yaw_quat(np.array(1.1)), jnp.float32)
    shift = jnp.array([3.0, -2.0, 0.0])

    def moved(s: LinkState) -> LinkState:
        r = jnp.broadcast_to(spin, s.rot.shape)
        return LinkState(quat_rotate(r, s.pos) + shift, quat_mul(r, s.rot),
                         quat_rotate(r, s.vel), quat_rotate(r, s.ang))

    a = observe(state, target)
    b = observe(moved(state), moved(target))
    assert a[0].shape == (STATE_SIZE,)
    np.testing.assert_allclose(np.asarray(a[0]), np.asarray(b[0]), atol=1e-4)
    np.testing.assert_allclose(np.asarray(a[1]), np.asarray(b[1]), atol=1e-4)


def test_balance_error_is_height_drop_plus_tilt_of_the_pelvis_up_axis():
    rng = np.random.default_rng(0)
    ref = LinkState(jnp.asarray(rng.normal(size=(13, 3))),
                    jnp.tile(jnp.array([1.0, 0.0, 0.0, 0.0]), (13, 1)),
                    jnp.zeros((13, 3)), jnp.zeros((13, 3)))
    assert float(balance_error(ref, ref)) == pytest.approx(0.0, abs=2e-3)
    # Pelvis and head 0.3 m lower, the pelvis tipped 90 degrees about x: up axes sqrt(2) apart.
    tipped = jnp.array([np.cos(np.pi / 4), np.sin(np.pi / 4), 0.0, 0.0])
    sim = ref._replace(pos=ref.pos.at[(0, 2), 2].add(-0.3), rot=ref.rot.at[0].set(tipped))
    assert float(balance_error(sim, ref)) == pytest.approx(0.3 + np.sqrt(2), abs=1e-3)
    # Other links and the heading do not count.
    spun = ref._replace(pos=ref.pos.at[5].add(1.0), rot=ref.rot.at[0].set(yaw_quat(1.0)))
    assert float(balance_error(spun, ref)) == pytest.approx(0.0, abs=2e-3)


def test_pose_error_ignores_where_the_body_is_and_which_way_it_faces(library: MotionLibrary):
    walk = library.motion("walk")

    def frame(k: int) -> LinkState:
        return LinkState(*(jnp.asarray(x[k], jnp.float32) for x in (
            walk.link_pos, walk.link_rot, walk.link_vel, walk.link_ang_vel)))

    ref = frame(10)
    spin = jnp.asarray(yaw_quat(np.array(2.0)), jnp.float32)
    r = jnp.broadcast_to(spin, ref.rot.shape)
    elsewhere = ref._replace(pos=quat_rotate(r, ref.pos) + jnp.array([4.0, 1.0, 0.0]),
                             rot=quat_mul(r, ref.rot))
    assert float(pose_error(elsewhere, ref)) == pytest.approx(0.0, abs=2e-3)
    # The body 0.2 m to the side: the world position term sees it, the pose term does not.
    aside = ref._replace(pos=ref.pos + jnp.array([0.0, 0.2, 0.0]))
    assert float(pose_error(aside, ref)) == pytest.approx(0.0, abs=2e-3)
    # Only the right forearm 0.1 m out of place: RMS over 13 links x 3 axes.
    hand = ref._replace(pos=ref.pos.at[4].add(jnp.array([0.1, 0.0, 0.0])))
    assert float(pose_error(hand, ref)) == pytest.approx(0.1 / np.sqrt(39), rel=0.02)
    # Another instant of the walk is another pose.
    assert float(pose_error(frame(25), ref)) > 0.02


@pytest.fixture(scope="module")
def rollout_setup(library: MotionLibrary):
    config = replace(TrainConfig(), window=10, truncate_every=10, batch=1)
    bank = build_bank(library, loop_seconds=3.0, names=("walk", "walk_mirror"))
    norm = normalizer_from_bank(bank)
    sys = load_system(FAST_SIM)
    loss_fn = make_rollout_loss(config, TINY_SKILL, FAST_SIM, sys, SkillCVAE(TINY_SKILL),
                                bank, norm)
    start = int(window_starts(bank, config.window + 1)[3])
    return loss_fn, start


def test_gradients_through_ten_control_steps_are_finite(rollout_setup):
    loss_fn, start = rollout_setup
    params = init_params(TINY_SKILL, seed=0)
    (loss, metrics), grads = jax.jit(jax.value_and_grad(loss_fn, has_aux=True))(
        params, jax.random.PRNGKey(1), jnp.asarray(start))
    leaves = jax.tree.leaves(grads)
    assert np.isfinite(float(loss)) and float(loss) > 0
    assert all(np.isfinite(np.asarray(g)).all() for g in leaves)
    # The physics carries gradient to the decoder: not all zero.
    assert sum(float(jnp.abs(g).sum()) for g in leaves) > 0
    assert 0.0 <= float(metrics.replay_rate) <= 1.0


def test_optimising_on_a_fixed_window_lowers_the_loss(rollout_setup):
    loss_fn, start = rollout_setup
    params = init_params(TINY_SKILL, seed=0)
    optimizer = make_optimizer(replace(TrainConfig(), learning_rate=3e-3))
    opt_state = optimizer.init(params)
    key = jax.random.PRNGKey(7)  # the same window, noise and skill samples every step

    @jax.jit
    def update(params, opt_state):
        (loss, _), grads = jax.value_and_grad(loss_fn, has_aux=True)(params, key,
                                                                     jnp.asarray(start))
        updates, opt_state = optimizer.update(grads, opt_state, params)
        return optax.apply_updates(params, updates), opt_state, loss

    losses = []
    for _ in range(8):
        params, opt_state, loss = update(params, opt_state)
        losses.append(float(loss))
    assert losses[-1] < 0.9 * losses[0]


def test_warmup_ramps_the_step_size_from_zero():
    """With fresh moments Adam's first step moves every weight by about the full rate; the
    warm-up makes it zero and reaches the full rate after `warmup` iterations."""
    params = {"w": jnp.zeros(3)}
    grads = {"w": jnp.array([1e-3, -2.0, 5.0])}

    def step_sizes(config: TrainConfig) -> list[float]:
        optimizer = make_optimizer(config)
        opt_state, sizes = optimizer.init(params), []
        for _ in range(6):
            updates, opt_state = optimizer.update(grads, opt_state, params)
            sizes.append(np.abs(np.asarray(updates["w"])))
        return sizes

    plain = step_sizes(replace(TrainConfig(), learning_rate=1e-2))
    # Adam without warm-up: the first step is the full rate on every weight, tiny gradient
    # or not.
    np.testing.assert_allclose(plain[0], 1e-2, rtol=1e-3)
    warm = step_sizes(replace(TrainConfig(), learning_rate=1e-2, warmup=4))
    np.testing.assert_allclose(warm[0], 0.0, atol=1e-12)
    np.testing.assert_allclose(warm[2], 0.5e-2, rtol=1e-3)
    np.testing.assert_allclose(warm[4], plain[4], rtol=1e-6)


def test_cosine_decay_ends_at_the_final_rate():
    """With a constant gradient Adam's step is the learning rate: after the warm-up it
    falls by a cosine from the peak to `final_learning_rate` at the last iteration."""
    params = {"w": jnp.zeros(2)}
    grads = {"w": jnp.array([0.3, -4.0])}
    config = replace(TrainConfig(), learning_rate=1e-2, warmup=2, iterations=10,
                     final_learning_rate=1e-3)
    optimizer = make_optimizer(config)
    opt_state, sizes = optimizer.init(params), []
    for _ in range(11):
        updates, opt_state = optimizer.update(grads, opt_state, params)
        sizes.append(float(np.abs(np.asarray(updates["w"])).mean()))
    np.testing.assert_allclose(sizes[2], 1e-2, rtol=1e-3)  # the peak, right after warm-up
    # half-way through the decay: the mean of peak and end
    np.testing.assert_allclose(sizes[6], 0.5 * (1e-2 + 1e-3), rtol=1e-3)
    np.testing.assert_allclose(sizes[10], 1e-3, rtol=1e-3)
    assert np.all(np.diff(sizes[2:]) <= 0)  # never rises after the peak


def test_lead_in_starts_the_window_at_the_frame_it_reached(library):
    bank = build_bank(library, loop_seconds=3.0, names=("walk",))
    sys = load_system(FAST_SIM)
    # Replay on every step (threshold below zero): whatever the policy does, the lead-in
    # must end on the reference state of exactly frame start + steps.
    config = replace(TrainConfig(), lead_in=5, replay_threshold_m=-1.0)
    lead_in = jax.jit(make_lead_in(config, FAST_SIM, sys, SkillCVAE(TINY_SKILL), bank,
                                   normalizer_from_bank(bank)))
    params, start = init_params(TINY_SKILL, seed=0), jnp.asarray(5)
    state0 = init(FAST_SIM, sys, bank.q[start], bank.qd[start])
    drawn = set()
    for seed in range(6):
        state, steps = lead_in(params, jax.random.PRNGKey(seed), start, state0, jnp.int32(-1))
        drawn.add(int(steps))
        np.testing.assert_allclose(np.asarray(humanoid_q(state)),
                                   np.asarray(bank.q[start + steps]), atol=1e-6)
    assert len(drawn) > 2 and min(drawn) >= 0 and max(drawn) <= 5


def test_slow_start_scales_every_velocity_of_its_share_of_windows(library):
    bank = build_bank(library, loop_seconds=3.0, names=("walk",))
    sys = load_system(FAST_SIM)
    state = init(FAST_SIM, sys, bank.q[10], bank.qd[10])
    qd = np.asarray(humanoid_qd(state))
    config = replace(TrainConfig(), slow_start_share=0.5)
    run = jax.jit(lambda key: slow_start(config, FAST_SIM, sys, state, key))
    scales = []
    for seed in range(40):
        slowed, factor = run(jax.random.PRNGKey(seed))
        np.testing.assert_allclose(np.asarray(humanoid_q(slowed)), np.asarray(bank.q[10]),
                                   atol=1e-6)  # the pose is kept
        scale = float(np.dot(np.asarray(humanoid_qd(slowed)), qd) / np.dot(qd, qd))
        # One factor for the root and every joint alike.
        np.testing.assert_allclose(np.asarray(humanoid_qd(slowed)), scale * qd, atol=1e-5)
        assert float(factor) == pytest.approx(scale, abs=1e-5)  # the factor it reports
        scales.append(scale)
    scales = np.array(scales)
    kept = np.isclose(scales, 1.0, atol=1e-6)
    assert 10 <= kept.sum() <= 30  # about half the windows
    assert np.all((scales[~kept] >= 0.0) & (scales[~kept] < 1.0))
    assert scales[~kept].min() < 0.3 and scales[~kept].max() > 0.7  # spread over [0, 1)
    off = replace(TrainConfig(), slow_start_share=0.0)
    np.testing.assert_allclose(
        np.asarray(humanoid_qd(slow_start(off, FAST_SIM, sys, state,
                                          jax.random.PRNGKey(0))[0])), qd, atol=1e-6)


def test_slowed_windows_train_against_a_reference_slowed_with_them(library):
    """With --slow-start-ramp the windows started slowed are scored against a reference
    that starts as slow as they do: their body error is lower than against the reference
    walking off at full pace (a random network, no demo replay, 0.5 s windows)."""
    bank = build_bank(library, loop_seconds=3.0, names=("walk",))
    norm = normalizer_from_bank(bank)
    sys = load_system(FAST_SIM)
    params = init_params(TINY_SKILL, seed=0)
    start = jnp.asarray(int(window_starts(bank, 16)[20]))
    errors = {}
    for ramp in (0, 30):
        config = replace(TrainConfig(), window=15, truncate_every=15, batch=1,
                         slow_start_share=1.0, slow_start_ramp=ramp, replay_threshold_m=10.0)
        loss_fn = jax.jit(make_rollout_loss(config, TINY_SKILL, FAST_SIM, sys,
                                            SkillCVAE(TINY_SKILL), bank, norm))
        errors[ramp] = [float(loss_fn(params, jax.random.PRNGKey(seed), start)[1].body_error_m)
                        for seed in range(3)]
    # Each window's slowing factor is drawn in [0, 1): the nearer 1, the less it changes.
    assert np.all(np.array(errors[30]) < np.array(errors[0])), errors
    assert np.mean(errors[30]) < 0.7 * np.mean(errors[0]), errors


def test_slowed_window_starts_at_its_rate_and_catches_up_with_the_reference(library):
    """A window re-timed from rest holds its first frame with zero velocity, then moves
    along the same frames ever faster, its velocities scaled by the clock's rate, and runs at
    the reference's own rate after the ramp; at rate 1 it is the window itself."""
    bank = build_bank(library, loop_seconds=3.0, names=("walk",))
    start, length, ramp = 12, 49, 30
    q, qd, links = bank.window(jnp.int32(start), length)
    slowed = jax.jit(bank.slowed_window, static_argnums=(1, 3))
    same = slowed(jnp.int32(start), length, jnp.float32(1.0), ramp)
    for got, want in zip(jax.tree.leaves(same), jax.tree.leaves((q, qd, links)), strict=True):
        np.testing.assert_allclose(np.asarray(got), np.asarray(want), atol=1e-5)
    rest_q, rest_qd, rest_links = slowed(jnp.int32(start), length, jnp.float32(0.0), ramp)
    rq, rqd = np.asarray(rest_q), np.asarray(rest_qd)
    np.testing.assert_allclose(rq[0], np.asarray(q[0]), atol=1e-6)
    np.testing.assert_allclose(rqd[0], 0.0, atol=1e-6)
    np.testing.assert_allclose(np.asarray(rest_links.vel[0]), 0.0, atol=1e-6)
    # The pelvis advances along the reference's path, ever faster, never past its frames.
    travelled = np.linalg.norm(rq[:, :2] - rq[0, :2], axis=-1)
    reference = np.linalg.norm(np.asarray(q[:, :2] - q[0, :2]), axis=-1)
    assert np.all(np.diff(travelled) > -1e-4) and travelled[-1] < reference[-1]
    steps = np.linalg.norm(np.diff(rq[:, :2], axis=0), axis=-1)
    assert steps[:3].mean() < 0.1 * steps[ramp:].mean()
    # After the ramp a step covers one reference frame: the reference's own pace.
    ref_steps = np.linalg.norm(np.diff(np.asarray(q[:, :2]), axis=0), axis=-1)
    assert steps[ramp:].mean() == pytest.approx(ref_steps[ramp - 15:].mean(), rel=0.15)
    # Velocities ride with the clock: zero at the start, the reference's after the ramp.
    speed = np.linalg.norm(rqd[:, :2], axis=-1)
    assert speed[0] < 1e-6 and speed[ramp:].mean() == pytest.approx(
        np.linalg.norm(np.asarray(qd[:, :2]), axis=-1).mean(), rel=0.15)
    unit = np.linalg.norm(np.asarray(rest_links.rot), axis=-1)
    np.testing.assert_allclose(unit, 1.0, atol=1e-5)


def test_pushes_get_their_share_of_windows_early_enough_to_recover():
    config = replace(TrainConfig(), push_share=0.25, push_before=24)
    steps = np.array([int(push_step(config, jax.random.PRNGKey(seed))) for seed in range(400)])
    pushed = steps[steps >= 0]
    assert np.all(steps[steps < 0] == -1)
    assert 70 <= pushed.size <= 130  # about a quarter
    assert pushed.min() == 0 and pushed.max() == 23  # uniform over [0, push_before)
    off = replace(config, push_share=0.0)
    assert all(int(push_step(off, jax.random.PRNGKey(seed))) == -1 for seed in range(20))


def test_timed_pushes_come_just_after_a_reference_foot_strikes(library):
    """The walk's feet strike at frames 18 and 37 of its 38-frame cycle (the right at 37);
    the frames after them are marked up to `steps` later and never across clips. A timed
    first push is drawn among the marked steps of its window; untimed, unpushed and
    strike-less windows keep theirs; the card and its command name the option."""
    bank = build_bank(library, loop_seconds=3.0, names=("walk", "walk_mirror"))
    after = after_foot_strikes(bank, 4)
    walk = np.flatnonzero(after[:91])
    np.testing.assert_array_equal(walk, [19, 20, 21, 22, 38, 39, 40, 41, 57, 58, 59, 60,
                                         76, 77, 78, 79])
    assert not after[91:95].any()  # the mirror's first frames follow no strike of its own
    assert after_foot_strikes(bank, 1).sum() * 4 == after.sum()
    config = replace(TrainConfig(), push_share=1.0, push_strike_share=1.0, push_before=24)
    window = jnp.asarray(after[30:54])  # marked at its steps 8..11
    steps = {int(strike_timed_push_step(config, jax.random.PRNGKey(seed), jnp.int32(2),
                                        window)) for seed in range(60)}
    assert steps == {8, 9, 10, 11}
    half = replace(config, push_strike_share=0.5)
    moved = [int(strike_timed_push_step(half, jax.random.PRNGKey(seed), jnp.int32(2), window))
             != 2 for seed in range(200)]
    assert 70 <= sum(moved) <= 130
    assert int(strike_timed_push_step(config, jax.random.PRNGKey(0), jnp.int32(-1),
                                      window)) == -1
    assert int(strike_timed_push_step(config, jax.random.PRNGKey(0), jnp.int32(2),
                                      jnp.zeros(24, bool))) == 2
    progress = saved_progress(replace(config, push_every=30, push_strike_share=0.5,
                                      push_after_strike=5))
    assert " --push-strike-share 0.5 --push-after-strike 5" in command_flags(progress)
    assert ("50% of the first ones 1-5 control steps after a foot of the reference strikes"
            in _data_line(progress))
    sys = load_system(FAST_SIM)
    with pytest.raises(ValueError, match="strike-timed"):
        make_rollout_loss(replace(config, push_every=30, push_lead_in=True), TINY_SKILL,
                          FAST_SIM, sys, SkillCVAE(TINY_SKILL), bank,
                          normalizer_from_bank(bank))


def test_a_window_is_pushed_again_every_push_every_steps():
    """With `push_every` a pushed window is pushed at its first step and every push_every
    steps after, like the evaluation's box each second; unpushed windows never; without
    it, once. Its card says so, and where the pushes land."""
    steps = jnp.arange(48)

    def pushes(config: TrainConfig, first: int) -> list[int]:
        return np.flatnonzero(np.asarray(is_push(config, jnp.int32(first), steps))).tolist()

    again = replace(TrainConfig(), push_share=0.5, push_every=30)
    assert pushes(again, 5) == [5, 35]
    assert pushes(again, 20) == [20]  # the second would come after the window
    assert pushes(again, -1) == []
    once = replace(again, push_every=0)
    assert pushes(once, 5) == [5] and pushes(once, -1) == []
    progress = saved_progress(again)
    assert " --push-share 0.5 --push-every 30" in command_flags(progress)
    assert "pushes of the pelvis every 30 control steps" in _data_line(progress)
    progress["train"]["push_every"] = 0
    assert "--push-every" not in command_flags(progress)
    assert "one push of the pelvis" in _data_line(progress)
    progress["train"]["push_at"] = "box_hits"
    assert " --push-at box_hits" in command_flags(progress)
    assert "one push of a link drawn as often as the boxes hit it" in _data_line(progress)


def test_the_lead_in_is_pushed_on_the_windows_rhythm(library):
    """With `push_lead_in` the lead-in is pushed where the schedule says, before the window
    starts (so that the window starts recovering), and only on steps it runs: a push due
    after its drawn length leaves it as it was. Without a push it draws as before."""
    bank = build_bank(library, loop_seconds=3.0, names=("walk",))
    sys = load_system(FAST_SIM)
    config = replace(TrainConfig(), lead_in=5, replay_threshold_m=10.0, push_share=1.0,
                     push_every=30, push_lead_in=True)
    skill = replace(TINY_SKILL, residual_on_feedforward=True)
    lead_in = jax.jit(make_lead_in(config, FAST_SIM, sys, SkillCVAE(skill), bank,
                                   normalizer_from_bank(bank)))
    params = jax.tree.map(jnp.zeros_like, init_params(skill, seed=0))
    start = jnp.asarray(5)
    state0 = init(FAST_SIM, sys, bank.q[start], bank.qd[start])
    seen = set()
    for seed in range(8):
        key = jax.random.PRNGKey(seed)
        unpushed, steps = lead_in(params, key, start, state0, jnp.int32(-1))
        for first in (0, 3):
            pushed, same_steps = lead_in(params, key, start, state0, jnp.int32(first))
            assert int(same_steps) == int(steps)
            moved = float(jnp.max(jnp.abs(humanoid_qd(pushed) - humanoid_qd(unpushed))))
            if int(steps) > first:
                assert moved > 0.05, (seed, first, int(steps))
                seen.add("pushed")
            else:
                assert moved == 0.0, (seed, first, int(steps))
                seen.add("not yet")
    assert seen == {"pushed", "not yet"}
    with pytest.raises(ValueError, match="push_every"):
        make_rollout_loss(replace(config, push_every=0), skill, FAST_SIM, sys, SkillCVAE(skill),
                          bank, normalizer_from_bank(bank))


def test_push_scale_multiplies_the_impulse_and_the_card_says_so(library):
    """The same draw with `push_scale` 2 changes every velocity twice as much (the impulse
    enters qd linearly: M^-1 J^T p); the card's command and data line name both options."""
    bank = build_bank(library, loop_seconds=3.0, names=("walk",))
    sys = load_system(FAST_SIM)
    state = init(FAST_SIM, sys, bank.q[5], bank.qd[5])
    key, now = jax.random.PRNGKey(4), jnp.bool_(True)
    base = replace(TrainConfig(), push_share=1.0, push_every=30, push_at="box_hits")
    kicks = [humanoid_qd(make_push(replace(base, push_scale=scale), FAST_SIM, sys)(
        state, key, now)) - humanoid_qd(state) for scale in (1.0, 2.0)]
    assert float(jnp.max(jnp.abs(kicks[0]))) > 0.1
    np.testing.assert_allclose(np.asarray(kicks[1]), 2 * np.asarray(kicks[0]), rtol=1e-4,
                               atol=1e-5)
    unmoved = make_push(base, FAST_SIM, sys)(state, key, jnp.bool_(False))
    np.testing.assert_array_equal(np.asarray(humanoid_qd(unmoved)), np.asarray(bank.qd[5]))
    progress = saved_progress(replace(base, push_scale=1.25, push_lead_in=True))
    assert " --push-lead-in --push-scale 1.25" in command_flags(progress)
    assert ("every 30 control steps, from the lead-in on, like a hit of the evaluation's "
            "box scaled by 1.25") in _data_line(progress)


def test_tracking_terms_ramp_back_up_after_each_push():
    """With `push_grace` the tracking terms count 1/(N+1), 2/(N+1), ... on the N steps
    from each push on, and fully elsewhere, in unpushed windows and without a grace; the
    card names it."""
    steps = jnp.arange(48)
    config = replace(TrainConfig(), push_share=1.0, push_every=30, push_grace=3)
    share = np.asarray(tracking_share(config, jnp.int32(5), steps))
    expected = np.ones(48)
    expected[[5, 6, 7, 35, 36, 37]] = [0.25, 0.5, 0.75, 0.25, 0.5, 0.75]
    np.testing.assert_allclose(share, expected)
    np.testing.assert_allclose(np.asarray(tracking_share(config, jnp.int32(-1), steps)), 1.0)
    once = np.asarray(tracking_share(replace(config, push_every=0), jnp.int32(5), steps))
    np.testing.assert_allclose(once[[4, 5, 8, 35]], [1.0, 0.25, 1.0, 1.0])
    assert float(tracking_share(replace(config, push_grace=0), jnp.int32(5), 5)) == 1.0
    progress = saved_progress(config)
    assert " --push-grace 3" in command_flags(progress)
    assert " --seed" not in command_flags(progress)
    progress["train"]["seed"] = 3
    assert command_flags(progress).endswith(" --push-grace 3 --seed 3")
    assert "the tracking terms ramped back up over 3 control steps after each" in _data_line(
        progress)


def test_a_pushed_window_rolls_out_differently(library):
    """A window whose pelvis is pushed at its first step rolls out differently from the
    same window (same key) unpushed, under plain PD feed-forward (a zero decoder), and its
    gradients stay finite. (Whether a push raises the error depends on its direction: the
    feed-forward alone drifts, and a push can push it back.) The unpushed window is only
    rolled out: compiling its gradient too would double the test's cost."""
    bank = build_bank(library, loop_seconds=3.0, names=("walk",))
    norm = normalizer_from_bank(bank)
    skill = replace(TINY_SKILL, residual_on_feedforward=True)
    params = jax.tree.map(jnp.zeros_like, init_params(skill, seed=0))
    start = jnp.asarray(int(window_starts(bank, 17)[10]))
    sys = load_system(FAST_SIM)
    errors = {}
    for share in (0.0, 1.0):
        config = replace(TrainConfig(), window=16, truncate_every=16, batch=1,
                         push_share=share, push_before=1, replay_threshold_m=10.0)
        loss_fn = make_rollout_loss(config, skill, FAST_SIM, sys, SkillCVAE(skill), bank, norm)
        if share == 0.0:
            _, metrics = jax.jit(loss_fn)(params, jax.random.PRNGKey(3), start)
        else:
            (_, metrics), grads = jax.jit(jax.value_and_grad(loss_fn, has_aux=True))(
                params, jax.random.PRNGKey(3), start)
            assert all(np.all(np.isfinite(np.asarray(g))) for g in jax.tree.leaves(grads))
        errors[share] = float(metrics.body_error_m)
    assert abs(errors[1.0] - errors[0.0]) > 0.005, errors  # measured: 0.124 against 0.111 m


def test_warm_start_fits_pd_feedforward_and_tracks_better_in_physics(library, rollout_setup):
    loss_fn, start = rollout_setup
    bank = build_bank(library, loop_seconds=3.0, names=("walk", "walk_mirror"))
    norm = normalizer_from_bank(bank)
    params = init_params(TINY_SKILL, seed=0)
    _, first = warm_start(params, SkillCVAE(TINY_SKILL), bank, norm, jax.random.PRNGKey(0),
                          steps=3, batch=64, progress=False)
    fitted, last = warm_start(params, SkillCVAE(TINY_SKILL), bank, norm, jax.random.PRNGKey(0),
                              steps=300, batch=64, progress=False)
    assert last < 0.5 * first
    # Closed loop through the simulator: PD feed-forward beats "hold the current pose".
    # Mean over initial-noise and skill samples: one sample's margin is noisy.
    rollout = jax.jit(loss_fn)
    window = jnp.asarray(start)

    def error(p):
        return np.mean([float(rollout(p, jax.random.PRNGKey(k), window)[1].body_error_m)
                        for k in range(4)])

    error_init, error_fitted = error(params), error(fitted)
    assert error_fitted < 0.8 * error_init


def _plans_file(library: MotionLibrary, path) -> None:
    """Two stand-in 'plans' (pieces of the run, turned and moved) as collect_plans saves them."""
    from core.actor.collect_plans import save_plans

    run = library.motion("run", 3.0).q.astype(np.float32)  # looped to 3 s (90 frames)
    turned = run[10:50].copy()
    turned[:, :2] += 3.0
    save_plans(path, [run[:40], turned], {"plans": 2, "episodes": 1, "flags_reached": 0,
                                          "command": "stand-in"})


def test_plans_join_the_bank_and_get_their_share_of_windows(library: MotionLibrary, tmp_path):
    _plans_file(library, tmp_path / "plans.npz")
    plans, about = load_plans(tmp_path / "plans.npz")
    assert about["command"] == "stand-in"
    bank = build_bank(library, loop_seconds=3.0, names=("walk",), plans=plans)
    assert bank.names == ("walk", "plan_0000", "plan_0001") and bank.num_library_clips == 1
    clip = np.asarray(bank.clip_id)
    for index, plan in enumerate(plans, start=1):
        rows = clip == index
        np.testing.assert_allclose(np.asarray(bank.q[rows]), plan.q, atol=1e-6)
        # Link states by forward kinematics of the plan, as the product's plan targets.
        np.testing.assert_allclose(np.asarray(bank.links.pos[rows]), plan.link_pos, atol=1e-5)
    length = 20
    for share, expect_plan in ((0.0, 0.0), (1.0, 1.0), (0.5, 0.5)):
        starts = np.asarray(make_start_sampler(bank, length, share)(jax.random.PRNGKey(0),
                                                                     4000))
        from_plan = clip[starts] > 0
        assert abs(from_plan.mean() - expect_plan) < 0.03, share
        # Every window stays inside one clip or plan.
        assert np.all(clip[starts] == clip[starts + length - 1])
    # Both plans are drawn, each start a valid one.
    drawn = set(clip[np.asarray(make_start_sampler(bank, length, 1.0)(jax.random.PRNGKey(1),
                                                                      200))])
    assert drawn == {1, 2}


def test_clip_weights_draw_each_clip_in_proportion(library: MotionLibrary):
    bank = build_bank(library, loop_seconds=3.0, names=("walk", "run", "walker_forward"))
    clip = np.asarray(bank.clip_id)
    length = 20
    key = jax.random.PRNGKey(2)
    # The clips have different numbers of windows, so uniform over frames is not a third each.
    per_clip = np.bincount(clip[window_starts(bank, length)], minlength=3)
    uniform = np.bincount(clip[np.asarray(make_start_sampler(bank, length, 0.0)(key, 6000))],
                          minlength=3) / 6000
    np.testing.assert_allclose(uniform, per_clip / per_clip.sum(), atol=0.02)
    weights = (1.0, 3.0, 0.0)
    starts = np.asarray(make_start_sampler(bank, length, 0.0, weights)(key, 6000))
    share = np.bincount(clip[starts], minlength=3) / 6000
    expect = per_clip * np.asarray(weights) / (per_clip * np.asarray(weights)).sum()
    np.testing.assert_allclose(share, expect, atol=0.02)
    assert share[2] == 0.0 and np.all(clip[starts] == clip[starts + length - 1])
    with pytest.raises(ValueError, match="2 clip weights for 3 clips"):
        make_start_sampler(bank, length, 0.0, (1.0, 2.0))


def test_the_card_names_the_clip_weights():
    """A weighted run's card reproduces its weights: the command line and the data line."""
    train_config = replace(TrainConfig(), clips=("walk", "run"), clip_weights=(1.0, 2.5))
    progress = saved_progress(train_config)
    assert command_flags(progress).endswith(" --clips walk run --clip-weights 1 2.5")
    assert "windows drawn by clip in the ratio 1:2.5" in _data_line(progress)
    progress["train"]["clip_weights"] = []
    assert "--clip-weights" not in command_flags(progress)
    assert "ratio" not in _data_line(progress)


def test_the_card_s_command_line_parses_back_to_the_run_s_settings():
    """Every setting a card writes is an option of `python -m core.skills.train`, and the
    card's flags read back give the run's values (a rerun with another seed included)."""
    parser = argument_parser()
    for table in (TRAIN_FLAGS, SKILL_FLAGS, SIM_FLAGS):
        assert set(table.values()) <= set(parser._option_string_actions)
    train_config = replace(TrainConfig(), window=96, push_share=1.0, push_every=30,
                           push_at="box_hits", seed=3, clips=("walk", "run"),
                           clip_weights=(2.0, 1.0))
    progress = saved_progress(train_config,
                              replace(SkillConfig(), balance_feedback=True, target_reach_m=0.05),
                              replace(SimConfig(), solver_iterations=8))
    args = parser.parse_args(command_flags(progress).split())
    assert (args.window, args.push_share, args.push_every, args.push_at, args.seed) == (
        96, 1.0, 30, "box_hits", 3)
    assert (args.clips, args.clip_weights) == (["walk", "run"], [2.0, 1.0])
    assert args.balance_feedback and args.target_reach == 0.05 and args.solver_iterations == 8
    assert args.batch == TrainConfig.batch and not args.push_lead_in


def test_training_logs_every_term_and_resumes(library: MotionLibrary, tmp_path):
    config = replace(TrainConfig(), iterations=2, batch=1, window=2, truncate_every=2,
                     checkpoint_every=1, warm_start_steps=3, balance_weight=1.0, lead_in=2,
                     pose_weight=0.5, clips=("walk", "run"), loop_seconds=3.0)
    skill = replace(TINY_SKILL, action_scale=1.5, balance_feedback=True)
    sim = replace(FAST_SIM, limit_total_torque=True, solver_iterations=8)
    train(config, skill, sim, tmp_path, progress=False)
    # As if stopped after logging an iteration its saved state never reached: resuming
    # drops that record and logs the iteration once, as it ran.
    with (tmp_path / "log.jsonl").open("a") as f:
        f.write(json.dumps({"iteration": 3, "loss": float("nan")}) + "\n")
    resumed = train(replace(config, iterations=3), skill, sim, tmp_path, progress=False)
    assert resumed.iteration == 3
    log = [json.loads(line) for line in (tmp_path / "log.jsonl").read_text().splitlines()]
    assert [r["iteration"] for r in log] == [1, 2, 3]
    for name in ("loss", "pos", "rot", "vel", "ang", "kl", "balance", "pose",
                 "body_error_m", "replay_rate", "grad_norm"):
        assert all(np.isfinite(r[name]) for r in log), name
    with pytest.raises(ValueError, match="past the 2 asked for"):
        train(config, skill, sim, tmp_path, progress=False)
    # A run planned longer and stopped at a saved iteration, resumed with that iteration as
    # its end, runs nothing and records the shorter run it is.
    progress = load_json(tmp_path / "progress.json")
    save_json(tmp_path / "progress.json",
              {**progress, "train": {**progress["train"], "iterations": 7}})
    train(replace(config, iterations=3), skill, sim, tmp_path, progress=False)
    assert load_json(tmp_path / "progress.json")["train"]["iterations"] == 3
    assert len((tmp_path / "log.jsonl").read_text().splitlines()) == 3
    # The exported card's command reproduces the run's non-default settings.
    export_checkpoint(tmp_path, tmp_path / "export", curve_png=tmp_path / "curve.png")
    card = (tmp_path / "export" / "card.md").read_text()
    assert "--iterations 3" in card and "--batch 1 --window 2 --truncate-every 2" in card
    assert "--balance-weight 1 --pose-weight 0.5 " in card
    assert ("--lead-in 2 --action-scale 1.5 --balance-feedback --substeps 4 "
            "--solver-iterations 8 --limit-total-torque --clips walk run --export") in card
    assert "(clips walk, run; loops extended to 3 s)" in card
    assert "8 contact-solver iterations, torque limit on the whole PD torque" in card
    assert load_tracker(tmp_path / "export").sim_config == sim  # simulated as trained
    assert "plus the hip and ankle balance feedback" in card
    assert "--learning-rate" not in card
    assert "balance" in load_json(tmp_path / "export" / "config.json")["final_metrics_last_50"]
    assert "![training curve](../curve.png)" in card
    # Exported elsewhere without a curve path: the curve goes beside it, docs/ is untouched.
    export_checkpoint(tmp_path, tmp_path / "experiment")
    assert (tmp_path / "experiment" / "training.png").stat().st_size > 0
    assert "![training curve](training.png)" in (tmp_path / "experiment" / "card.md").read_text()
    # Continued on the walk alone (feet pinned) and plans, the network keeps the statistics
    # it was trained with, and the card names the run it started from, the pinning and the
    # plans.
    _plans_file(library, tmp_path / "plans.npz")
    continued = train(replace(config, iterations=4, clips=("walk",), pin_feet=True,
                              plans=str(tmp_path / "plans.npz"), plan_share=0.75),
                      skill, sim, tmp_path / "continued", progress=False,
                      init_from=tmp_path / "export")
    assert continued.iteration == 4
    export_checkpoint(tmp_path / "continued", tmp_path / "continued_export")
    card = (tmp_path / "continued_export" / "card.md").read_text()
    assert (f"Started from the checkpoint {tmp_path / 'export'}, itself made by "
            "`.venv/bin/python -m core.skills.train --iterations 3 --batch 1") in card
    assert (f"--lead-in 2 --pin-feet --plans {tmp_path / 'plans.npz'} --plan-share 0.75 "
            "--action-scale 1.5") in card
    assert ("(clips walk; loops extended to 3 s; stance feet pinned by "
            "core/data/foot_contact.py; 75% of the windows from 2 planner plans in "
            f"{tmp_path / 'plans.npz'} (made by `stand-in`; that tracker reached 0 of 1 flags))"
            ) in card
    assert (load_json(tmp_path / "continued" / "normalizer.json")
            == load_json(tmp_path / "normalizer.json"))
