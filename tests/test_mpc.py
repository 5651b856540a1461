"""Offline MPC through Brax (core/skills/mpc.py): its gradient steps lower the window cost,
and the committed offsets track better than the hand-written controller alone."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from bench.tracker_mpc import plot
from core.data.library import load_library
from core.sim.simulator import SimConfig, init, load_system
from core.skills.evaluate import reference
from core.skills.mpc import MPCConfig, make_functions, optimise_clip

FAST_SIM = SimConfig(substeps=4)  # 120 Hz keeps the gradients quick to compile
CONFIG = MPCConfig(window=6, commit=3, iterations=4, learning_rate=0.05)


@pytest.fixture(scope="module")
def walk():
    (q, qd, ref), _ = reference(load_library(), "walk", 6 + CONFIG.window + 1)
    return q, qd, ref


def test_mpc_lowers_the_window_cost_and_tracks_better_than_no_offsets(walk, tmp_path):
    q, qd, ref = walk
    sys = load_system(FAST_SIM)
    result = optimise_clip(CONFIG, FAST_SIM, sys, ref, q[0], qd[0], steps=6, progress=False)
    assert result.offsets.shape == (6, 28) and result.fell_at_s is None
    # Adam found a lower cost than each window's warm start (the best iterate is kept, so
    # only a real descent step makes this strict).
    assert np.all(result.window_loss_after < result.window_loss_before)
    assert np.abs(result.offsets).max() > 1e-3
    # The same steps with zero offsets (the hand-written controller alone) track worse.
    _, commit = make_functions(CONFIG, FAST_SIM, sys, ref)
    state = jax.jit(lambda a, b: init(FAST_SIM, sys, a, b))(q[0], qd[0])
    zero_errors = []
    for t0 in (0, 3):
        state, errors = commit(state, t0, jnp.zeros((3, 28)))
        zero_errors.extend(np.asarray(errors))
    assert result.body_error_m.mean() < np.mean(zero_errors)
    # bench.tracker_mpc's figure of it.
    plot({"walk": result}, FAST_SIM.control_hz, tmp_path / "mpc" / "errors.png")
    assert (tmp_path / "mpc" / "errors.png").stat().st_size > 10_000


def test_steps_must_fit_the_commit_and_the_reference(walk):
    q, qd, ref = walk
    sys = load_system(FAST_SIM)
    with pytest.raises(ValueError, match="multiple of commit"):
        optimise_clip(CONFIG, FAST_SIM, sys, ref, q[0], qd[0], steps=5, progress=False)
    with pytest.raises(ValueError, match="multiple of commit"):
        optimise_clip(CONFIG, FAST_SIM, sys, ref, q[0], qd[0], steps=30, progress=False)
