"""Brax pipelines on our humanoid: cost, gradients, stability, plain-PD tracking error.

    .venv/bin/python -m bench.physics [--json] [--pipelines generalized spring ...]

For each pipeline and physics rate: the character starts on the walk clip's first frame and
plain PD control (targets = the clip's next joint angles, no learned policy) runs for 1 s.
Reported: forward cost per simulated second, forward+backward cost (gradient of the
position error with respect to all 30 x 28 PD targets), whether states / gradients stay
finite, the mean body-position error and whether the character fell. Results go in
docs/physics.md.
"""

from __future__ import annotations

import argparse
import json
import os
import time
from dataclasses import replace

import jax
import jax.numpy as jnp
import numpy as np

from core.data.library import load_library
from core.sim.simulator import SimConfig, control_step, init, link_frames, load_system

RATES = (480, 240, 120)  # physics rates [Hz]; control is 30 Hz


def measure(pipeline: str, rate: int, seconds: float = 1.0) -> dict:
    config = replace(SimConfig(), pipeline=pipeline, substeps=rate // 30)
    motion = load_library().motion("walk", seconds)
    q = jnp.asarray(motion.q, jnp.float32)
    qd = jnp.asarray(motion.qd, jnp.float32)
    ref_pos = jnp.asarray(motion.link_pos, jnp.float32)
    result: dict = {"pipeline": pipeline, "physics_hz": rate}
    try:
        sys = load_system(config)
    except Exception as error:
        return {**result, "error": f"load: {type(error).__name__}: {error}"[:300]}

    def rollout(targets):
        def step(state, target):
            state = control_step(config, sys, state, target)
            return state, link_frames(state)[0]

        _, pos = jax.lax.scan(step, init(config, sys, q[0], qd[0]), targets)
        return pos

    def loss(targets):
        return jnp.mean(jnp.linalg.norm(rollout(targets) - ref_pos[1:], axis=-1))

    targets = q[1:, 7:]
    forward = jax.jit(rollout)
    try:
        start = time.perf_counter()
        pos = jax.block_until_ready(forward(targets))
        result["forward_compile_s"] = time.perf_counter() - start
        start = time.perf_counter()
        pos = jax.block_until_ready(forward(targets))
        result["forward_s_per_sim_s"] = (time.perf_counter() - start) / seconds
        pos = np.asarray(pos)
        result["finite"] = bool(np.isfinite(pos).all())
        error = np.linalg.norm(pos - np.asarray(ref_pos[1:]), axis=-1).mean(axis=1)
        result["pd_mean_error_m"] = float(np.nanmean(error))
        result["pd_fell"] = bool(not result["finite"] or pos[-1, 2, 2] < 0.5)
    except Exception as error:
        return {**result, "error": f"forward: {type(error).__name__}: {error}"[:300]}
    grad = jax.jit(jax.value_and_grad(loss))
    try:
        start = time.perf_counter()
        jax.block_until_ready(grad(targets))
        result["backward_compile_s"] = time.perf_counter() - start
        start = time.perf_counter()
        _, g = jax.block_until_ready(grad(targets))
        result["forward_backward_s_per_sim_s"] = (time.perf_counter() - start) / seconds
        g = np.asarray(g)
        result["grad_finite"] = bool(np.isfinite(g).all())
        result["grad_norm"] = float(np.linalg.norm(g))
    except Exception as error:
        result["backward_error"] = f"{type(error).__name__}: {error}"[:300]
    return result


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--json", action="store_true")
    parser.add_argument("--pipelines", nargs="+", default=["generalized", "positional",
                                                            "spring", "mjx"])
    parser.add_argument("--rates", nargs="+", type=int, default=list(RATES))
    args = parser.parse_args()
    rows = []
    for pipeline in args.pipelines:
        for rate in args.rates:
            row = measure(pipeline, rate)
            rows.append(row)
            print(json.dumps(row), flush=True)
    summary = {"rows": rows, "cpu_count": os.cpu_count(),
               "load_average": os.getloadavg()[0]}
    if args.json:
        print(json.dumps(summary))


if __name__ == "__main__":
    main()
