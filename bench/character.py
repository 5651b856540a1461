"""Character and motion-library figures: `python -m bench.character [--json]`.

Prints a table (sizes, mass, height, FK error against pybullet, Brax step cost, per-clip
data checks); with --json the last line is one JSON object with the headline numbers.
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np

from core.character.kinematics import collider_z_extent, forward_kinematics
from core.character.mjcf import STANDING_ROOT_HEIGHT
from core.character.skeleton import SKELETON
from core.data.library import load_library
from core.data.quality import library_report
from tests.test_character import fk_errors_against_pybullet


def height_m() -> float:
    q = np.zeros(SKELETON.q_size)
    q[2], q[3] = STANDING_ROOT_HEIGHT, 1.0
    low, high = collider_z_extent(*forward_kinematics(q))
    return float(high.max() - low.min())


def brax_step_cost() -> dict[str, float]:
    """Seconds per simulated second (one character, 480 Hz generalized), and compile time."""
    import jax
    import jax.numpy as jnp
    from brax.generalized import pipeline

    from core.character.mjcf import load_brax

    system = load_brax()
    q0 = np.zeros(SKELETON.q_size)
    q0[2], q0[3] = STANDING_ROOT_HEIGHT, 1.0
    act = jnp.zeros(SKELETON.act_size)
    steps = round(1.0 / float(system.opt.timestep))
    run = jax.jit(lambda s: jax.lax.fori_loop(0, steps, lambda _, x: pipeline.step(system, x,
                                                                                  act), s))
    state = pipeline.init(system, jnp.asarray(q0, jnp.float32), jnp.zeros(SKELETON.qd_size))
    start = time.perf_counter()
    jax.block_until_ready(run(state))
    compile_s = time.perf_counter() - start
    start = time.perf_counter()
    jax.block_until_ready(run(state))
    return {"compile_s": compile_s, "seconds_per_sim_second": time.perf_counter() - start}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--json", action="store_true", help="end with a JSON line")
    args = parser.parse_args()
    start = time.perf_counter()
    library = load_library()
    report = library_report(library)
    # The test module owns the comparison with pybullet; the bench reports its figures.
    fk_err, fk_rot_err, fk_frames = fk_errors_against_pybullet(frames_per_clip=10)
    cost = brax_step_cost()
    result = {
        "q_size": SKELETON.q_size,
        "qd_size": SKELETON.qd_size,
        "act_size": SKELETON.act_size,
        "links": SKELETON.num_links,
        "total_mass_kg": SKELETON.total_mass,
        "height_m": round(height_m(), 4),
        "fk_vs_pybullet_max_err_m": fk_err,
        "fk_vs_pybullet_max_rot_err_rad": fk_rot_err,
        "fk_frames_checked": fk_frames,
        "clips": len(library.names),
        "library_seconds": round(library.total_seconds, 2),
        "library_hash": library.content_hash(),
        "floating_clips": [r["name"] for r in report if r["floats"]],
        "sinking_clips": [r["name"] for r in report if r["sinks"]],
        "max_seam_speed_ratio": max(r["seam_speed_ratio"] or 0.0 for r in report),
        "brax_generalized_480hz": cost,
        "bench_seconds": round(time.perf_counter() - start, 1),
    }
    print(f"{'clip':20s} {'dur s':>6s} {'loop':>5s} {'planted':>7s} {'sole med m':>10s} "
          f"{'floats':>6s} {'seam':>5s}")
    for r in report:
        seam = f"{r['seam_speed_ratio']:.2f}" if r["seam_speed_ratio"] is not None else "-"
        print(f"{r['name']:20s} {r['duration_s']:6.2f} {r['loop']!s:>5s} "
              f"{r['planted_frames']:7d} {r['sole_clearance_median_m']:10.3f} "
              f"{r['floats']!s:>6s} {seam:>5s}")
    for key, value in result.items():
        if key not in ("floating_clips", "sinking_clips"):
            print(f"{key:28s} {value}")
    if args.json:
        print(json.dumps(result))


if __name__ == "__main__":
    main()
