"""The whole-body dynamics of a reference (core/data/dynamics.py): checked against MuJoCo's
own simulation, Brax's (the server's tracker following the walk), closed forms, and the
library's walk and run."""

from __future__ import annotations

import json

import jax
import mujoco
import numpy as np
import pytest

from bench.clip_dynamics import simulated_motion
from core.character.kinematics import forward_kinematics
from core.character.mjcf import STANDING_ROOT_HEIGHT
from core.data.dynamics import (
    DynamicsConfig,
    clip_dynamics,
    distance_outside_hull,
    physics_model,
    summarize,
)
from core.data.library import MotionLibrary
from core.data.motion import Motion
from core.skills.checkpoint import DEFAULT_DIR, load_tracker
from core.skills.evaluate import make_rollout, reference

MASS = 45.0  # [kg] DeepMimic's humanoid
G = 9.81


def standing_q(frames: int) -> np.ndarray:
    """(frames, 35): every angle zero, soles on the floor, at rest."""
    q = np.zeros((frames, 35))
    q[:, 2], q[:, 3] = STANDING_ROOT_HEIGHT, 1.0
    return q


def test_distance_outside_hull() -> None:
    square = np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 1.0], [0.5, 0.5]])
    assert distance_outside_hull(np.array([0.3, 0.6]), square) == 0.0
    assert distance_outside_hull(np.array([1.5, 0.5]), square) == pytest.approx(0.5)
    assert distance_outside_hull(np.array([2.0, 2.0]), square) == pytest.approx(np.sqrt(2.0))
    segment = np.array([[0.0, 0.0], [1.0, 0.0]])  # a sole on its edge
    assert distance_outside_hull(np.array([0.5, 0.2]), segment) == pytest.approx(0.2)
    assert distance_outside_hull(np.array([3.0, 4.0]), segment[:1]) == pytest.approx(np.hypot(3, 4))


def test_standing_still_needs_its_weight_under_its_feet() -> None:
    dyn = clip_dynamics(Motion("stand", standing_q(10)))
    np.testing.assert_allclose(dyn.force, np.tile([0.0, 0.0, MASS * G], (10, 1)), atol=1e-6)
    assert not dyn.in_flight.any() and not dyn.pulled.any()
    np.testing.assert_array_equal(dyn.support_gap, 0.0)
    # the ZMP of a body at rest is its centre of mass projected onto the floor
    np.testing.assert_allclose(dyn.zmp, dyn.com[:, :2], atol=1e-9)


def test_zmp_of_a_body_accelerating_sideways() -> None:
    """A rigid body accelerating at a along y, feet down: the ZMP trails the centre of mass
    by com_z a / g (closed form, no angular momentum)."""
    accel = 2.0  # [m/s^2]
    q = standing_q(30)
    t = np.arange(30) / 30.0
    q[:, 1] = 0.5 * accel * t**2
    dyn = clip_dynamics(Motion("slide", q))
    inner = slice(2, -2)
    np.testing.assert_allclose(dyn.force[inner], np.tile([0, MASS * accel, MASS * G], (26, 1)),
                               atol=1e-6)
    expected = dyn.com[inner, 1] - dyn.com[inner, 2] * accel / G
    np.testing.assert_allclose(dyn.zmp[inner, 1], expected, atol=1e-9)
    # the soles reach 0.084887 m (hip offset) + 0.045 m (half the sole's width) to that side
    np.testing.assert_allclose(dyn.support_gap[inner],
                               dyn.com[inner, 2] * accel / G - (0.084887 + 0.045), atol=1e-6)


def test_a_simulated_free_fall_needs_no_force_whatever_the_limbs_do() -> None:
    """MuJoCo drops the humanoid from 3 m while its PD targets jump every 1/30 s: in the air
    the net external force is zero, and the analysis of the recorded clip finds it so."""
    model = physics_model()
    data = mujoco.MjData(model)
    data.qpos[2], data.qpos[3] = 3.0, 1.0
    rng = np.random.default_rng(0)
    frames = []
    for _ in range(18):  # 0.6 s: still 1.2 m up
        data.ctrl[:] = rng.uniform(-0.5, 0.5, model.nu)
        for _ in range(8):
            mujoco.mj_step(model, data)
        frames.append(data.qpos.copy())
    dyn = clip_dynamics(Motion("fall", np.array(frames)))
    assert dyn.in_flight.all()
    force = np.linalg.norm(dyn.force[2:-2], axis=1)
    assert force.max() < 0.03 * MASS * G  # a few newtons of finite differences, not 441 N
    assert summarize(dyn)["violating_share"] == 0.0


def test_the_captured_run_asks_for_what_the_feet_cannot_give(library: MotionLibrary) -> None:
    """The finding of docs/data.md: the run's flights need a third of its weight or more
    and its stances a ZMP far outside the feet; walker_forward stays within centimetres."""
    config = DynamicsConfig()
    run = summarize(clip_dynamics(library.motion("run", 4.0), config), config)
    walk = summarize(clip_dynamics(library.motion("walker_forward", 4.0), config), config)
    assert run["violating_share"] > 0.9 and walk["violating_share"] < 0.3
    assert run["residual_force_mean_n"] > 150.0 and run["residual_moment_mean_nm"] > 80.0
    assert run["zmp_gap_mean_m"] > 0.2
    assert walk["flight_frames"] == 0 and walk["zmp_gap_mean_m"] < 0.03



def test_the_walk_brax_simulates_is_physical_where_the_captured_one_is_not(
        checkpoints, library: MotionLibrary) -> None:
    """The server's tracker follows the walk for 10 s (its q recorded by `make_rollout`'s
    `record_q`: the state whose forward kinematics are the positions it returns). The
    motion Brax made asks nothing of the floor it cannot give; the captured walk does, in a
    third of its frames (docs/data.md)."""
    rollout = make_rollout(load_tracker(checkpoints / DEFAULT_DIR.name), None, record_q=True)
    (q, qd, target), _ = reference(library, "walk", 31)
    pos, sim_q = rollout(q[0], qd[0], target, jax.random.PRNGKey(0))
    np.testing.assert_allclose(forward_kinematics(np.asarray(sim_q, np.float64))[0],
                               np.asarray(pos), atol=1e-4)
    simulated = simulated_motion(rollout, library, "walk")
    assert simulated.num_frames == 301  # up for the whole 10 s
    assert summarize(clip_dynamics(simulated))["violating_share"] == 0.0
    assert summarize(clip_dynamics(library.motion("walk", 10.0)))["violating_share"] > 0.25


def test_bench_prints_the_summaries_and_draws_the_figure(tmp_path, capsys) -> None:
    """`python -m bench.clip_dynamics --no-simulation`: the table, then one JSON line."""
    from bench.clip_dynamics import main

    figure = tmp_path / "dynamics.png"
    assert main(["--no-simulation", "--clips", "walk", "run", "--seconds", "2", "--json",
                 "--plot", str(figure)]) == 0
    result = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert set(result["clips"]) == {"walk", "run"}
    run = result["clips"]["run"]["reference"]
    assert run["frames"] == 57 and run["flight_frames"] > 20  # 2 s at 30 fps, edges left out
    assert figure.stat().st_size > 10_000
