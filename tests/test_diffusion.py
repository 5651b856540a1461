"""The network-agnostic diffusion machinery: schedule, DDPM/DDIM, guidance, inpainting."""

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from core.planner import (
    Inpainting,
    SamplerConfig,
    Schedule,
    ScheduleConfig,
    classifier_free_guidance,
    ddim_sample,
    ddpm_sample,
    sample,
)

SCHEDULE = Schedule.from_config(ScheduleConfig())
# Gaussian toy data: every feature is independent N(MU, SIGMA^2).
MU = jnp.array([1.0, -0.5])
SIGMA = jnp.array([0.5, 2.0])


def gaussian_posterior_mean(x_t: jax.Array, t: jax.Array, cond: None) -> jax.Array:
    """Exact E[x0 | x_t] for x0 ~ N(MU, SIGMA^2), x_t = a x0 + b eps: MU + k (x_t - a MU),
    k = SIGMA^2 a / (a^2 SIGMA^2 + b^2). (B, T, 2) -> (B, T, 2)."""
    abar, one_minus_abar = SCHEDULE.alpha_bar(t)
    a, b2 = jnp.sqrt(abar)[:, None, None], one_minus_abar[:, None, None]
    return MU + SIGMA**2 * a / (a**2 * SIGMA**2 + b2) * (x_t - a * MU)


def arbitrary_denoiser(x_t: jax.Array, t: jax.Array, cond: None) -> jax.Array:
    """Not a model of anything: nonlinear in x_t, mixes frames and depends on t."""
    mixed = jnp.tanh(1.7 * x_t + jnp.roll(x_t, 1, axis=1))
    return mixed * (1.0 + t[:, None, None] / 1000.0)


def perfect_predictor(x0: jax.Array):
    """A denoiser that knows the answer, returning x0 whatever x_t is."""
    return lambda x_t, t, cond: jnp.broadcast_to(x0, x_t.shape)


def test_configs_round_trip_through_json() -> None:
    for config in (ScheduleConfig(), ScheduleConfig(num_steps=200, beta_end=0.03)):
        assert ScheduleConfig.from_json(config.to_json()) == config
        assert json.loads(config.to_json())["beta_schedule"] == "linear"
    for config in (SamplerConfig(), SamplerConfig(method="ddpm", num_steps=1000, eta=1.0)):
        assert SamplerConfig.from_json(config.to_json()) == config
    # The same JSON rebuilds the same arrays, so a checkpoint's schedule is reproducible.
    rebuilt = Schedule.from_config(ScheduleConfig.from_json(ScheduleConfig().to_json()))
    for ours, theirs in zip(jax.tree.leaves(rebuilt), jax.tree.leaves(SCHEDULE), strict=True):
        np.testing.assert_array_equal(ours, theirs)
    with pytest.raises(TypeError):
        ScheduleConfig.from_json('{"num_steps": 10, "bogus": 1}')
    with pytest.raises(ValueError, match="beta_schedule"):
        ScheduleConfig(beta_schedule="cosine")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="num_steps"):
        SamplerConfig.from_json('{"num_steps": 0}')
    with pytest.raises(ValueError, match="method"):
        SamplerConfig(method="euler")  # type: ignore[arg-type]


def test_schedule_arrays_and_respacing() -> None:
    betas = np.asarray(SCHEDULE.betas)
    assert SCHEDULE.num_steps == betas.shape[0] == 1000
    np.testing.assert_allclose(betas[[0, -1]], [1e-4, 0.02], rtol=1e-6)
    abar = np.asarray(SCHEDULE.alphas_cumprod)
    assert np.all(np.diff(abar) < 0) and 0 < abar[-1] < 1e-4
    np.testing.assert_allclose(np.asarray(SCHEDULE.one_minus_alphas_cumprod), 1 - abar, atol=1e-7)
    clean_abar, clean_one_minus = SCHEDULE.alpha_bar(jnp.array(-1))
    assert float(clean_abar) == 1.0 and float(clean_one_minus) == 0.0
    for k in (1, 7, 10, 50, 333, 999, 1000):
        steps = np.asarray(SCHEDULE.respaced(k))
        assert steps.shape == (k,) and steps.dtype == np.int32 and steps[0] == 999
        assert k == 1 or (steps[-1] == 0 and np.all(np.diff(steps) < 0))
    np.testing.assert_array_equal(SCHEDULE.respaced(1000), np.arange(999, -1, -1))
    with pytest.raises(ValueError):
        SCHEDULE.respaced(1001)


def test_q_sample_statistics() -> None:
    draws = 20_000
    x0 = jnp.array([0.7, -1.3, 2.0])
    t = jnp.array([0, 250, 999])
    noise = jax.random.normal(jax.random.key(0), (draws, 3, 3))
    x_t = jax.vmap(lambda n: SCHEDULE.q_sample(jnp.broadcast_to(x0, (3, 3)), t, n))(noise)
    abar = np.asarray(SCHEDULE.alphas_cumprod)[np.asarray(t)][:, None]
    mean, var = np.asarray(x_t.mean(0)), np.asarray(x_t.var(0))
    # Both within 4 standard errors: sqrt(var / n) for the mean, var sqrt(2 / n) (2.8%) for
    # the variance of a Gaussian.
    assert np.all(np.abs(mean - np.sqrt(abar) * x0) <= 4 * np.sqrt((1 - abar) / draws))
    np.testing.assert_allclose(var, np.broadcast_to(1 - abar, (3, 3)), rtol=4 * np.sqrt(2 / draws))


def test_posterior_is_consistent_with_the_marginals() -> None:
    # If x_t ~ q(x_t | x0), then x_s from q(x_s | x_t, x0) must have q(x_s | x0)'s moments:
    # coef_x0 + coef_xt sqrt(abar_t) = sqrt(abar_s), coef_xt^2 (1 - abar_t) + var = 1 - abar_s.
    t = jnp.array([999, 500, 20, 1, 0, 600])
    s = jnp.array([998, 100, 0, 0, -1, -1])
    ones, zeros = jnp.ones((6, 1)), jnp.zeros((6, 1))
    coef_x0, _ = SCHEDULE.posterior_mean_variance(ones, zeros, t, s)
    coef_xt, variance = SCHEDULE.posterior_mean_variance(zeros, ones, t, s)
    abar_t, one_minus_abar_t = SCHEDULE.alpha_bar(t)
    abar_s, one_minus_abar_s = SCHEDULE.alpha_bar(s)
    np.testing.assert_allclose(
        coef_x0[:, 0] + coef_xt[:, 0] * jnp.sqrt(abar_t), jnp.sqrt(abar_s), atol=1e-5
    )
    np.testing.assert_allclose(
        coef_xt[:, 0] ** 2 * one_minus_abar_t + variance[:, 0], one_minus_abar_s, atol=1e-5
    )
    # The default target is the previous step, and its variance is Ho et al.'s beta-tilde.
    _, default_variance = SCHEDULE.posterior_mean_variance(ones, zeros, t)
    betas = SCHEDULE.betas[t]
    tilde = jnp.where(t > 0, SCHEDULE.one_minus_alphas_cumprod[t - 1], 0.0) / one_minus_abar_t
    np.testing.assert_allclose(default_variance[:, 0], tilde * betas, rtol=1e-5)


@pytest.mark.parametrize(("num_steps", "eta"), [(10, 0.0), (50, 0.0), (10, 1.0)])
def test_ddim_with_perfect_predictor_returns_x0(num_steps: int, eta: float) -> None:
    x0 = jax.random.normal(jax.random.key(1), (4, 16, 5))
    x = ddim_sample(
        SCHEDULE, perfect_predictor(x0), jax.random.key(2), x0.shape, num_steps=num_steps, eta=eta
    )
    np.testing.assert_allclose(x, x0, atol=1e-5)


@pytest.mark.parametrize("num_steps", [None, 25])
def test_ddpm_with_perfect_predictor_returns_x0(num_steps: int | None) -> None:
    x0 = jax.random.normal(jax.random.key(1), (4, 16, 5))
    x = ddpm_sample(
        SCHEDULE, perfect_predictor(x0), jax.random.key(2), x0.shape, num_steps=num_steps
    )
    np.testing.assert_allclose(x, x0, atol=1e-5)


def test_ddim_with_eta_one_is_ddpm() -> None:
    # Two independent formulas (posterior mean/variance vs. DDIM eq. 12) for the same step.
    key, shape = jax.random.key(3), (64, 3, 2)
    ddpm = ddpm_sample(SCHEDULE, gaussian_posterior_mean, key, shape, num_steps=30)
    ddim = ddim_sample(SCHEDULE, gaussian_posterior_mean, key, shape, num_steps=30, eta=1.0)
    np.testing.assert_allclose(ddim, ddpm, atol=1e-4)


def test_ddpm_samples_gaussian_data_with_exact_posterior_mean() -> None:
    # 4000 x 2 frames = 8000 samples per feature: standard errors ~1.1% (mean, in units of
    # SIGMA) and ~0.8% (std); the residual sampler error at 1000 steps is below that.
    x = ddpm_sample(SCHEDULE, gaussian_posterior_mean, jax.random.key(4), (4000, 2, 2))
    x = np.asarray(x).reshape(-1, 2)
    np.testing.assert_allclose((x.mean(0) - MU) / SIGMA, 0.0, atol=0.03)
    np.testing.assert_allclose(x.std(0) / SIGMA, 1.0, atol=0.03)


def _known_entries(shape: tuple[int, int, int]) -> Inpainting:
    """A random mask over (frames x features) and values that are NaN outside it."""
    mask = jax.random.bernoulli(jax.random.key(5), 0.3, shape)
    values = jax.random.normal(jax.random.key(6), shape) * 3.0
    return Inpainting(mask=mask, values=jnp.where(mask, values, jnp.nan))


@pytest.mark.parametrize("method", ["ddim", "ddpm"])
def test_inpainting_restores_known_values_exactly(method: str) -> None:
    shape = (3, 12, 6)
    known = _known_entries(shape)
    config = SamplerConfig(method=method, num_steps=20, eta=0.3)
    x = sample(SCHEDULE, config, arbitrary_denoiser, jax.random.key(7), shape, inpaint=known)
    x = np.asarray(x)
    mask = np.asarray(known.mask)
    np.testing.assert_array_equal(x[mask], np.asarray(known.values)[mask])
    assert np.isfinite(x).all()  # NaN outside the mask never leaks in


def test_inpainting_conditions_the_unknown_features() -> None:
    # Data x0 = (z, z), z ~ N(0, 1): inpainting feature 0 must pull feature 1 onto it.
    # Exact denoiser: E[x0 | x_t] = a C (a^2 C + b^2 I)^-1 x_t with C = [[1, 1], [1, 1]].
    def twin_posterior_mean(x_t: jax.Array, t: jax.Array, cond: None) -> jax.Array:
        abar, one_minus_abar = SCHEDULE.alpha_bar(t)
        a, b2 = jnp.sqrt(abar)[:, None, None], one_minus_abar[:, None, None]
        cov = jnp.ones((2, 2))
        gain = a * cov @ jnp.linalg.inv(a**2 * cov + b2 * jnp.eye(2))  # (B, 2, 2)
        return jnp.einsum("bij,btj->bti", gain, x_t)

    shape = (256, 4, 2)
    known = Inpainting(
        mask=jnp.zeros(shape, bool).at[..., 0].set(True),
        values=jax.random.normal(jax.random.key(8), shape),
    )
    x = ddpm_sample(SCHEDULE, twin_posterior_mean, jax.random.key(9), shape, inpaint=known)
    error = np.abs(np.asarray(x[..., 1] - known.values[..., 0]))
    assert error.mean() < 0.05, error.mean()


def test_released_guides_are_held_only_at_high_noise_and_not_restored() -> None:
    shape = (1, 4, 2)
    release = jnp.zeros(shape, jnp.int32).at[..., 1].set(300)  # feature 1 is a guide
    known = Inpainting(mask=jnp.ones(shape, bool), values=jnp.full(shape, 5.0), release=release)
    zeros = jnp.zeros(shape)
    key = jax.random.key(11)
    held = np.asarray(known.replace_noised(SCHEDULE, zeros, jnp.array([500]), key))
    assert np.all(held != 0.0)  # t >= 300: both features inpainted (noised)
    released = np.asarray(known.replace_noised(SCHEDULE, zeros, jnp.array([100]), key))
    assert np.all(released[..., 0] != 0.0) and np.all(released[..., 1] == 0.0)
    restored = np.asarray(known.restore(zeros))
    assert np.all(restored[..., 0] == 5.0) and np.all(restored[..., 1] == 0.0)
    # Through a sampler: hard entries exact, guides left to the network at the end.
    x = np.asarray(ddim_sample(SCHEDULE, arbitrary_denoiser, key, shape, num_steps=20,
                               inpaint=known))
    assert np.all(x[..., 0] == 5.0) and np.all(np.isfinite(x)) and np.all(x[..., 1] != 5.0)


def test_padded_frames_stay_zero_and_do_not_change_the_rest() -> None:
    # A per-frame denoiser: valid frames must come out exactly as without padding.
    def per_frame(x_t: jax.Array, t: jax.Array, cond: None) -> jax.Array:
        return jnp.sin(x_t) * 2.0 + t[:, None, None] / 500.0

    shape = (2, 10, 3)
    lengths = jnp.array([10, 6])
    frame_mask = jnp.arange(10)[None, :] < lengths[:, None]
    known = Inpainting(mask=jnp.ones(shape, bool).at[:, :, 1:].set(False), values=jnp.ones(shape))
    # The loop is shared by both samplers; DDIM with eta > 0 exercises the per-step noise.
    config = SamplerConfig(num_steps=15, eta=0.5)
    key = jax.random.key(10)
    padded = sample(SCHEDULE, config, per_frame, key, shape, frame_mask=frame_mask, inpaint=known)
    full = sample(SCHEDULE, config, per_frame, key, shape, inpaint=known)
    valid = np.asarray(frame_mask)
    assert np.all(np.asarray(padded)[~valid] == 0.0)  # known values there are dropped too
    np.testing.assert_allclose(np.asarray(padded)[valid], np.asarray(full)[valid], atol=1e-6)


def _two_headed(calls: list[int]):
    """A stand-in network with condition dropout; records the batch size of each call."""

    def net(x_t: jax.Array, t: jax.Array, cond: dict, drop_cond: jax.Array) -> jax.Array:
        calls.append(x_t.shape[0])
        conditional = 0.5 * x_t + cond["text"][:, None, :]
        return jnp.where(drop_cond[:, None, None], 0.1 * x_t, conditional)

    return net


def test_classifier_free_guidance() -> None:
    calls: list[int] = []
    net = _two_headed(calls)
    x_t = jax.random.normal(jax.random.key(11), (3, 8, 4))
    t = jnp.array([10, 500, 999])
    cond = {"text": jax.random.normal(jax.random.key(12), (3, 4))}
    x_cond = net(x_t, t, cond, jnp.zeros(3, bool))
    x_uncond = net(x_t, t, cond, jnp.ones(3, bool))
    calls.clear()
    guided_one = classifier_free_guidance(net, 1.0)(x_t, t, cond)
    assert calls == [6]  # conditional and unconditional halves in one batched call
    np.testing.assert_array_equal(guided_one, x_cond)
    guided = classifier_free_guidance(net, 2.5)(x_t, t, cond)
    np.testing.assert_allclose(guided, x_uncond + 2.5 * (x_cond - x_uncond), atol=1e-5)


def test_everything_works_under_jit() -> None:
    calls: list[int] = []
    net = _two_headed(calls)
    shape = (2, 8, 4)
    config = SamplerConfig(num_steps=10, eta=0.2)
    cond = {"text": jnp.array([[1.0, 0.0, -1.0, 2.0], [0.5, 0.5, 0.5, 0.5]])}
    known = Inpainting(mask=jnp.zeros(shape, bool).at[:, 0].set(True), values=jnp.ones(shape))
    frame_mask = jnp.arange(8)[None, :] < jnp.array([[8], [5]])

    def plan(schedule: Schedule, key: jax.Array, cond: dict, scale: jax.Array) -> jax.Array:
        x0_fn = classifier_free_guidance(net, scale)
        return sample(
            schedule, config, x0_fn, key, shape, cond, frame_mask=frame_mask, inpaint=known
        )

    args = (SCHEDULE, jax.random.key(13), cond, jnp.float32(2.5))
    jitted = jax.jit(plan)(*args)
    np.testing.assert_allclose(jitted, plan(*args), atol=1e-5)
    assert jnp.isfinite(jitted).all()
    assert set(calls) == {4}  # traced once per scan body, always the doubled batch of 2
    # The schedule methods compile on their own too (the schedule is a pytree argument).
    x0 = jnp.ones(shape)
    q = jax.jit(Schedule.q_sample)(SCHEDULE, x0, jnp.array([3, 700]), jnp.zeros(shape))
    np.testing.assert_allclose(q[1], jnp.sqrt(SCHEDULE.alphas_cumprod[700]) * x0[1], rtol=1e-6)
