"""The humanoid in Brax's generalized pipeline: it lands on the floor and its PD joints work."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from core.character.kinematics import collider_z_extent, forward_kinematics
from core.character.mjcf import PHYSICS_TIMESTEP, STANDING_ROOT_HEIGHT, load_brax
from core.character.skeleton import SKELETON
from core.sim.simulator import SimConfig, control_step, init, load_system

CONFIG = SimConfig()


def simulate(system, q0: np.ndarray, targets: np.ndarray, control_steps: int):
    """q (N, 35) and qd (N, 34) after each 1/30 s control step, PD targets held fixed."""
    act = jnp.asarray(targets, jnp.float32)

    @jax.jit
    def run(state):
        def step(s, _):
            s = control_step(CONFIG, system, s, act)
            return s, (s.q, s.qd)

        return jax.lax.scan(step, state, None, length=control_steps)[1]

    q, qd = run(init(CONFIG, system, jnp.asarray(q0, jnp.float32), jnp.zeros(SKELETON.qd_size)))
    return np.asarray(q, np.float64), np.asarray(qd, np.float64)


def test_committed_model_runs_at_the_simulation_rate():
    assert load_brax().opt.timestep == pytest.approx(PHYSICS_TIMESTEP)
    assert CONFIG.physics_dt == pytest.approx(PHYSICS_TIMESTEP)
    assert CONFIG.physics_dt * CONFIG.substeps == pytest.approx(1 / 30)


def test_dropped_humanoid_comes_to_rest_on_the_floor():
    q0 = np.zeros(SKELETON.q_size)
    q0[2], q0[3] = STANDING_ROOT_HEIGHT + 0.3, 1.0
    q, qd = simulate(load_system(CONFIG), q0, np.zeros(SKELETON.act_size), control_steps=120)
    low, _ = collider_z_extent(*forward_kinematics(q))
    assert np.isfinite(q).all()
    assert low.min() > -0.01  # never sinks more than 1 cm into the floor
    assert abs(low[-1].min()) < 0.01  # rests on it, neither floating nor sunk
    # Settled after 4 s: what is left is a slight sway (measured 0.05 m/s at the pelvis).
    assert np.abs(qd[-5:, :3]).max() < 0.1
    assert np.abs(qd[-5:]).max() < 0.3
    # It fell 0.3 m, and the PD targets (all zero) hold it standing.
    assert q[0, 2] < q0[2] and q[-1, 2] == pytest.approx(STANDING_ROOT_HEIGHT, abs=0.02)


def test_pd_joint_reaches_a_step_target_without_gravity():
    system = load_system(CONFIG).replace(gravity=jnp.zeros(3))  # Brax reads sys.gravity
    q0 = np.zeros(SKELETON.q_size)
    q0[2], q0[3] = 2.0, 1.0  # floating, well clear of the floor
    elbow = SKELETON.q_slices[SKELETON.index("right_forearm")].start
    knee = SKELETON.q_slices[SKELETON.index("left_shin")].start
    targets = np.zeros(SKELETON.act_size)
    targets[elbow - 7], targets[knee - 7] = 1.2, -1.0
    q, _ = simulate(system, q0, targets, control_steps=30)
    assert q[-1, elbow] == pytest.approx(1.2, abs=0.02)
    assert q[-1, knee] == pytest.approx(-1.0, abs=0.02)
    # A step response, not a jump: well short of the target after one control step.
    assert abs(q[0, elbow]) < 1.0
    untouched = np.delete(np.arange(7, SKELETON.q_size), [elbow - 7, knee - 7])
    assert np.abs(q[-1, untouched]).max() < 0.05
