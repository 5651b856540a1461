"""Checkpoints as safetensors + config.json: no pickle, loadable from the files alone.

A params pytree (nested dicts of arrays, as Flax makes) is flattened to "a/b/c" keys, so
every file in checkpoints/ is plain tensors plus JSON.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
from safetensors.numpy import load_file, save_file

SEPARATOR = "/"


def flatten(tree: Any, prefix: str = "") -> dict[str, np.ndarray]:
    """{"a/b": array} from nested dicts / lists / tuples of arrays."""
    if isinstance(tree, dict):
        items = tree.items()
    elif isinstance(tree, list | tuple):
        items = ((str(i), v) for i, v in enumerate(tree))
    else:
        return {prefix: np.asarray(tree)}
    out: dict[str, np.ndarray] = {}
    for key, value in items:
        out.update(flatten(value, f"{prefix}{SEPARATOR}{key}" if prefix else str(key)))
    return out


def unflatten(flat: dict[str, np.ndarray]) -> dict[str, Any]:
    """Nested dicts from "a/b" keys (lists come back as dicts with "0", "1", ... keys)."""
    tree: dict[str, Any] = {}
    for key, value in flat.items():
        node = tree
        *parents, leaf = key.split(SEPARATOR)
        for part in parents:
            node = node.setdefault(part, {})
        node[leaf] = value
    return tree


def save_tensors(path: Path, tree: Any, metadata: dict[str, str] | None = None) -> None:
    """Write a pytree of arrays as one safetensors file (atomically)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".tmp")
    flat = {k: np.ascontiguousarray(v) for k, v in flatten(tree).items()}
    save_file(flat, str(tmp), metadata=metadata)
    tmp.replace(path)


def load_tensors(path: Path) -> dict[str, Any]:
    """The nested dict of NumPy arrays saved by `save_tensors`."""
    return unflatten(load_file(str(path)))


def save_json(path: Path, data: dict[str, Any]) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(data, indent=2, sort_keys=True) + "\n")


def load_json(path: Path) -> dict[str, Any]:
    return json.loads(path.read_text())


def drop_log_after(log_path: Path, iteration: int) -> None:
    """Remove the records of iterations past `iteration` from the log: a run stopped between
    checkpoints logged iterations its saved state never reached, and resuming repeats them
    (the card's optimiser time sums the log's per-iteration seconds)."""
    if not log_path.exists():
        return
    lines = log_path.read_text().splitlines()
    kept = [line for line in lines if json.loads(line)["iteration"] <= iteration]
    if len(kept) < len(lines):
        log_path.write_text("".join(line + "\n" for line in kept))
