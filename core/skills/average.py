"""One tracker from several: the mean of their weights (a "model soup").

    .venv/bin/python -m core.skills.average --out DIR SOURCE [SOURCE ...]

Short continuations of one checkpoint with different recipes stay near each other in
weight space, and their mean can track better than each of them (docs/tracker.md, session
40). Averaging is only meaningful there, so every source must share the network, the
simulation settings and the input normaliser; anything else is refused. The output is an
ordinary checkpoint directory (`load_tracker` reads it): params.safetensors (the
element-wise mean, the sources' normaliser), config.json (the first source's, with
`averaged_from` naming every source) and card.md.
"""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

import numpy as np

from core.checkpoint import load_json, load_tensors, save_json, save_tensors


def _mean_tree(trees: list[Any]) -> Any:
    """The element-wise mean of pytrees of NumPy arrays with one structure."""
    if isinstance(trees[0], dict):
        if any(set(tree) != set(trees[0]) for tree in trees):
            raise ValueError("the sources' networks differ in their layers")
        return {key: _mean_tree([tree[key] for tree in trees]) for key in trees[0]}
    if any(tree.shape != trees[0].shape for tree in trees):
        raise ValueError("the sources' networks differ in their shapes")
    return np.mean(np.stack(trees), axis=0).astype(trees[0].dtype)


def chain_seconds(infos: list[dict[str, Any]]) -> float:
    """Optimiser time [s] of the sources together, for sources that branch from one shared
    history (each a continuation of one checkpoint, or that checkpoint itself): the longest
    shared part once, plus each source's own time past it."""
    shared = max(info.get("earlier_wall_seconds", 0.0) for info in infos)
    return shared + sum(max(0.0, info["wall_seconds"] - shared) for info in infos)


def average_command(out: Path | str, sources: list[Path] | list[str]) -> str:
    """The command line that writes the mean `out` of `sources` (cards quote it)."""
    return (f".venv/bin/python -m core.skills.average --out {out} "
            + " ".join(str(source) for source in sources))


def average_checkpoints(sources: list[Path], out: Path) -> dict[str, Any]:
    """Write the mean of the `sources`' weights to `out` as a checkpoint directory; returns
    its config.json. Raises ValueError when the sources differ in network, simulation or
    normaliser."""
    if len(sources) < 2:
        raise ValueError("averaging needs at least two checkpoints")
    infos = [load_json(source / "config.json") for source in sources]
    tensors = [load_tensors(source / "params.safetensors") for source in sources]
    normalizer = tensors[0]["normalizer"]
    for source, info, tree in zip(sources[1:], infos[1:], tensors[1:], strict=True):
        for part in ("skill", "sim"):
            if info[part] != infos[0][part]:
                raise ValueError(f"{source}'s {part} settings differ from {sources[0]}'s")
        if set(tree["normalizer"]) != set(normalizer) or not all(
                np.array_equal(tree["normalizer"][k], normalizer[k]) for k in normalizer):
            raise ValueError(f"{source}'s input normaliser differs from {sources[0]}'s")
    params = _mean_tree([tree["params"] for tree in tensors])
    # The latest source's count: a run continued from the mean numbers on from there.
    iteration = max(info["iteration"] for info in infos)
    save_tensors(out / "params.safetensors",
                 {"params": params, "normalizer": normalizer},
                 metadata={"iteration": str(iteration)})
    averaged_from = [{"checkpoint": str(source), "iteration": info["iteration"],
                      "init_from": info.get("init_from"), "wall_seconds": info["wall_seconds"]}
                     for source, info in zip(sources, infos, strict=True)]
    info = {**infos[0], "iteration": iteration, "averaged_from": averaged_from,
            "wall_seconds": chain_seconds(infos)}
    info.pop("final_metrics_last_50", None)  # one source's training metrics, not the mean's
    save_json(out / "config.json", info)
    card = ["# Skill tracker checkpoint: the mean of several", "",
            "The element-wise mean of the weights of these tracker checkpoints (core/skills/"
            "average.py), which share the network, the simulation settings and the input "
            "normaliser:", ""]
    card += [f"- `{entry['checkpoint']}` (iteration {entry['iteration']}, started from "
             f"{entry['init_from']})" for entry in averaged_from]
    card += ["", f"- Command: `{average_command(out, sources)}`",
             f"- Optimiser time of the sources together: {info['wall_seconds'] / 3600:.2f} h "
             "(their shared history once, plus each one's own continuation)",
             f"- Data: motion library hash {info.get('library_hash')} (the first source's)",
             "- Evaluation: see docs/tracker.md (`.venv/bin/python -m bench.tracker`)."]
    (out / "card.md").write_text("\n".join(card) + "\n")
    return info


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, required=True, help="checkpoint directory to write")
    parser.add_argument("sources", type=Path, nargs="+", help="checkpoint directories")
    args = parser.parse_args(argv)
    info = average_checkpoints(args.sources, args.out)
    print(f"wrote the mean of {len(args.sources)} checkpoints to {args.out} "
          f"({info['wall_seconds'] / 3600:.2f} h of optimiser time together)")


if __name__ == "__main__":
    main()
