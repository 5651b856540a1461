"""Derived-data cache files: arrays plus a JSON header in one .npz, written atomically.

The motion library and the corpus both live in such files; the header carries a format
version (checked on read) and whatever the owner needs to rebuild its objects.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np


def write_npz(path: Path, meta: dict[str, Any], arrays: dict[str, np.ndarray]) -> None:
    """Write `arrays` and the JSON header `meta` to `path` (via a temporary file)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".tmp.npz")
    np.savez(tmp, meta=np.array(json.dumps(meta)), **arrays)
    tmp.replace(path)


def read_npz(path: Path, version: int, what: str) -> tuple[dict[str, Any], dict[str, np.ndarray]]:
    """(header, arrays) of a file written by `write_npz`, refusing another format version."""
    with np.load(path) as data:
        meta = json.loads(str(data["meta"]))
        if meta["version"] != version:
            raise ValueError(f"{path}: {what} version {meta['version']}, expected {version}")
        return meta, {k: data[k] for k in data.files if k != "meta"}
