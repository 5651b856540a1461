"""Offline model-predictive control through Brax's gradients: how far does gradient-based
control get on a clip when nothing has to generalise?

On top of the hand-written controller (the target frame's PD feed-forward plus the hip and
ankle balance feedback, `core/skills/balance.py`), open-loop PD-target offsets u_t (28,)
[rad] are optimised by Adam through the differentiable simulation over a window of
`window` control steps starting from the simulated state; the first `commit` steps of the
best iterate are then simulated for real, and the window slides on (the rest of the
solution warm-starts the next window). The cost per step is the mean body-position error
to the reference (what the tracker is judged on), optionally the pose error relative to the
pelvis (which a lag behind the reference does not dominate), and a small penalty on the
offsets.

This is not a tracker (it costs about a minute of CPU per second of motion), but it tells
the learnt tracker's failures apart: if these offsets keep the character up, the simulation
and its gradients are good enough and the gap is the policy's learning; it is also a
teacher whose offsets a policy could imitate.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax
from tqdm import tqdm

from core.character.skeleton import SKELETON
from core.sim.falls import body_error, has_fallen
from core.sim.simulator import SimConfig, control_step, init, link_frames
from core.skills.balance import balance_feedback
from core.skills.tracker import TrackTarget, pd_feedforward_targets, sim_link_state
from core.skills.window_loss import pose_error


@dataclass(frozen=True)
class MPCConfig:
    """Sliding-window optimisation of PD-target offsets."""

    window: int = 30  # control steps each optimisation looks ahead (1 s at 30 Hz)
    commit: int = 10  # control steps simulated with each window's solution before sliding
    iterations: int = 12  # Adam steps per window (the best iterate is kept)
    learning_rate: float = 0.03  # [rad] Adam step size on the offsets
    max_grad_norm: float = 1.0  # gradient clipping per Adam step (contact spikes)
    offset_weight: float = 1e-3  # cost per mean squared offset [1/rad^2], keeps them small
    position_weight: float = 1.0  # cost per metre of mean world body-position error
    pose_weight: float = 0.0  # cost per metre of pelvis-relative pose error (pose_error)


class MPCResult(NamedTuple):
    """One clip's optimised rollout; T = committed control steps."""

    offsets: np.ndarray  # (T, 28) [rad] committed PD-target offsets
    body_error_m: np.ndarray  # (T,) [m] mean body-position error after each step
    fell_at_s: float | None  # [s] first fall (head 0.5 m below the reference's), or None
    window_loss_before: np.ndarray  # (W,) each window's cost at its warm start
    window_loss_after: np.ndarray  # (W,) and at its best iterate
    seconds: float  # wall time of the optimisation


def controller_targets(state: Any, target: TrackTarget, offsets: jax.Array) -> jax.Array:
    """PD targets (28,) [rad]: the hand-written controller (feed-forward + balance feedback
    against the present frame, as in the committed tracker) plus `offsets` (28,)."""
    return (pd_feedforward_targets(target.joints, target.rates)
            + balance_feedback(sim_link_state(state), target.current) + offsets)


def make_functions(config: MPCConfig, sim_config: SimConfig, sys: Any, ref: TrackTarget):
    """jit-compiled (window_cost_and_grad, commit) for time-major targets `ref` (T+1, ...),
    where entry t + 1 is what control step t is asked to reach."""

    def step(state: Any, t: jax.Array, offsets: jax.Array
             ) -> tuple[Any, tuple[jax.Array, jax.Array]]:
        target = jax.tree.map(lambda x: x[t + 1], ref)
        state = control_step(sim_config, sys, state, controller_targets(state, target, offsets))
        sim = sim_link_state(state)
        return state, (body_error(sim.pos, target.links.pos), pose_error(sim, target.links))

    def window_cost(offsets: jax.Array, state: Any, t0: jax.Array) -> jax.Array:
        def body(s, xs):
            return jax.checkpoint(step)(s, *xs)  # rematerialised: memory flat in the window

        _, (errors, pose) = jax.lax.scan(body, state, (t0 + jnp.arange(config.window), offsets))
        return (config.position_weight * errors.mean() + config.pose_weight * pose.mean()
                + config.offset_weight * jnp.mean(offsets ** 2))

    def commit(state: Any, t0: jax.Array, offsets: jax.Array) -> tuple[Any, jax.Array]:
        state, (errors, _) = jax.lax.scan(lambda s, xs: step(s, *xs), state,
                                          (t0 + jnp.arange(config.commit), offsets))
        return state, errors

    return jax.jit(jax.value_and_grad(window_cost)), jax.jit(commit)


def optimise_clip(config: MPCConfig, sim_config: SimConfig, sys: Any, ref: TrackTarget,
                  q0: jax.Array, qd0: jax.Array, steps: int, progress: bool = True
                  ) -> MPCResult:
    """Optimise and simulate `steps` control steps (a multiple of `config.commit`) of the
    reference `ref` (at least steps + window + 1 entries) from q0 (35,), qd0 (34,); stops
    early at a fall."""
    if steps % config.commit or len(ref.joints) < steps + config.window + 1:
        raise ValueError("steps must be a multiple of commit, ref must cover steps + window")
    cost_and_grad, commit = make_functions(config, sim_config, sys, ref)
    optimiser = optax.chain(optax.clip_by_global_norm(config.max_grad_norm),
                            optax.adam(config.learning_rate))
    # jitted: Brax's init run op by op takes 40 s here.
    state = jax.jit(lambda q, qd: init(sim_config, sys, q, qd))(q0, qd0)
    guess = jnp.zeros((config.window, SKELETON.act_size))
    offsets, errors, before, after = [], [], [], []
    fell_at = None
    start = time.perf_counter()
    bar = tqdm(range(0, steps, config.commit), desc="mpc", disable=not progress)
    for t0 in bar:
        opt_state = optimiser.init(guess)
        costs, best = [], guess
        for _ in range(config.iterations):
            cost, grad = cost_and_grad(guess, state, t0)
            if not costs or float(cost) < min(costs):
                best = guess
            costs.append(float(cost))
            updates, opt_state = optimiser.update(grad, opt_state, guess)
            guess = optax.apply_updates(guess, updates)
        best_cost = min(costs)
        before.append(costs[0])
        after.append(best_cost)
        state, window_errors = commit(state, t0, best[:config.commit])
        offsets.append(np.asarray(best[:config.commit]))
        errors.append(np.asarray(window_errors))
        bar.set_postfix(err=f"{float(np.mean(window_errors)):.3f}", cost=f"{best_cost:.3f}")
        t = t0 + config.commit
        if bool(has_fallen(link_frames(state)[0], ref.links.pos[t])):
            fell_at = t / sim_config.control_hz
            break
        guess = jnp.concatenate([best[config.commit:], jnp.zeros_like(best[:config.commit])])
    return MPCResult(np.concatenate(offsets), np.concatenate(errors), fell_at,
                     np.asarray(before), np.asarray(after), time.perf_counter() - start)
