"""High-level planner: a text-conditioned diffusion model over kinematic motion features.

The diffusion machinery is network-agnostic, in the spirit of Diffusers: `schedule` holds the
noise schedule (forward noising, posteriors, respaced timesteps) and `sampling` the DDPM and
DDIM loops, classifier-free guidance and inpainting, all driven by any x0-predicting
function `x0_fn(x_t, t, cond)`. Both configs round-trip through JSON for checkpoints.
"""

from core.planner.sampling import (
    Inpainting,
    SamplerConfig,
    classifier_free_guidance,
    ddim_sample,
    ddim_step,
    ddpm_sample,
    ddpm_step,
    sample,
)
from core.planner.schedule import Schedule, ScheduleConfig

__all__ = [
    "Inpainting",
    "SamplerConfig",
    "Schedule",
    "ScheduleConfig",
    "classifier_free_guidance",
    "ddim_sample",
    "ddim_step",
    "ddpm_sample",
    "ddpm_step",
    "sample",
]
