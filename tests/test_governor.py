"""The reference governor (core/skills/governor.py): targets moved towards the body."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from core.checkpoint import load_json, load_tensors
from core.sim.simulator import humanoid_state, load_system
from core.skills.checkpoint import DEFAULT_DIR, _start_line, command_flags, load_tracker
from core.skills.evaluate import reference
from core.skills.governor import governed_checkpoint, governed_target, main
from core.skills.model import SkillCVAE
from core.skills.observation import LinkState
from core.skills.tracker import TrackTarget, policy


def _target(pelvis_xy: tuple[float, float], lift: float = 0.0) -> TrackTarget:
    """A target of 13 links in a row along y whose present pelvis is at `pelvis_xy`, the next
    frame 0.03 m further along x; rotations, velocities and joints recognisable numbers."""
    pos = np.zeros((13, 3), np.float32)
    pos[:, 1] = np.arange(13) * 0.1
    pos[:, 2] = 0.9 + lift
    pos[:, :2] += pelvis_xy
    rot = np.tile(np.array([1.0, 0.0, 0.0, 0.0], np.float32), (13, 1))
    vel, ang = np.full((13, 3), 0.7, np.float32), np.full((13, 3), -0.2, np.float32)
    current = LinkState(jnp.asarray(pos), jnp.asarray(rot), jnp.asarray(vel), jnp.asarray(ang))
    links = current._replace(pos=current.pos + jnp.array([0.03, 0.0, 0.0]))
    return TrackTarget(links, jnp.full(28, 0.1), jnp.full(28, 0.5), current)


def test_a_far_target_is_moved_to_the_reach_and_a_near_one_is_left_alone():
    """A target pelvis 0.3 m off along x and 0.4 m along y (0.5 m away) is moved along that
    line to 0.05 m away, both frames by the same vector (their 0.03 m apart kept), heights,
    rotations, velocities and joints untouched; one 0.04 m away is returned as it is."""
    body = jnp.array([1.0, 2.0, 0.85])
    far = _target((1.3, 2.4), lift=0.05)
    governed = governed_target(far, body, 0.05)
    offset = np.asarray(governed.current.pos[0, :2] - body[:2])
    np.testing.assert_allclose(offset, [0.03, 0.04], atol=1e-6)
    shift = np.asarray(far.current.pos - governed.current.pos)
    np.testing.assert_allclose(shift, np.tile([0.27, 0.36, 0.0], (13, 1)), atol=1e-6)
    np.testing.assert_allclose(np.asarray(far.links.pos - governed.links.pos), shift, atol=1e-6)
    for name in ("rot", "vel", "ang"):
        np.testing.assert_array_equal(getattr(governed.current, name), getattr(far.current, name))
    np.testing.assert_array_equal(governed.joints, far.joints)
    np.testing.assert_array_equal(governed.rates, far.rates)
    near = _target((1.04, 2.0))
    np.testing.assert_array_equal(governed_target(near, body, 0.05).links.pos, near.links.pos)


def test_gradients_through_the_governor_are_finite_even_on_the_body():
    """Training differentiates through it: the gradient with respect to the body's position
    is finite with the target right on the body (where a plain norm's is NaN) and, beyond
    the reach, moves the governed target with the body."""
    def governed_x(body_x):
        body = jnp.array([body_x, 2.0, 0.85])
        return governed_target(_target((1.0, 2.0)), body, 0.05).current.pos[0, 0]

    assert np.isfinite(jax.grad(governed_x)(1.0))
    assert jax.grad(governed_x)(1.5) == pytest.approx(1.0, abs=1e-5)


def test_the_policy_is_unchanged_within_the_reach_and_changed_beyond_it(library):
    """The server's tracker with a governor of 1 km acts exactly as without; at 0.05 m, on a
    walk frame whose reference has been carried 0.3 m away, it acts differently, and as if
    the reference had been carried only 0.05 m."""
    tracker = load_tracker(DEFAULT_DIR)
    (q, qd, ref), _ = reference(library, "walk", 3)
    target = jax.tree.map(lambda x: x[1], ref)
    sim = load_system(tracker.sim_config)
    # Compiled: Brax's init run op by op takes 27 s, compiled 6 s.
    state = jax.jit(lambda q0, qd0: humanoid_state(tracker.sim_config, sim, q0, qd0))(
        q[0], qd[0])

    def act(reach, carry):
        model = SkillCVAE(replace(tracker.skill_config, target_reach_m=reach))
        shift = jnp.array([carry, 0.0, 0.0])
        carried = target._replace(links=target.links._replace(pos=target.links.pos + shift),
                                  current=target.current._replace(
                                      pos=target.current.pos + shift))
        return np.asarray(policy(model, tracker.params, tracker.norm, state, carried,
                                 None).pd_targets)

    base = act(None, 0.3)
    np.testing.assert_array_equal(act(1000.0, 0.3), base)
    governed = act(0.05, 0.3)
    assert np.abs(governed - base).max() > 1e-2
    # The body starts on the frame's pelvis, so the governed target is 0.05 m along x.
    np.testing.assert_allclose(governed, act(None, 0.05), atol=1e-4)


def test_a_governed_copy_of_a_checkpoint_loads_with_the_reach_and_the_same_weights(
        tmp_path: Path):
    """`python -m core.skills.governor` copies the weights, sets the reach in the skill
    settings, names its source and the command in its card; the card's command line of a
    training run continued from it names --target-reach, and its start line the governor's
    command; a negative reach is refused."""
    out = tmp_path / "governed"
    main(["--reach", "0.05", "--out", str(out), str(DEFAULT_DIR)])
    loaded = load_tracker(out)
    assert loaded.skill_config.target_reach_m == 0.05
    assert load_json(out / "config.json")["governed_from"] == str(DEFAULT_DIR)
    source = load_tensors(DEFAULT_DIR / "params.safetensors")["params"]
    copied = load_tensors(out / "params.safetensors")["params"]
    jax.tree.map(np.testing.assert_array_equal, copied, source)
    assert f"--reach 0.05 --out {out} {DEFAULT_DIR}" in (out / "card.md").read_text()
    assert "--target-reach 0.05" in command_flags(load_json(out / "config.json"))
    # A run continued from the copy names, on its card, how the copy was made.
    started = _start_line({"init_from": str(out), "skill": {}})
    assert f"itself made by `.venv/bin/python -m core.skills.governor --reach 0.05 --out {out} "\
        f"{DEFAULT_DIR}`" in started
    with pytest.raises(ValueError, match="negative"):
        governed_checkpoint(DEFAULT_DIR, tmp_path / "bad", -0.1)
