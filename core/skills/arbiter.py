"""A look-ahead arbiter: candidate controllers simulated ahead, the one that stays closest kept.

After a box hits the walking character, the tracker either walks on or falls seconds later
(docs/tracker.md, sessions 41-47), and which controller survives a given hit differs from
tracker to tracker. The simulation is the character's world, so it can serve as its own
model: whenever the body is off its reference by more than `trigger_error_m`, each candidate
(a tracker's weights with its governor reach) is simulated `horizon` control steps ahead from
the present state, tracking the same reference, and the one whose look-ahead ends nearest
the reference (a fall counting as far) runs the next `hold` steps. Below the trigger the
first candidate runs alone and nothing is simulated ahead, so undisturbed tracking costs
what it did. With `after_hit_steps`, candidates are compared only in the steps after the
box hits the body: a low trigger then costs nothing where nothing hits.

What the look-ahead knows: the present state of the world, a box in flight included, and the
reference ahead (the plan); not the boxes thrown later (the evaluation throws them from
outside the simulation, `core.sim.perturbation.launch`).

An arbitrated tracker is a directory with `arbiter.json` (the config and the candidates'
checkpoint directories, relative to it) and a card, written by

    .venv/bin/python -m core.skills.arbiter --out DIR [--horizon 30 ...] CANDIDATE ...

and read by `load_arbiter`; `bench.tracker --tracker DIR` evaluates it.
"""

from __future__ import annotations

import argparse
import os
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from core.character.skeleton import SKELETON
from core.checkpoint import load_json, save_json
from core.sim.falls import body_error, has_fallen
from core.sim.perturbation import (
    PerturbationConfig,
    box_hits_body,
    box_motion,
    throw_on_schedule,
)
from core.sim.simulator import SimConfig, control_step, humanoid_state, load_system
from core.skills.checkpoint import LoadedTracker, load_tracker
from core.skills.governor import governed_target
from core.skills.tracker import TrackTarget, policy, sim_link_state

UNGOVERNED_REACH_M = 1e3  # [m] a reach no target is ever that far from: the governor is off


@dataclass(frozen=True)
class ArbiterConfig:
    """When and how far candidates are simulated ahead."""

    horizon: int = 30  # control steps each candidate is simulated ahead (1 s)
    hold: int = 5  # control steps a choice runs before the next one is made
    # [m] body error above which candidates are compared: above the walking clips' errors
    # without boxes (0.077 m at most, at the walk's start), so that undisturbed tracking
    # simulates nothing ahead; at 0.05 m the walk's first second cost 0.86 s instead of
    # 0.05 s (docs/tracker.md, session 48).
    trigger_error_m: float = 0.08
    # [m] what a fall within the look-ahead adds to its score (the head more than 0.5 m below
    # the reference's: core/sim/falls.py): more than any error a standing body reaches
    fall_penalty_m: float = 10.0
    # Control steps after the box hits the body (core.sim.perturbation.box_hits_body) during
    # which candidates may be compared; 0: whenever the trigger says, hit or not. With it,
    # tracking that nothing has hit simulates nothing ahead, whatever its error, so the
    # trigger can be low.
    after_hit_steps: int = 0


DEFAULT_ARBITER = ArbiterConfig()


class Candidates:
    """K trackers' weights, one tree each, with their governor reaches (K,) [m]; candidate 0
    is the one that runs undisturbed. Every candidate must share one network shape and one
    simulation setting."""

    def __init__(self, trackers: list[LoadedTracker]):
        if not trackers:
            raise ValueError("an arbiter needs at least one candidate")
        first = trackers[0]
        shapes = jax.tree.map(jnp.shape, first.params)
        for tracker in trackers[1:]:
            if jax.tree.map(jnp.shape, tracker.params) != shapes:
                raise ValueError("candidates must share one network shape")
            if tracker.sim_config != first.sim_config:
                raise ValueError("candidates must share one simulation setting")
            if (replace(tracker.skill_config, target_reach_m=None)
                    != replace(first.skill_config, target_reach_m=None)):
                raise ValueError("candidates may differ only in weights and governor reach")
        # One ungoverned module for all: each candidate's reach is applied as data.
        self.model = first.model.clone(config=replace(first.skill_config, target_reach_m=None))
        self.sim_config = first.sim_config
        self.params = tuple(t.params for t in trackers)
        self.norm = tuple(t.norm for t in trackers)
        self.reach = jnp.asarray([UNGOVERNED_REACH_M if t.skill_config.target_reach_m is None
                                  else t.skill_config.target_reach_m for t in trackers],
                                 jnp.float32)

    def __len__(self) -> int:
        return int(self.reach.shape[0])

    def pd_targets(self, index: jax.Array, state: Any, target: TrackTarget) -> jax.Array:
        """(28,) [rad] candidate `index`'s PD targets for tracking `target` from `state`."""
        governed = governed_target(target, sim_link_state(state).pos[0], self.reach[index])

        # A branch per candidate, each with its own weights: picking them out of weights
        # stacked along a candidate axis copied them at every step, and tracking without
        # look-ahead cost 2.5 times the plain tracker's (docs/tracker.md, session 49).
        def branch(params: Any, norm: Any):
            return lambda: policy(self.model, params, norm, state, governed, None).pd_targets

        return jax.lax.switch(index, [branch(p, n) for p, n in zip(self.params, self.norm,
                                                                    strict=True)])


class Choice(NamedTuple):
    """The arbiter's running state between control steps."""

    candidate: jax.Array  # () int32: the candidate that runs this step
    hold_left: jax.Array  # () int32: steps before the next choice is due (<= 0: now)
    box_velocity: jax.Array  # (3,) [m/s] the box's after the last step (zero without a box)
    alert_left: jax.Array  # () int32: steps left of the alert after the last hit (<= 0: none)


# A choice due at once, nothing hit yet.
# (NumPy values: a module that computes with JAX on import breaks `core.cpu_cores` pinning.)
FIRST_CHOICE = Choice(np.int32(0), np.int32(0), np.zeros(3, np.float32), np.int32(0))


def look_ahead_scores(config: ArbiterConfig, candidates: Candidates, sim_config: SimConfig,
                      sys: Any, state: Any, ahead: TrackTarget) -> jax.Array:
    """(K,) [m] each candidate's score from `state` over the reference entries `ahead`
    (horizon, ...): its body error at the look-ahead's last step, plus `fall_penalty_m` if
    it fell on the way. Lower is better."""

    def simulate(index: jax.Array) -> jax.Array:
        def step(state, target):
            targets = candidates.pd_targets(index, state, target)
            state = control_step(sim_config, sys, state, targets)
            return state, sim_link_state(state).pos

        _, pos = jax.lax.scan(step, state, ahead)
        ref = ahead.links.pos
        fell = jnp.any(has_fallen(pos, ref))
        last = body_error(pos[-1], ref[-1])
        return jnp.where(jnp.isfinite(last), last, jnp.inf) + config.fall_penalty_m * fell

    # One after another (lax.map), not vmapped: batched, each candidate pays for the others'
    # contact-solver work and selects (2.3 times slower on the walk with boxes, as measured
    # in training too).
    return jax.lax.map(simulate, jnp.arange(len(candidates)))


def choose(config: ArbiterConfig, candidates: Candidates, sim_config: SimConfig, sys: Any,
           state: Any, ahead: TrackTarget, choice: Choice) -> tuple[Choice, jax.Array]:
    """The choice for the control step from `state` whose next `horizon` targets are `ahead`
    (horizon, ...; the first is this step's), and whether candidates were simulated ahead.
    A choice is due when the last one's `hold` is over; it compares candidates only if the
    body is then off the reference of the present frame (`ahead.current` of the first) by
    more than the trigger, has not fallen and (with `after_hit_steps`) was hit by the box
    lately, and falls back to candidate 0 otherwise (a branch: the look-ahead is paid only
    when it is made)."""
    due = choice.hold_left <= 0
    pos, present = sim_link_state(state).pos, ahead.current.pos[0]
    alert = (choice.alert_left > 0) if config.after_hit_steps > 0 else True
    # Nothing is compared once the body has fallen: no candidate gets it up again.
    compare = (due & alert & (body_error(pos, present) > config.trigger_error_m)
               & ~has_fallen(pos, present))

    def nearest() -> jax.Array:
        scores = look_ahead_scores(config, candidates, sim_config, sys, state, ahead)
        return jnp.argmin(scores).astype(jnp.int32)

    best = jax.lax.cond(compare, nearest, lambda: jnp.int32(0))
    return choice._replace(candidate=jnp.where(due, best, choice.candidate),
                           hold_left=jnp.where(due, config.hold, choice.hold_left) - 1), compare


def after_step(config: ArbiterConfig, state: Any, choice: Choice) -> Choice:
    """`choice` with the box's velocity and the alert updated from the state after a
    control step: the alert lasts `after_hit_steps` from the box's last hit."""
    if state.qd.shape[-1] == SKELETON.qd_size:  # no box in this system: nothing hits
        return choice._replace(alert_left=choice.alert_left - 1)
    box_position, box_velocity = box_motion(state)
    hit = box_hits_body(box_position, box_velocity, choice.box_velocity,
                        sim_link_state(state).pos)
    alert_left = jnp.where(hit, config.after_hit_steps, choice.alert_left - 1)
    return choice._replace(box_velocity=box_velocity, alert_left=alert_left)


def arbitrated_step(config: ArbiterConfig, candidates: Candidates, sim_config: SimConfig,
                    sys: Any, state: Any, ahead: TrackTarget, choice: Choice
                    ) -> tuple[Any, Choice, jax.Array]:
    """One control step from `state` towards `ahead`'s first target, by the candidate
    `choose` picks; returns the new state, the choice and whether candidates were simulated
    ahead. ahead: the next `horizon` targets (horizon, ...)."""
    choice, compared = choose(config, candidates, sim_config, sys, state, ahead, choice)
    target = jax.tree.map(lambda x: x[0], ahead)
    state = control_step(sim_config, sys, state,
                         candidates.pd_targets(choice.candidate, state, target))
    return state, after_step(config, state, choice), compared


def pad_reference(ref: TrackTarget, extra: int) -> TrackTarget:
    """`ref` (T, ...) with its last entry repeated `extra` times (T + extra, ...), so that a
    look-ahead from the last steps has a reference to follow (a clip's end holds still)."""
    return jax.tree.map(lambda x: jnp.concatenate([x, jnp.repeat(x[-1:], extra, axis=0)]), ref)


def make_arbitrated_rollout(candidates: Candidates, config: ArbiterConfig,
                            perturbation: PerturbationConfig | None, record_choice: bool = False):
    """jit-compiled rollout(q0 (35,), qd0 (34,), ref TrackTarget (T+1, ...), key) -> simulated
    link positions (T, 13, 3) [m], as `core.skills.evaluate.make_rollout`'s with the arbiter
    choosing the controller; with `record_choice` also the candidate run at each step (T,)
    and whether candidates were simulated ahead there (T,) bool."""
    sim_config = replace(candidates.sim_config, projectile=perturbation is not None)
    sys = load_system(sim_config)

    @jax.jit
    def rollout(q0: jax.Array, qd0: jax.Array, ref: TrackTarget, key: jax.Array):
        steps = ref.joints.shape[0] - 1
        padded = pad_reference(ref, config.horizon)

        def step(carry, t):
            state, key, choice = carry
            if perturbation is not None:
                key, throw_key = jax.random.split(key)
                state = throw_on_schedule(perturbation, sim_config, sys, state, t, throw_key)
            ahead = jax.tree.map(
                lambda x: jax.lax.dynamic_slice_in_dim(x, t + 1, config.horizon), padded)
            state, choice, compared = arbitrated_step(config, candidates, sim_config, sys,
                                                      state, ahead, choice)
            out = (sim_link_state(state).pos, choice.candidate, compared)
            return (state, key, choice), out if record_choice else out[0]

        start = (humanoid_state(sim_config, sys, q0, qd0), key, FIRST_CHOICE)
        _, out = jax.lax.scan(step, start, jnp.arange(steps))
        return out

    return rollout


ARBITER_FILE = "arbiter.json"


def is_arbiter(directory: Path) -> bool:
    """Whether `directory` holds an arbitrated tracker (else a plain checkpoint)."""
    return (directory / ARBITER_FILE).exists()


def arbiter_command(out: Path | str, candidates: list[Path] | list[str],
                    config: ArbiterConfig) -> str:
    """The command line that writes the arbitrated tracker `out` (its card quotes it)."""
    flags = "".join(f" --{name.replace('_', '-')} {value:g}"
                    for name, value in asdict(config).items()
                    if value != getattr(ArbiterConfig(), name))
    return (f".venv/bin/python -m core.skills.arbiter --out {out}{flags} "
            + " ".join(str(c) for c in candidates))


def save_arbiter(out: Path, candidates: list[Path], config: ArbiterConfig) -> None:
    """Write `out`/arbiter.json (the candidates' directories relative to `out`) and a card."""
    trackers = [load_tracker(c) for c in candidates]
    Candidates(trackers)  # refuses incompatible candidates before anything is written
    out.mkdir(parents=True, exist_ok=True)
    save_json(out / ARBITER_FILE, {
        "config": asdict(config),
        "candidates": [os.path.relpath(c.resolve(), out.resolve()) for c in candidates]})
    card = ["# Skill tracker: a look-ahead arbiter over trained trackers", "",
            "No weights of its own: the candidates below, each a trained tracker checkpoint, "
            "are simulated ahead whenever the body is off its reference"
            + (f" in the {config.after_hit_steps} control steps after the box hits it"
               if config.after_hit_steps > 0 else "")
            + ", and the one that stays closest runs (core/skills/arbiter.py).", "",
            f"- Command: `{arbiter_command(out, candidates, config)}`",
            f"- Settings: {settings_text(config)}",
            "- Candidates (the first runs undisturbed): "
            + ", ".join(f"`{c}` ({t.info['wall_seconds'] / 3600:.2f} h of optimiser time)"
                        for c, t in zip(candidates, trackers, strict=True)),
            "- Evaluation: see docs/tracker.md (`.venv/bin/python -m bench.tracker --tracker "
            f"{out}`)."]
    (out / "card.md").write_text("\n".join(card) + "\n")


def settings_text(config: ArbiterConfig) -> str:
    """'horizon 30, hold 5, ...': the config for a card."""
    return ", ".join(f"{name} {value:g}" for name, value in asdict(config).items())


def load_arbiter(directory: Path) -> tuple[list[LoadedTracker], Candidates, ArbiterConfig]:
    """The candidates' trackers (the first is the one that runs undisturbed), them together,
    and the config of the arbitrated tracker in `directory`."""
    data = load_json(directory / ARBITER_FILE)
    trackers = [load_tracker(directory / c) for c in data["candidates"]]
    return trackers, Candidates(trackers), ArbiterConfig(**data["config"])


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, required=True, help="directory to write")
    for name, value in asdict(ArbiterConfig()).items():
        parser.add_argument(f"--{name.replace('_', '-')}", type=type(value), default=value)
    parser.add_argument("candidates", type=Path, nargs="+",
                        help="tracker checkpoint directories, the undisturbed one first")
    args = parser.parse_args(argv)
    config = ArbiterConfig(**{name: getattr(args, name) for name in asdict(ArbiterConfig())})
    save_arbiter(args.out, args.candidates, config)
    print(f"wrote an arbiter over {len(args.candidates)} trackers to {args.out}")


if __name__ == "__main__":
    main()
