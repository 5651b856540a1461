"""The hand-written balance feedback: its signs, its place in the controller, its effect."""

from __future__ import annotations

from dataclasses import replace
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax.core import unfreeze
from flax.traverse_util import flatten_dict, unflatten_dict

from core.data.library import MotionLibrary
from core.rotations import axis_angle_to_quat, heading_angle, quat_mul, quat_rotate, yaw_quat
from core.sim.falls import has_fallen
from core.sim.simulator import SimConfig, control_step, init, load_system
from core.skills.balance import ANKLE, HIP, SIDES, BalanceGains, balance_feedback
from core.skills.evaluate import reference
from core.skills.model import SkillConfig, SkillCVAE
from core.skills.observation import LinkState
from core.skills.references import build_bank, normalizer_from_bank
from core.skills.tracker import pd_feedforward_targets, policy, sim_link_state
from core.skills.train import init_params

GAINS = BalanceGains()
ALL_STANCE, ALL_SWING = 10.0, -10.0  # stance heights [m] that make every foot one or the other


@pytest.fixture(scope="module")
def walk_frame(library: MotionLibrary) -> LinkState:
    motion = library.motion("walk")
    k = 12
    return LinkState(*(jnp.asarray(x[k], jnp.float32) for x in (
        motion.link_pos, motion.link_rot, motion.link_vel, motion.link_ang_vel)))


def turned_pelvis(frame: LinkState, local_axis: tuple[float, float, float], angle: float
                  ) -> LinkState:
    """The frame with its pelvis turned by `angle` about an axis of its heading frame."""
    heading = yaw_quat(heading_angle(frame.rot[0]))
    axis = quat_rotate(heading, jnp.asarray(local_axis, jnp.float32))
    turn = axis_angle_to_quat(axis, jnp.float32(angle))
    return frame._replace(rot=frame.rot.at[0].set(quat_mul(turn, frame.rot[0])))


def hips(out: jax.Array, hinge: int) -> np.ndarray:
    """Both hips' correction on hinge 0 (Y), 1 (Z) or 2 (X)."""
    return np.array([float(out[HIP[side] + hinge]) for side in SIDES])


def ankles(out: jax.Array, hinge: int) -> np.ndarray:
    """Both ankles' correction on hinge 0 (Z), 1 (X) or 2 (Y)."""
    return np.array([float(out[ANKLE[side] + hinge]) for side in SIDES])


def others(out: jax.Array, joints: dict[str, int], hinge: int) -> np.ndarray:
    """Every correction but the given hinge of both legs' given joint."""
    return np.delete(np.asarray(out), [joints[side] + hinge for side in SIDES])


def test_no_error_means_no_correction(walk_frame):
    for height in (ALL_STANCE, ALL_SWING):
        np.testing.assert_allclose(balance_feedback(walk_frame, walk_frame, GAINS, height),
                                   0.0, atol=1e-6)


def test_stance_hips_turn_a_leaning_or_turned_pelvis_back(walk_frame):
    forward = balance_feedback(turned_pelvis(walk_frame, (0, 1, 0), 0.1), walk_frame, GAINS,
                               ALL_STANCE)
    # Leaning forward by 0.1 rad: both hips' Y angles rise by torso x sin(0.1) (the pelvis
    # then turns back), and nothing else moves. (Within 2%: the reference pelvis is not
    # quite upright, so the up axes differ by slightly less than sin(0.1).)
    np.testing.assert_allclose(hips(forward, 0), GAINS.torso * np.sin(0.1), rtol=0.02)
    assert np.abs(others(forward, HIP, 0)).max() < 0.01
    rolled = balance_feedback(turned_pelvis(walk_frame, (1, 0, 0), 0.1), walk_frame, GAINS,
                              ALL_STANCE)
    np.testing.assert_allclose(hips(rolled, 2), GAINS.torso * np.sin(0.1), rtol=0.02)
    turned = balance_feedback(turned_pelvis(walk_frame, (0, 0, 1), 0.2), walk_frame, GAINS,
                              ALL_STANCE)
    np.testing.assert_allclose(hips(turned, 1), GAINS.yaw * 0.2, rtol=1e-3)
    # A swinging leg's hip reacts to the tilt with its own gain, and not to the heading.
    swinging = balance_feedback(turned_pelvis(walk_frame, (0, 1, 0), 0.1), walk_frame, GAINS,
                                ALL_SWING)
    np.testing.assert_allclose(hips(swinging, 0), GAINS.swing_torso * np.sin(0.1), rtol=0.02)
    assert np.abs(others(swinging, HIP, 0)).max() < 0.01
    turned_swinging = balance_feedback(turned_pelvis(walk_frame, (0, 0, 1), 0.2), walk_frame,
                                       GAINS, ALL_SWING)
    np.testing.assert_allclose(hips(turned_swinging, 1), 0.0, atol=1e-6)


def test_swing_feet_step_and_stance_ankles_push_against_a_velocity_error(walk_frame):
    heading = yaw_quat(heading_angle(walk_frame.rot[0]))
    for local, hip, ankle, gain in (((1.0, 0.0, 0.0), 0, 2, GAINS.ankle_pitch),
                                    ((0.0, 1.0, 0.0), 2, 1, -GAINS.ankle_roll)):
        push = quat_rotate(heading, jnp.asarray(local, jnp.float32))
        fast = walk_frame._replace(vel=walk_frame.vel.at[0].add(push))
        swing = balance_feedback(fast, walk_frame, GAINS, ALL_SWING)
        # 1 m/s too fast forward: -Y swings the thigh forward; to the left: +X
        sign = -1.0 if hip == 0 else 1.0
        np.testing.assert_allclose(hips(swing, hip), sign * GAINS.velocity, rtol=1e-4)
        assert np.abs(others(swing, HIP, hip)).max() < 1e-6
        # forward: toes down (+Y); to the left: the sole's left edge down (-X)
        stance = balance_feedback(fast, walk_frame, GAINS, ALL_STANCE)
        np.testing.assert_allclose(ankles(stance, ankle), gain, rtol=1e-4)
        assert np.abs(others(stance, ANKLE, ankle)).max() < 1e-6


def test_the_controller_adds_the_feedback_only_when_configured(library: MotionLibrary):
    bank = build_bank(library, loop_seconds=3.0, names=("walk",))
    norm = normalizer_from_bank(bank)
    skill = SkillConfig(hidden=(16,), latent=4)
    params = init_params(skill, seed=0)
    sim_config = SimConfig(substeps=4)
    sys = load_system(sim_config)
    (q, qd, ref), _ = reference(library, "walk", 3)
    state = init(sim_config, sys, q[0].at[3:7].set(jnp.array([0.995, 0.0, 0.0998, 0.0])),
                 qd[0])  # pelvis pitched forward by 0.2 rad
    target = jax.tree.map(lambda x: x[2], ref)  # step 1 -> 2
    # The target of step t -> t + 1 carries the reference of frame t for the feedback.
    np.testing.assert_array_equal(target.current.rot, ref.links.rot[1])
    plain = policy(SkillCVAE(skill), params, norm, state, target, None).pd_targets
    sim = sim_link_state(state)
    for on_current, ref_frame in ((False, target.links), (True, target.current)):
        feedback = replace(skill, balance_feedback=True, feedback_on_current=on_current)
        with_feedback = policy(SkillCVAE(feedback), params, norm, state, target,
                               None).pd_targets
        expected = balance_feedback(sim, ref_frame)
        assert float(jnp.abs(expected).max()) > 0.1
        np.testing.assert_allclose(with_feedback - plain, expected, atol=1e-5)
    # The two instants ask for different corrections (the walk moves 1.4 m/s).
    assert float(jnp.abs(balance_feedback(sim, target.links)
                         - balance_feedback(sim, target.current)).max()) > 1e-3


def decoder_output_kernel(params: Any, skill: SkillConfig) -> tuple[tuple[str, ...], Any]:
    """The flattened params and the key of the decoder's output-layer kernel."""
    flat = flatten_dict(unfreeze(params))
    key = ("params", "decoder", f"Dense_{len(skill.hidden)}", "kernel")
    assert key in flat
    return key, flat


def test_a_fresh_residual_controller_is_the_feed_forward_controller(
        library: MotionLibrary):
    """With offsets on the feed-forward (`residual_on_feedforward`), a fresh network (its
    decoder's last layer starts at zero) gives the PD targets q*_{t+1} + kd/kp qd*_{t+1}
    (+ the feedback) exactly, and a decoder output layer with small random weights would
    not; with offsets on the current angles (last layer small, not zero), close to the
    current angles, far from the feed-forward."""
    bank = build_bank(library, loop_seconds=3.0, names=("walk",))
    norm = normalizer_from_bank(bank)
    sim_config = SimConfig(substeps=4)
    sys = load_system(sim_config)
    (q, qd, ref), _ = reference(library, "walk", 8)
    state = init(sim_config, sys, q[5], qd[5])
    target = jax.tree.map(lambda x: x[6], ref)
    feedforward = pd_feedforward_targets(q[6, 7:], qd[6, 6:])
    assert float(jnp.abs(feedforward - q[5, 7:]).max()) > 0.2
    for feedback in (False, True):
        skill = SkillConfig(hidden=(16,), latent=4, balance_feedback=feedback)
        extra = balance_feedback(sim_link_state(state), target.links) if feedback else 0.0
        on_current = init_params(skill, seed=0)
        np.testing.assert_allclose(
            policy(SkillCVAE(skill), on_current, norm, state, target, None).pd_targets,
            q[5, 7:] + extra, atol=0.15)
        residual_skill = replace(skill, residual_on_feedforward=True)
        residual = SkillCVAE(residual_skill)
        fresh = init_params(residual_skill, seed=0)
        np.testing.assert_allclose(
            policy(residual, fresh, norm, state, target, None).pd_targets,
            feedforward + extra, atol=1e-5)
        key, flat = decoder_output_kernel(fresh, skill)
        noisy = unflatten_dict({**flat, key: 0.1 * jax.random.normal(
            jax.random.PRNGKey(1), flat[key].shape)})
        moved = policy(residual, noisy, norm, state, target, None).pd_targets
        assert float(jnp.abs(moved - feedforward - extra).max()) > 1e-3


def test_feedback_keeps_feed_forward_pd_walking_longer(library: MotionLibrary):
    """Feed-forward PD alone falls within 1 s of walking (0.97 s); with the feedback the
    character is still up at 1.5 s (it falls at 3.03 s, bench.tracker_baselines)."""
    sim_config = SimConfig()
    sys = load_system(sim_config)
    (q, qd, ref), _ = reference(library, "walk", 46)
    feedforward = pd_feedforward_targets(q[1:, 7:], qd[1:, 6:])

    @jax.jit
    def fell(scale):
        def step(state, t):
            links = jax.tree.map(lambda x: x[t], ref.links)
            targets = feedforward[t] + scale * balance_feedback(sim_link_state(state), links)
            state = control_step(sim_config, sys, state, targets)
            return state, has_fallen(sim_link_state(state).pos, ref.links.pos[t + 1])

        return jax.lax.scan(step, init(sim_config, sys, q[0], qd[0]), jnp.arange(45))[1].any()

    assert bool(fell(0.0)) and not bool(fell(1.0))
