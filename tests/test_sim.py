"""Simulation pieces: pure init/step, Brax link velocities, thrown boxes, fall rule."""

from __future__ import annotations

from dataclasses import replace

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from core.character.skeleton import SKELETON
from core.rotations import quat_rotate
from core.sim.falls import body_error, has_fallen
from core.sim.perturbation import (
    BOX_HIT_LINKS,
    PerturbationConfig,
    PushConfig,
    box_hits_body,
    has_landed,
    is_throw_step,
    launch,
    park,
    park_if_landed,
    push,
    random_impulse,
    random_link,
    throw,
)
from core.sim.simulator import (
    SimConfig,
    control_step,
    init,
    link_frames,
    link_velocities,
    load_system,
    standing_state,
)


def test_config_round_trips_and_rates():
    config = SimConfig(substeps=8, projectile=True)
    assert SimConfig.from_json(config.to_json()) == config
    assert config.physics_dt == pytest.approx(1 / 240)
    with pytest.raises(ValueError, match="unknown pipeline"):
        load_system(replace(config, pipeline="nope"))


def test_step_is_pure_and_link_velocities_match_positions():
    config = SimConfig(substeps=4)  # 120 Hz keeps this test quick
    sys = load_system(config)
    state = standing_state(config, sys)
    shoulder = SKELETON.q_slices[SKELETON.index("right_upper_arm")].start - 7
    targets = jnp.zeros(SKELETON.act_size).at[shoulder].set(-1.2)  # swing the right arm out
    step = jax.jit(lambda s: control_step(config, sys, s, targets))
    first = step(state)
    again = step(state)
    np.testing.assert_array_equal(np.asarray(first.q), np.asarray(again.q))  # pure
    # Brax's link velocity is the world-frame velocity of the link origin: compare it with
    # a finite difference over one physics step.
    one = replace(config, substeps=1)
    single = jax.jit(lambda s: control_step(one, sys, s, targets))
    before = single(first)
    after = single(before)
    dt = config.physics_dt
    moved = np.asarray(link_frames(after)[0]) - np.asarray(link_frames(before)[0])
    finite_difference = moved / dt
    vel = 0.5 * (np.asarray(link_velocities(after)[0]) + np.asarray(link_velocities(before)[0]))
    np.testing.assert_allclose(finite_difference, vel, atol=0.05)
    assert np.abs(vel).max() > 0.2  # the arm really moves


def test_total_torque_limit_lifts_the_speed_cap_of_joint_damping():
    """The elbow (kp 300, kd 30, limit 60 N m) swung to 3 rad from rest: with only the
    stiffness clipped, the unclipped damping caps its speed at 60 / 30 = 2 rad/s; with the
    whole PD torque clipped (DeepMimic) it swings faster. Both start the same, at rest."""
    elbow = SKELETON.q_slices[SKELETON.index("right_forearm")].start
    targets = jnp.zeros(SKELETON.act_size).at[elbow - 7].set(3.0)
    speeds, first_steps = [], []
    for total in (False, True):
        config = SimConfig(substeps=4, limit_total_torque=total)
        sys = load_system(config)
        state = standing_state(config, sys)
        single = control_step(replace(config, substeps=1), sys, state, targets)
        first_steps.append(np.asarray(single.q))
        step = jax.jit(lambda s, c=config, y=sys: control_step(c, y, s, targets))
        top = 0.0
        for _ in range(6):
            state = step(state)
            top = max(top, float(state.qd[elbow - 1]))
        speeds.append(top)
    np.testing.assert_allclose(first_steps[0], first_steps[1], atol=1e-5)
    assert 1.5 < speeds[0] <= 2.01
    assert speeds[1] > 4.0


def test_throw_flies_through_the_target():
    config = PerturbationConfig()
    target = jnp.array([1.0, -2.0, 0.9])
    for seed in range(5):
        box_q, box_qd = throw(config, jax.random.PRNGKey(seed), target)
        start, velocity = np.asarray(box_q[:3]), np.asarray(box_qd[:3])
        horizontal = np.linalg.norm(start[:2] - np.asarray(target[:2]))
        assert horizontal == pytest.approx(2.0, abs=1e-5)
        assert 0.0 <= start[2] - 0.9 <= 1.0
        # Ballistic flight reaches the target when the horizontal distance is covered.
        t = horizontal / np.linalg.norm(velocity[:2])
        position = start + velocity * t + 0.5 * np.array([0, 0, -9.81]) * t**2
        np.testing.assert_allclose(position, np.asarray(target), atol=1e-4)
        assert np.linalg.norm(velocity) == pytest.approx(5.0, rel=0.15)


def test_a_thrown_box_hits_and_pushes_the_character():
    config = SimConfig(substeps=8, projectile=True)
    sys = load_system(config)
    state = standing_state(config, sys)
    state = launch(config, sys, state, PerturbationConfig(max_height_m=0.0),
                   jax.random.PRNGKey(3))
    targets = jnp.zeros(SKELETON.act_size)

    def step(x, _):
        x = control_step(config, sys, x, targets)
        box = (x.q[SKELETON.q_size:SKELETON.q_size + 3], x.qd[SKELETON.qd_size:][:3])
        return x, (x.qd[0:3], box, link_frames(x)[0])

    run = jax.jit(lambda s: jax.lax.scan(step, s, None, length=20))
    _, (root_vel, (box_pos, box_vel), link_pos) = run(state)
    assert np.abs(np.asarray(root_vel)[:, :2]).max() > 0.1  # the pelvis got pushed
    # The hit is seen in one step: the box's velocity jumps there, next to the body.
    previous = np.concatenate([state.qd[SKELETON.qd_size:][None, :3], box_vel[:-1]])
    hits = [bool(box_hits_body(*args)) for args in zip(box_pos, box_vel, previous, link_pos,
                                                        strict=True)]
    first = hits.index(True)
    assert 5 <= first <= 15  # 2 m at 5 m/s: about 0.4 s, 12 control steps
    assert np.linalg.norm(box_vel[first] - previous[first]) > 1.0


def test_the_parked_box_leaves_the_humanoid_as_without_it():
    """The box waits in the air, out of every contact: the humanoid then moves as in the
    system without a box. Resting on the floor 70 m away it would not (Brax solves all
    contacts together in a few iterations): that is why a landed box is parked again."""
    config = SimConfig(substeps=8, solver_iterations=8)
    with_box = replace(config, projectile=True)
    shoulder = SKELETON.q_slices[SKELETON.index("right_upper_arm")].start - 7
    targets = jnp.zeros(SKELETON.act_size).at[shoulder].set(-1.2)  # swing the right arm out

    def humanoid_q(cfg: SimConfig, state) -> np.ndarray:  # (30, 35) over 1 s
        sys = load_system(cfg)
        run = jax.jit(lambda s: jax.lax.scan(
            lambda x, _: (control_step(cfg, sys, x, targets), x.q[:SKELETON.q_size]), s, None,
            length=30)[1])
        return np.asarray(run(state))

    alone = humanoid_q(config, standing_state(config, load_system(config)))
    box_sys = load_system(with_box)
    parked = standing_state(with_box, box_sys)
    assert float(parked.q[SKELETON.q_size + 2]) > 100.0  # high in the air
    np.testing.assert_allclose(humanoid_q(with_box, parked), alone, atol=1e-5)
    on_floor = init(with_box, box_sys, parked.q.at[SKELETON.q_size + 2].set(0.1), parked.qd)
    assert np.abs(humanoid_q(with_box, on_floor) - alone).max() > 1e-3


def test_a_landed_box_is_parked_and_one_in_flight_is_not():
    config = SimConfig(substeps=8, projectile=True)
    sys = load_system(config)
    state = launch(config, sys, standing_state(config, sys), PerturbationConfig(),
                   jax.random.PRNGKey(0))
    box = slice(SKELETON.q_size, None)
    assert not bool(has_landed(state.q[box][:3]))
    np.testing.assert_array_equal(np.asarray(park_if_landed(config, sys, state).q),
                                  np.asarray(state.q))
    landed = init(config, sys, state.q.at[SKELETON.q_size + 2].set(0.1),
                  state.qd.at[SKELETON.qd_size:].set(0.3))
    assert bool(has_landed(landed.q[box][:3]))
    again = park_if_landed(config, sys, landed)
    np.testing.assert_array_equal(np.asarray(again.q), np.asarray(park(config, sys, landed).q))
    assert float(again.q[SKELETON.q_size + 2]) > 100.0
    np.testing.assert_array_equal(np.asarray(again.qd[SKELETON.qd_size:]), 0.0)
    np.testing.assert_array_equal(np.asarray(again.q[:SKELETON.q_size]),
                                  np.asarray(landed.q[:SKELETON.q_size]))


@pytest.mark.parametrize("link", ["pelvis", "right_forearm"])
def test_a_push_moves_the_centre_of_mass_by_impulse_over_mass(link: str):
    """In the air (no contact), the pushed body's centre of mass drifts from the unpushed
    one's at p / M, whatever the joints do and wherever the push lands; the impulses look
    like the box's hits."""
    config = SimConfig(substeps=8)
    sys = load_system(config)
    standing = standing_state(config, sys)
    aloft = init(config, sys, standing.q.at[2].add(1.0), standing.qd)
    n = SKELETON.num_links
    mass = sys.link.inertia.mass[:n]

    def centre(state):
        com = state.x.pos[:n] + quat_rotate(state.x.rot[:n], sys.link.inertia.transform.pos[:n])
        return jnp.sum(mass[:, None] * com, axis=0) / jnp.sum(mass)

    impulse = random_impulse(PushConfig(), jax.random.PRNGKey(0))
    horizontal = float(jnp.linalg.norm(impulse[:2]))
    assert 8.0 <= float(jnp.linalg.norm(impulse)) <= 13.0
    assert float(impulse[2]) == pytest.approx(-0.3 * horizontal, rel=1e-5)
    step = jax.jit(lambda s: control_step(config, sys, s, jnp.zeros(SKELETON.act_size)))
    pushed = push(config, sys, aloft, impulse, SKELETON.names.index(link))
    drift = centre(step(pushed)) - centre(step(aloft))
    np.testing.assert_allclose(np.asarray(drift) * config.control_hz,
                               np.asarray(impulse) / float(jnp.sum(mass)), rtol=0.03, atol=0.01)
    # The hit link's origin takes the impulse at once; the rest of the body follows
    # through the joints (a forearm hit barely moves the pelvis at first).
    speed = np.linalg.norm(np.asarray(pushed.xd.vel[:n]), axis=1)  # [m/s]
    assert speed[SKELETON.names.index(link)] > 0.5
    if link != "pelvis":
        assert speed[0] < 0.2 * speed[SKELETON.names.index(link)]


def test_pushed_links_are_drawn_as_often_as_the_boxes_hit_them():
    keys = jax.random.split(jax.random.PRNGKey(0), 4000)
    drawn = np.asarray(jax.vmap(lambda k: random_link(PushConfig(links=BOX_HIT_LINKS), k))(keys))
    names = [name for name, _ in BOX_HIT_LINKS]
    weights = np.array([weight for _, weight in BOX_HIT_LINKS])
    counts = np.bincount(drawn, minlength=SKELETON.num_links)
    counts = counts[[SKELETON.names.index(name) for name in names]]
    np.testing.assert_allclose(counts / len(keys), weights / weights.sum(), atol=0.02)
    assert set(np.asarray(jax.vmap(lambda k: random_link(PushConfig(), k))(keys[:50]))) == {0}


def test_pushes_from_the_front_come_against_the_heading():
    keys = jax.random.split(jax.random.PRNGKey(0), 4000)
    heading = 2.0  # [rad] the body faces (cos 2, sin 2)
    facing = np.array([np.cos(heading), np.sin(heading)])

    def along(share: float) -> np.ndarray:
        config = PushConfig(from_front_share=share)
        impulses = np.asarray(jax.vmap(lambda k: random_impulse(config, k, heading))(keys))
        return impulses[:, :2] @ facing / np.linalg.norm(impulses[:, :2], axis=1)

    assert (along(1.0) <= 1e-6).all()  # every one within 90 degrees of straight back
    # Uniform within the back half: the mean of cos over (-90, 90) degrees is 2 / pi.
    assert float(-along(1.0).mean()) == pytest.approx(2 / np.pi, abs=0.02)
    # Half from the front, half from anywhere: three quarters against the heading.
    assert float((along(0.5) < 0).mean()) == pytest.approx(0.75, abs=0.03)
    # Without the share, the draw is the one every run before it made.
    np.testing.assert_array_equal(
        np.asarray(random_impulse(PushConfig(), keys[0], heading)),
        np.asarray(random_impulse(PushConfig(), keys[0])))


def test_throws_happen_once_a_second():
    config = PerturbationConfig()
    steps = jnp.arange(91)
    throws = np.flatnonzero(np.asarray(jax.vmap(lambda s: is_throw_step(config, s, 30.0))(steps)))
    assert throws.tolist() == [30, 60, 90]


def test_body_error_is_the_mean_link_distance_in_numpy_and_jax():
    pos = np.zeros((2, 13, 3))
    shifted = pos.copy()
    shifted[:, :, 0] = 0.3
    shifted[1, 0] = (0.0, 0.4, 0.0)  # frame 1: one link 0.4 m off, the other twelve 0.3 m
    expected = [0.3, (0.4 + 12 * 0.3) / 13]
    on_host = body_error(shifted, pos)
    assert isinstance(on_host, np.ndarray)  # no device round trip for numpy inputs
    np.testing.assert_allclose(on_host, expected, rtol=1e-12)
    on_device = jax.jit(body_error)(jnp.asarray(shifted), jnp.asarray(pos))
    np.testing.assert_allclose(np.asarray(on_device), expected, rtol=1e-6)


def test_fall_rule():
    standing = np.zeros((13, 3))
    standing[SKELETON.index("head"), 2] = 1.45
    lying = standing.copy()
    lying[SKELETON.index("head"), 2] = 0.2
    assert not has_fallen(standing) and has_fallen(lying)
    crawling_reference = lying.copy()
    crawling_reference[SKELETON.index("head"), 2] = 0.45
    assert not has_fallen(lying, crawling_reference)  # low on purpose
    assert has_fallen(lying, standing)


def test_tracking_summary_times_the_first_fall_and_counts_blowups():
    from core.skills.evaluate import tracking_summary

    ref = np.zeros((90, 13, 3))
    ref[:, SKELETON.index("head"), 2] = 1.45
    sim = ref.copy()
    sim[:, :, 0] += 0.03  # 3 cm off on every link
    sim[45:, SKELETON.index("head"), 2] = 0.3  # head on the floor from frame 45 on
    summary = tracking_summary(sim, ref)
    assert summary["fell"] and summary["first_fall_s"] == pytest.approx(46 / 30)
    assert summary["max_error_m"] > summary["mean_error_m"] > 0.03
    upright = tracking_summary(ref + np.array([0.03, 0.0, 0.0]), ref)
    assert not upright["fell"] and upright["first_fall_s"] is None
    assert upright["mean_error_m"] == pytest.approx(0.03)
    exploded = ref.copy()
    exploded[10, 3, 1] = np.nan
    blown = tracking_summary(exploded, ref)
    assert blown["fell"] and blown["first_fall_s"] == pytest.approx(11 / 30)
    assert np.isnan(blown["mean_error_m"])
