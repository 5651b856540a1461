"""Averaging tracker checkpoints' weights (core/skills/average.py)."""

from __future__ import annotations

from pathlib import Path

import jax
import numpy as np
import pytest

from core.checkpoint import load_json, load_tensors, save_json, save_tensors
from core.skills.average import average_checkpoints, chain_seconds, main
from core.skills.checkpoint import DEFAULT_DIR, _start_line, load_tracker

SKILL = {"hidden": [2], "latent": 1}
SIM = {"substeps": 8}


def _checkpoint(directory: Path, kernel: np.ndarray, mean: np.ndarray, *, wall: float,
                earlier: float, skill: dict = SKILL) -> Path:
    save_tensors(directory / "params.safetensors",
                 {"params": {"params": {"dense": {"kernel": kernel.astype(np.float32)}}},
                  "normalizer": {"mean": mean.astype(np.float32)}})
    save_json(directory / "config.json",
              {"skill": skill, "sim": SIM, "iteration": int(wall), "wall_seconds": wall,
               "earlier_wall_seconds": earlier, "init_from": "base",
               "final_metrics_last_50": {"loss": 1.0}})
    return directory


def test_the_mean_of_weights_with_its_sources_and_time_on_record(tmp_path: Path):
    """The output holds the element-wise mean and the shared normaliser; its config names
    each source and counts the shared history once (100 s) plus each continuation's own
    time (20 + 30 s); one source's training metrics do not pass for the mean's."""
    mean = np.array([0.5, -1.0])
    base = _checkpoint(tmp_path / "base", np.array([[1.0, 2.0]]), mean, wall=100.0,
                       earlier=60.0)
    one = _checkpoint(tmp_path / "one", np.array([[3.0, 2.0]]), mean, wall=120.0,
                      earlier=100.0)
    two = _checkpoint(tmp_path / "two", np.array([[2.0, 5.0]]), mean, wall=130.0,
                      earlier=100.0)
    main(["--out", str(tmp_path / "mean"), str(base), str(one), str(two)])
    tensors = load_tensors(tmp_path / "mean" / "params.safetensors")
    np.testing.assert_allclose(tensors["params"]["params"]["dense"]["kernel"], [[2.0, 3.0]])
    np.testing.assert_array_equal(tensors["normalizer"]["mean"], mean.astype(np.float32))
    info = load_json(tmp_path / "mean" / "config.json")
    assert [entry["checkpoint"] for entry in info["averaged_from"]] == [str(base), str(one),
                                                                        str(two)]
    assert info["wall_seconds"] == pytest.approx(150.0)
    assert info["iteration"] == 130  # the latest source's
    assert "final_metrics_last_50" not in info
    assert chain_seconds([load_json(one / "config.json")]) == pytest.approx(120.0)
    card = (tmp_path / "mean" / "card.md").read_text()
    assert f"core.skills.average --out {tmp_path / 'mean'} {base} {one} {two}" in card
    # A run continued from the mean names, on its card, how the mean was made.
    started = _start_line({"init_from": str(tmp_path / "mean"), "skill": {}})
    assert f"itself made by `.venv/bin/python -m core.skills.average --out {tmp_path / 'mean'} "\
        f"{base} {one} {two}`" in started


def test_sources_that_are_not_one_network_are_refused(tmp_path: Path):
    """Another input normaliser, other network settings, another layer shape or a single
    source: averaging would mean nothing, so it raises."""
    kernel, mean = np.ones((1, 2)), np.zeros(2)
    base = _checkpoint(tmp_path / "base", kernel, mean, wall=1.0, earlier=0.0)
    cases = {
        "normaliser": _checkpoint(tmp_path / "norm", kernel, mean + 1, wall=1.0, earlier=0.0),
        "skill settings": _checkpoint(tmp_path / "skill", kernel, mean, wall=1.0, earlier=0.0,
                                      skill={**SKILL, "latent": 2}),
        "shapes": _checkpoint(tmp_path / "shape", np.ones((2, 2)), mean, wall=1.0,
                              earlier=0.0),
    }
    for words, other in cases.items():
        with pytest.raises(ValueError, match=words):
            average_checkpoints([base, other], tmp_path / "out")
    with pytest.raises(ValueError, match="at least two"):
        average_checkpoints([base], tmp_path / "out")


def test_the_server_tracker_averaged_with_itself_loads_as_itself(tmp_path: Path):
    """A real checkpoint's structure goes through: the mean of the server's tracker with
    itself is a checkpoint `load_tracker` reads, with the very same weights."""
    average_checkpoints([DEFAULT_DIR, DEFAULT_DIR], tmp_path / "mean")
    mean, server = load_tracker(tmp_path / "mean"), load_tracker(DEFAULT_DIR)
    assert mean.skill_config == server.skill_config and mean.sim_config == server.sim_config
    for ours, theirs in zip(jax.tree.leaves((mean.params, mean.norm)),
                            jax.tree.leaves((server.params, server.norm)), strict=True):
        np.testing.assert_array_equal(np.asarray(ours), np.asarray(theirs))
