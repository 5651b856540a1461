"""Easing curves shared by the code that blends motions in time."""

from __future__ import annotations

import numpy as np


def smoothstep(u: np.ndarray) -> np.ndarray:
    """3u^2 - 2u^3 of u clipped to [0, 1]: 0 -> 1 with zero slope at both ends, (...)."""
    u = np.clip(u, 0.0, 1.0)
    return u * u * (3.0 - 2.0 * u)


def eased_clock(frames: int, steps: int) -> tuple[np.ndarray, np.ndarray]:
    """A clock whose rate eases from 0 to 1 by a smoothstep over `frames` steps.

    Returns the rate u (steps + 1,) = smoothstep(j / frames) at steps j = 0 .. steps, and
    the clock c (steps + 1,) [frames of the original motion] reached after j steps, the
    trapezoid sum of the rate (c_0 = 0). A clock easing from rate r0 instead, with rate
    r0 + (1 - r0) u, reads r0 j + (1 - r0) c: linear in r0, so one table serves every
    start rate (also inside jit, where r0 may be traced).
    """
    rate = smoothstep(np.arange(steps + 1) / max(frames, 1))
    clock = np.concatenate([[0.0], np.cumsum(0.5 * (rate[:-1] + rate[1:]))])
    return rate, clock
