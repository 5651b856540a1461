"""bench.error_split's split of a body-position error into where the body is and its pose."""

from __future__ import annotations

import numpy as np

from bench.error_split import split


def test_a_body_moved_whole_has_only_a_pelvis_offset_and_a_bent_one_only_pose():
    ref = np.random.default_rng(0).normal(size=(60, 13, 3))
    shifted = split(ref + np.array([0.03, -0.04, 0.0]), ref)
    np.testing.assert_allclose(shifted["mean_error_m"], 0.05, rtol=1e-6)
    np.testing.assert_allclose(shifted["pelvis_offset_xy_m"], 0.05, rtol=1e-6)
    np.testing.assert_allclose(shifted["pelvis_offset_y_mean_m"], -0.04, rtol=1e-6)
    assert shifted["pose_error_m"] < 1e-9
    assert len(shifted["per_second_m"]) == 2
    bent = ref.copy()
    bent[:, 1:, 2] += 0.1  # every link but the pelvis 10 cm up
    posed = split(bent, ref)
    assert posed["pelvis_offset_xy_m"] == 0.0
    np.testing.assert_allclose(posed["pose_error_m"], 0.1 * 12 / 13, rtol=1e-6)
