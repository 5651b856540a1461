"""A reference governor: how far away the tracker is asked to chase its target.

    .venv/bin/python -m core.skills.governor --reach 0.05 --out DIR SOURCE

After a box hits the walking character its body error passes 0.1 m within about 0.3 s, and
when it falls it falls seconds later, not at the hit (`bench.box_hits`, docs/tracker.md
session 41): a tracker trained with the world body positions weighted high is asked to close
the whole gap to where the reference walks on, on top of walking. The governor (a term from
control: a filter that keeps a loop's set-point within what the loop can follow) moves both
frames of the target, t and t + 1, horizontally towards the simulated pelvis until their
pelvises are at most `reach` apart. Within the reach nothing changes, so following the
reference undisturbed is as before; beyond it the tracker is asked for at most that much
correction at each step, and it walks the gap back over time instead of lunging for it.
Heights, rotations, velocities and joint angles are never changed, and the tracking error is
still measured against the reference itself.

`SkillConfig.target_reach_m` turns it on for every consumer of a checkpoint (evaluation,
actor, server, training); `main` writes a copy of a checkpoint with it set.
"""

from __future__ import annotations

import argparse
import shutil
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp

from core.checkpoint import load_json, save_json
from core.skills.observation import LinkState


def governed_target(target: Any, sim_pelvis: jax.Array, reach_m: float) -> Any:
    """`target` (a TrackTarget) with both its frames' link positions moved by one horizontal
    vector so that the pelvis of its present frame (`target.current`) is at most `reach_m`
    [m] from `sim_pelvis` (3,) [m] horizontally; unchanged when it already is."""
    offset = target.current.pos[0, :2] - sim_pelvis[:2]
    # Smoothed at zero, where the gradient of a plain norm is NaN (training goes through
    # this); the smoothing moves the distance by at most 1e-6 m.
    distance = jnp.sqrt(jnp.sum(offset ** 2) + 1e-12)
    excess = jnp.where(distance > reach_m, offset * (1.0 - reach_m / distance), 0.0)
    shift = jnp.concatenate([excess, jnp.zeros(1, excess.dtype)])

    def moved(links: LinkState) -> LinkState:
        return links._replace(pos=links.pos - shift)

    return target._replace(links=moved(target.links), current=moved(target.current))


def governor_command(reach_m: float, out: Path | str, source: Path | str) -> str:
    """The command line that writes the governed copy `out` of `source` (cards quote it)."""
    return f".venv/bin/python -m core.skills.governor --reach {reach_m:g} --out {out} {source}"


def governed_checkpoint(source: Path, out: Path, reach_m: float) -> dict[str, Any]:
    """Write a copy of the tracker checkpoint `source` to `out` with the governor's reach
    set to `reach_m` [m]; returns its config.json."""
    if reach_m < 0:
        raise ValueError("the reach is a distance: it cannot be negative")
    info = load_json(source / "config.json")
    out.mkdir(parents=True, exist_ok=True)
    shutil.copyfile(source / "params.safetensors", out / "params.safetensors")
    info = {**info, "skill": {**info["skill"], "target_reach_m": reach_m},
            "governed_from": str(source)}
    save_json(out / "config.json", info)
    card = ["# Skill tracker checkpoint: a governed copy", "",
            f"The weights of `{source}` unchanged, with the reference governor of "
            f"core/skills/governor.py at a reach of {reach_m:g} m "
            "(`SkillConfig.target_reach_m`): the target is moved horizontally towards the "
            "simulated pelvis until their pelvises are at most that far apart.", "",
            f"- Command: `{governor_command(reach_m, out, source)}`",
            f"- How the weights were made: `{source}/card.md`; optimiser time "
            f"{info['wall_seconds'] / 3600:.2f} h (the source's; the copy trains nothing)",
            f"- Data: motion library hash {info['library_hash']} (the source's)",
            "- Evaluation: see docs/tracker.md (`.venv/bin/python -m bench.tracker`)."]
    (out / "card.md").write_text("\n".join(card) + "\n")
    return info


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--reach", type=float, required=True,
                        help="[m] how far the target's pelvis may be from the body's")
    parser.add_argument("--out", type=Path, required=True, help="checkpoint directory to write")
    parser.add_argument("source", type=Path, help="tracker checkpoint directory")
    args = parser.parse_args(argv)
    governed_checkpoint(args.source, args.out, args.reach)
    print(f"wrote {args.source} governed at {args.reach:g} m to {args.out}")


if __name__ == "__main__":
    main()
