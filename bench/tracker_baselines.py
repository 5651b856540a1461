"""Yardsticks for the tracker: how long controllers without a learnt policy keep a clip up.

    .venv/bin/python -m bench.tracker_baselines [--clip walk] [--seconds 10] [--samples 128]
        [--elites 16] [--no-sampling] [--json]

From the clip's first frame, with the simulation the tracker uses:
- feedforward: PD targets q*_{t+1} + kd/kp qd*_{t+1}, what the warm start imitates.
- gravity: the same plus the gravity compensation of core/skills/support.py.
- balance: feed-forward plus the hand-written balance feedback of core/skills/balance.py.
- sampling: a SAMCON-style search (Liu et al. 2010) on top of `balance`: every 3 control
  steps, `samples` constant PD-target offsets (0.1 rad noise plus half the parent's offset)
  are simulated from the `elites` best states so far, and the `elites` with the lowest
  tracking cost are kept. Open loop and found for one clip: not a controller, a measure of
  how far a search over PD targets gets with this character and these gains.
Prints one line per controller; with --json, a last line {controller: summary}.
"""

from __future__ import annotations

import argparse
import functools
import json
import time
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from tqdm import tqdm

from core.character.skeleton import SKELETON
from core.data.library import load_library
from core.rotations import heading_angle, quat_rotate
from core.sim.simulator import SimConfig, control_step, humanoid_q, init, load_system
from core.skills.balance import NO_FEEDBACK, UP, BalanceGains, balance_feedback, wrap
from core.skills.evaluate import reference, tracking_summary
from core.skills.observation import LinkState
from core.skills.support import gravity_offsets
from core.skills.tracker import pd_feedforward_targets, sim_link_state

SEGMENT = 3  # control steps per sampled offset (0.1 s, as in SAMCON)
OFFSET_NOISE = 0.1  # [rad] per hinge, per sample


def tracking_cost(sim: LinkState, ref: LinkState) -> jax.Array:
    """() the sampling search's cost of one state: body-position error plus pose (root
    relative), velocity, heading and pelvis tilt errors [m, m/s, rad]."""
    position = jnp.linalg.norm(sim.pos - ref.pos, axis=-1).mean()
    pose = jnp.linalg.norm((sim.pos - sim.pos[0]) - (ref.pos - ref.pos[0]), axis=-1).mean()
    velocity = jnp.linalg.norm(sim.vel - ref.vel, axis=-1).mean()
    heading = jnp.abs(wrap(heading_angle(sim.rot[0]) - heading_angle(ref.rot[0])))
    tilt = jnp.linalg.norm(quat_rotate(sim.rot[0], UP) - quat_rotate(ref.rot[0], UP))
    return position + 2.0 * pose + 0.05 * velocity + 0.3 * heading + 0.5 * tilt


class Clip(NamedTuple):
    q: jax.Array  # (T + 1, 35)
    qd: jax.Array  # (T + 1, 34)
    links: LinkState  # (T + 1, 13, ...)
    feedforward: jax.Array  # (T, 28) [rad] PD targets of step t -> t + 1


def load_clip(name: str, seconds: float) -> Clip:
    (q, qd, ref), own = reference(load_library(), name, round(seconds * 30) + 1)
    q, qd, links = q[:own], qd[:own], jax.tree.map(lambda x: x[:own], ref.links)
    return Clip(q, qd, links, pd_feedforward_targets(ref.joints[1:own], ref.rates[1:own]))


class Controller(NamedTuple):
    """What is added to the feed-forward PD targets."""

    gains: BalanceGains = NO_FEEDBACK  # hand-written balance feedback
    gravity: float = 0.0  # times the gravity-compensation offsets


def controlled_step(sim_config: SimConfig, sys: Any, clip: Clip, controller: Controller,
                    state: Any, t: jax.Array, offset: jax.Array) -> tuple[Any, jax.Array]:
    """One control step t -> t + 1: feed-forward + feedback + gravity compensation + offset
    (28,) [rad]; returns the new state and its link positions (13, 3)."""
    ref = jax.tree.map(lambda x: x[t], clip.links)
    targets = (clip.feedforward[t] + offset
               + balance_feedback(sim_link_state(state), ref, controller.gains)
               + controller.gravity * gravity_offsets(humanoid_q(state)))
    state = control_step(sim_config, sys, state, targets)
    return state, sim_link_state(state).pos


def closed_loop(sim_config: SimConfig, sys: Any, clip: Clip, controller: Controller
                ) -> np.ndarray:
    """Link positions (T, 13, 3) of the feed-forward (+ feedback, + gravity) controller."""
    no_offset = jnp.zeros(SKELETON.act_size)

    @jax.jit
    def rollout(controller):
        state = init(sim_config, sys, clip.q[0], clip.qd[0])
        return jax.lax.scan(
            lambda s, t: controlled_step(sim_config, sys, clip, controller, s, t, no_offset),
            state, jnp.arange(clip.feedforward.shape[0]))[1]

    return np.asarray(rollout(controller))


def sampling_search(sim_config: SimConfig, sys: Any, clip: Clip, controller: Controller,
                    samples: int, elites: int, key: jax.Array) -> np.ndarray:
    """Link positions (T', 13, 3) along the best elite's lineage, T' = whole segments."""
    parent = np.arange(samples) % elites  # the elite each sample starts from

    @jax.jit
    def segment(states, offsets, t0):
        def simulate(args):
            state, offset = args
            return jax.lax.scan(
                lambda s, t: controlled_step(sim_config, sys, clip, controller, s, t, offset),
                state, t0 + jnp.arange(SEGMENT))

        # One sample after another: vmapped Brax rollouts are slower on two cores.
        starts = jax.tree.map(lambda x: x[parent], states)
        states, pos = jax.lax.map(simulate, (starts, offsets))
        ref = jax.tree.map(lambda x: x[t0 + SEGMENT], clip.links)
        costs = jax.vmap(lambda s: tracking_cost(sim_link_state(s), ref))(states)
        return states, pos, jnp.where(jnp.isfinite(costs), costs, jnp.inf)

    start = init(sim_config, sys, clip.q[0], clip.qd[0])
    states = jax.tree.map(lambda x: jnp.broadcast_to(x, (elites, *x.shape)), start)
    offsets = jnp.zeros((elites, SKELETON.act_size))
    lineage = np.zeros((elites, 0, SKELETON.num_links, 3))  # each elite's positions so far
    for k in tqdm(range(clip.feedforward.shape[0] // SEGMENT), desc="segments"):
        key, noise_key = jax.random.split(key)
        proposals = 0.5 * offsets[parent] + OFFSET_NOISE * jax.random.normal(
            noise_key, (samples, SKELETON.act_size))
        new, pos, costs = segment(states, proposals, k * SEGMENT)
        best = np.argsort(np.asarray(costs))[:elites]
        states = jax.tree.map(functools.partial(jnp.take, indices=best, axis=0), new)
        offsets = proposals[best]
        lineage = np.concatenate([lineage[parent[best]], np.asarray(pos)[best]], axis=1)
    return lineage[0]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--clip", default="walk")
    parser.add_argument("--seconds", type=float, default=10.0)
    parser.add_argument("--samples", type=int, default=128)
    parser.add_argument("--elites", type=int, default=16)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--no-sampling", action="store_true")
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args()
    sim_config = SimConfig()
    sys = load_system(sim_config)
    clip = load_clip(args.clip, args.seconds)
    ref_pos = np.asarray(clip.links.pos[1:])
    balance = Controller(gains=BalanceGains())
    runs = {"feedforward": lambda: closed_loop(sim_config, sys, clip, Controller()),
            "gravity": lambda: closed_loop(sim_config, sys, clip, Controller(gravity=1.0)),
            "balance": lambda: closed_loop(sim_config, sys, clip, balance)}
    if not args.no_sampling:
        runs["sampling"] = lambda: sampling_search(sim_config, sys, clip, balance,
                                                   args.samples, args.elites,
                                                   jax.random.PRNGKey(args.seed))
    results = {}
    for name, run in runs.items():
        start = time.perf_counter()
        pos = run()
        summary = tracking_summary(pos, ref_pos[: len(pos)])
        summary["error_at_1s_m"] = (float(np.linalg.norm(pos[29] - ref_pos[29], axis=-1).mean())
                                    if len(pos) >= 30 else None)
        summary["wall_s"] = time.perf_counter() - start
        results[name] = summary
        fall = f"fell at {summary['first_fall_s']:.2f} s" if summary["fell"] else "no fall"
        at_1s = summary["error_at_1s_m"]
        at_1s = "-" if at_1s is None else f"{at_1s:.3f} m"
        print(f"{args.clip} {name:12s} mean {summary['mean_error_m']:.3f} m  at 1 s {at_1s}  "
              f"{fall}  ({summary['wall_s']:.0f} s)", flush=True)
    if args.json:
        print(json.dumps({"clip": args.clip, "samples": args.samples, "elites": args.elites,
                          **results}))


if __name__ == "__main__":
    main()
