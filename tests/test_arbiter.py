"""The look-ahead arbiter: candidates simulated ahead, the one that stays closest run."""

from __future__ import annotations

import shlex
from dataclasses import replace

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from core.data.library import MotionLibrary
from core.sim.falls import body_error, has_fallen
from core.sim.perturbation import PerturbationConfig, box_hits_body
from core.sim.simulator import humanoid_state, load_system
from core.skills.arbiter import (
    ARBITER_FILE,
    UNGOVERNED_REACH_M,
    ArbiterConfig,
    Candidates,
    is_arbiter,
    load_arbiter,
    main,
    make_arbitrated_rollout,
    pad_reference,
    save_arbiter,
)
from core.skills.checkpoint import DEFAULT_DIR, LoadedTracker, load_tracker
from core.skills.evaluate import make_rollout, reference
from core.skills.tracker import policy

X = jnp.asarray([1.0, 0.0, 0.0])  # [m] the world's x axis

SECONDS = 3.0


@pytest.fixture(scope="module")
def server() -> LoadedTracker:
    return load_tracker(DEFAULT_DIR)


def silenced(tracker: LoadedTracker) -> LoadedTracker:
    """The tracker with its decoder's offsets zero: the hand-written controller it learnt a
    residual on (the target's PD feed-forward plus the balance feedback), which drifts off
    the walk."""
    params = {"params": {**tracker.params["params"],
                         "decoder": jax.tree.map(jnp.zeros_like,
                                                 tracker.params["params"]["decoder"])}}
    return tracker._replace(params=params)


def test_each_candidate_acts_as_its_own_tracker(library: MotionLibrary,
                                               server: LoadedTracker):
    """Index k gives candidate k's PD targets, its governor reach included: the server's
    governed, the same weights ungoverned, and the silenced decoder differ, and each equals
    what the tracker alone computes."""
    config = replace(server.skill_config, target_reach_m=None)
    ungoverned = server._replace(skill_config=config, model=server.model.clone(config=config))
    trackers = [server, ungoverned, silenced(server)]
    candidates = Candidates(trackers)
    assert len(candidates) == 3
    np.testing.assert_allclose(np.asarray(candidates.reach),
                               [server.skill_config.target_reach_m, UNGOVERNED_REACH_M,
                                server.skill_config.target_reach_m])
    assert candidates.model.config.target_reach_m is None  # reaches are applied as data
    (q, qd, ref), _ = reference(library, "walk", 2)
    state = humanoid_state(server.sim_config, load_system(server.sim_config), q[0], qd[0])
    # The governor acts only on a target more than its reach from the body: shift it 0.3 m.
    target = jax.tree.map(lambda x: x[1], ref)
    target = target._replace(links=target.links._replace(pos=target.links.pos + 0.3 * X),
                             current=target.current._replace(
                                 pos=target.current.pos + 0.3 * X))
    pd_targets = jax.jit(candidates.pd_targets)
    outputs = [np.asarray(pd_targets(jnp.int32(k), state, target)) for k in range(3)]
    for tracker, output in zip(trackers, outputs, strict=True):
        own = policy(tracker.model, tracker.params, tracker.norm, state, target, None)
        np.testing.assert_allclose(output, np.asarray(own.pd_targets), atol=1e-5)
    assert min(np.abs(a - b).max() for i, a in enumerate(outputs)
               for b in outputs[i + 1:]) > 1e-3


def test_candidates_must_share_shape_and_settings(server: LoadedTracker):
    with pytest.raises(ValueError, match="at least one"):
        Candidates([])
    slower = server._replace(sim_config=replace(server.sim_config, substeps=4))
    with pytest.raises(ValueError, match="simulation setting"):
        Candidates([server, slower])
    other_gain = server._replace(skill_config=replace(server.skill_config, kl_weight=0.5))
    with pytest.raises(ValueError, match="weights and governor reach"):
        Candidates([server, other_gain])


def test_an_arbitrated_tracker_round_trips_through_its_directory(tmp_path, server):
    out = tmp_path / "arbitrated"
    config = ArbiterConfig(horizon=12, trigger_error_m=0.07)
    save_arbiter(out, [DEFAULT_DIR, DEFAULT_DIR], config)
    assert is_arbiter(out) and not is_arbiter(DEFAULT_DIR)
    trackers, candidates, loaded = load_arbiter(out)
    assert loaded == config and len(candidates) == 2
    np.testing.assert_array_equal(
        np.asarray(jax.tree.leaves(trackers[1].params)[0]),
        np.asarray(jax.tree.leaves(server.params)[0]))
    # The card's command line writes the same arbiter again.
    written = (out / ARBITER_FILE).read_text()
    card = (out / "card.md").read_text()
    command = card.split("- Command: `")[1].split("`")[0]
    assert "--horizon 12 --trigger-error-m 0.07" in command
    (out / ARBITER_FILE).unlink()
    main(shlex.split(command)[3:])
    assert (out / ARBITER_FILE).read_text() == written


def test_padding_repeats_the_last_reference_entry(library: MotionLibrary):
    (_, _, ref), _ = reference(library, "walk", 5)
    padded = pad_reference(ref, 3)
    assert padded.links.pos.shape[0] == 8
    np.testing.assert_array_equal(np.asarray(padded.joints[:5]), np.asarray(ref.joints))
    for extra in range(5, 8):
        np.testing.assert_array_equal(np.asarray(padded.links.pos[extra]),
                                      np.asarray(ref.links.pos[-1]))


def test_arbiter_keeps_on_the_walk_a_character_its_first_candidate_drifts_off(
        library: MotionLibrary, server: LoadedTracker):
    """Candidate 0 (the hand-written controller) alone drifts ever further off the walk;
    with the trained tracker as candidate 1, the arbiter compares them once the body is off
    the reference, switches, and the character comes back to the walk."""
    frames = round(SECONDS * 30) + 1
    (q, qd, ref), _ = reference(library, "walk", frames)
    key = jax.random.PRNGKey(0)
    ref_pos = np.asarray(ref.links.pos[1:])
    alone = np.asarray(body_error(
        np.asarray(make_rollout(silenced(server), None)(q[0], qd[0], ref, key)), ref_pos))
    assert alone.mean() > 0.25 and alone[-10:].mean() > 0.5  # measured 0.32 m, 0.74 m

    config = ArbiterConfig(horizon=15, hold=5, trigger_error_m=0.05)
    rollout = make_arbitrated_rollout(Candidates([silenced(server), server]), config, None,
                                      record_choice=True)
    pos, chosen, compared = (np.asarray(x) for x in rollout(q[0], qd[0], ref, key))
    error = np.asarray(body_error(pos, ref_pos))
    assert not np.asarray(has_fallen(pos, ref_pos)).any()
    assert error.mean() < 0.5 * alone.mean()  # measured 0.12 m
    assert error[-10:].mean() < 0.15  # back on the walk (0.08 m), where alone is 0.74 m off
    first = int(np.argmax(compared))
    assert compared.any() and first > 0  # nothing is compared while the body is on track
    assert (chosen[:first] == 0).all()  # candidate 0 runs until then
    assert np.mean(chosen[first:] == 1) > 0.7  # then mostly the tracker (0.81)
    # A choice is made only every `hold` steps and holds in between.
    assert (np.flatnonzero(compared) % config.hold == 0).all()
    assert all(len(set(chosen[k:k + config.hold])) == 1
               for k in range(0, len(chosen), config.hold))


def test_after_hit_steps_compares_only_after_the_box_hits(library: MotionLibrary,
                                                          server: LoadedTracker):
    """With `after_hit_steps`, a zero trigger compares candidates at every step of the
    window after each hit of the box and at no other (two copies of the server's tracker:
    the motion is the tracker's own, so its hits are those of the plain rollout)."""
    frames = 61  # 2 s: two throws
    (q, qd, ref), _ = reference(library, "walk", frames)
    key = jax.random.PRNGKey(1004)
    pos, box_pos, box_vel = make_rollout(server, PerturbationConfig(), record_box=True)(
        q[0], qd[0], ref, key)
    previous = np.concatenate([np.zeros((1, 3)), np.asarray(box_vel)[:-1]])
    hits = [t for t in range(frames - 1)
            if box_hits_body(box_pos[t], box_vel[t], previous[t], pos[t])]
    assert hits  # measured: steps 38 and 39 (the first throw is at step 30)
    config = ArbiterConfig(horizon=5, hold=1, trigger_error_m=0.0, after_hit_steps=4)
    rollout = make_arbitrated_rollout(Candidates([server, server]), config,
                                      PerturbationConfig(), record_choice=True)
    _, _, compared = rollout(q[0], qd[0], ref, key)
    alert = sorted({t + k for t in hits for k in range(1, config.after_hit_steps + 1)})
    assert np.flatnonzero(np.asarray(compared)).tolist() == [t for t in alert
                                                             if t < frames - 1]
