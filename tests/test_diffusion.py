"""The Gaussian diffusion (``rae_nwm_jax.diffusion``) against the independent PyTorch re-statement of
NWM's ``diffusion/`` (``rae_nwm_reference.nwm_diffusion``) and against an analytic answer.

The "model" is a cheap deterministic nonlinear function of ``(x, t)``, written twice (JAX
channels-last, torch channels-first): ``eps = x E + 0.3 tanh(x A + cos(0.013 t) a)``,
``v = tanh(x B + sin(0.013 t) b)``; it depends on the original timestep, so a wrong timestep map
changes every number. Tolerances (float32 on both sides, different programs, so never exact):

* schedule tables: integer maps exact; float64 tables ``rtol 1e-12`` (the same numpy operations);
* one ``p_mean_variance`` / one step: ``max |jax - torch| <= 1e-5 * max |torch|`` per output;
* the full loops (250-step DDPM, 50-step DDIM with eta 0 and 0.7, clipped DDPM):
  ``max |jax - torch| <= 1e-5 * max |torch|`` (float32 rounding compounds over the steps);
* training losses: ``rtol 1e-5, atol 1e-6`` per sample; the discretized-Gaussian log-likelihood
  ``atol 1e-4`` nats elementwise for bins within 3 std of the mean (its float32 tails cancel).

Measured (XLA:CPU vs torch CPU): one step or ``p_mean_variance`` output <= 1e-6 relative (the
variance, an exp of a log near -9), full loops <= 7e-7, training losses <= 6e-7 relative.
* oracle sampling of Gaussian data: mean and std per channel within 5 standard errors.
"""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import torch

from rae_nwm_jax.diffusion import (
    DiffusionConfig,
    sample,
    sample_timesteps,
    sample_with_noises,
    schedule,
    space_timesteps,
    training_losses,
    training_schedule,
)
from rae_nwm_jax.diffusion.gaussian import ddim_step, p_mean_variance, p_sample_step
from rae_nwm_jax.diffusion.losses import discretized_gaussian_log_likelihood
from rae_nwm_jax.errors import InvalidInputError
from rae_nwm_reference import nwm_diffusion
from rae_nwm_reference.nwm_diffusion import NWMDiffusion, kept_steps

N, L, C = 3, 16, 4
FREQ = 0.013
STEP_TOL, LOOP_TOL = 1e-5, 1e-5


def _params(seed=0):
    rng = np.random.default_rng(seed)
    f = lambda *s: (0.3 * rng.standard_normal(s)).astype(np.float32)  # noqa: E731
    return {"E": (0.9 * np.eye(C) + f(C, C)).astype(np.float32), "A": f(C, C), "a": f(C),
            "B": f(C, C), "b": 3 * f(C)}


def jax_model(p, x, t, learn_sigma=True):
    """``[N, L, C]``, ``t [N]`` float32 -> ``[N, L, 2C]`` (eps, v) or ``[N, L, C]``."""
    eps = x @ p["E"] + 0.3 * jnp.tanh(x @ p["A"] + jnp.cos(FREQ * t)[:, None, None] * p["a"])
    if not learn_sigma:
        return eps
    v = jnp.tanh(x @ p["B"] + jnp.sin(FREQ * t)[:, None, None] * p["b"])
    return jnp.concatenate([eps, v], axis=-1)


def torch_model(p, x, t, learn_sigma=True):
    """The same function channels-first: ``[N, C, L]``, ``t [N]`` int64 -> ``[N, 2C, L]``."""
    tp = {k: torch.from_numpy(v) for k, v in p.items()}
    t = t.float()[:, None, None]
    mix = lambda w: torch.einsum("ncl,ck->nkl", x, w)  # noqa: E731
    eps = mix(tp["E"]) + 0.3 * torch.tanh(mix(tp["A"]) + torch.cos(FREQ * t) * tp["a"][None, :, None])
    if not learn_sigma:
        return eps
    return torch.cat([eps, torch.tanh(mix(tp["B"]) + torch.sin(FREQ * t) * tp["b"][None, :, None])], dim=1)


def _cf(a) -> torch.Tensor:
    """channels-last numpy -> channels-first torch."""
    return torch.from_numpy(np.ascontiguousarray(np.swapaxes(np.asarray(a), -1, -2)))


def _cl(t: torch.Tensor) -> np.ndarray:
    return np.swapaxes(t.numpy(), -1, -2)


def _rel(a, b) -> float:
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    return float(np.abs(a - b).max() / np.abs(b).max())


def _ref(config: DiffusionConfig) -> NWMDiffusion:
    return NWMDiffusion(config.respacing_spec, config.train_steps, config.schedule, config.learn_sigma)


# ------------------------------------------------------------------------------------ schedule
@pytest.mark.parametrize("spec", ["250", "100", "25", "21", "45", "10,15,20", "ddim50", "ddim25", ""])
@pytest.mark.parametrize("name", ["linear", "squaredcos_cap_v2"])
def test_respaced_schedule_equals_the_reference(spec, name):
    """21 and 45 are counts where accumulating the float stride and multiplying it round apart."""
    config = DiffusionConfig(respacing=spec, schedule=name)
    ours, ref = schedule(config), _ref(config)
    assert space_timesteps(1000, spec) == kept_steps(1000, spec) == ours.timestep_map.tolist()
    np.testing.assert_array_equal(ours.timestep_map, ref.timestep_map)
    for mine, theirs in [("betas", "betas"), ("alphas_cumprod", "ac"), ("alphas_cumprod_prev", "ac_prev"),
                         ("sqrt_recip_alphas_cumprod", "sqrt_recip_ac"),
                         ("sqrt_recipm1_alphas_cumprod", "sqrt_recipm1_ac"),
                         ("posterior_variance", "post_var"), ("posterior_log_variance_clipped", "post_logvar_clip"),
                         ("posterior_mean_coef1", "post_c1"), ("posterior_mean_coef2", "post_c2"),
                         ("large_variance", "fixed_large")]:
        np.testing.assert_allclose(getattr(ours, mine), getattr(ref, theirs), rtol=1e-12, err_msg=mine)


def test_respacing_facts_and_the_unspaced_training_process():
    kept = space_timesteps(1000, "250")
    assert len(kept) == 250 and kept[0] == 0 and kept[-1] == 999
    assert space_timesteps(1000, "ddim50") == list(range(0, 1000, 20))  # never step 999
    assert space_timesteps(300, "10,15,20")[:3] == [0, 11, 22] and len(space_timesteps(300, "10,15,20")) == 45
    train = training_schedule(DiffusionConfig())
    np.testing.assert_array_equal(train.timestep_map, np.arange(1000))
    np.testing.assert_allclose(train.betas, np.linspace(1e-4, 0.02, 1000), rtol=1e-9)
    spaced = schedule(DiffusionConfig())
    # Respacing keeps the original abar at the kept steps.
    np.testing.assert_allclose(spaced.alphas_cumprod, train.alphas_cumprod[spaced.timestep_map], rtol=1e-12)
    assert schedule(DiffusionConfig()) is spaced  # built once per config


@pytest.mark.parametrize("kwargs, match", [
    ({"num_steps": 1001}, "num_steps"), ({"num_steps": 1}, "num_steps"), ({"method": "plms"}, "method"),
    ({"schedule": "cosine"}, "schedule"), ({"eta": 0.5}, "eta"), ({"method": "ddim", "eta": -1.0}, "eta"),
    ({"respacing": "ddim600"}, "stride"), ({"respacing": "300,300,300,300"}, "section"),
    ({"respacing": "ten"}, "respacing"), ({"respacing": "1"}, "2 steps"), ({"train_steps": 10}, "betas"),
])
def test_config_rejects_what_the_process_cannot_run(kwargs, match):
    with pytest.raises(InvalidInputError, match=match):
        DiffusionConfig(**kwargs)


# --------------------------------------------------------------------------- one step, full loops
@pytest.mark.parametrize("config", [DiffusionConfig(), DiffusionConfig(clip_denoised=True),
                                    DiffusionConfig(learn_sigma=False), DiffusionConfig(method="ddim", eta=0.7)],
                         ids=["ddpm", "clip", "fixed_large", "ddim"])
def test_one_p_mean_variance_and_one_step_equal_the_reference(config):
    p, sched, ref = _params(), schedule(config), _ref(config)
    rng = np.random.default_rng(1)
    x = (2 * rng.standard_normal((N, L, C))).astype(np.float32)
    noise = rng.standard_normal((N, L, C)).astype(np.float32)
    model = functools.partial(jax_model, p, learn_sigma=config.learn_sigma)
    tmodel = functools.partial(torch_model, p, learn_sigma=config.learn_sigma)
    step = {"ddpm": p_sample_step, "ddim": ddim_step}[config.method]
    for i in (0, 1, 124, 249):
        out = p_mean_variance(model, sched, jnp.asarray(x), i, learn_sigma=config.learn_sigma,
                              clip_denoised=config.clip_denoised)
        t = torch.full((N,), i, dtype=torch.long)
        want = ref.p_mean_variance(tmodel, _cf(x), t, config.clip_denoised)
        for k in ("mean", "variance", "log_variance", "pred_xstart"):
            assert _rel(jnp.broadcast_to(out[k], x.shape), _cl(want[k])) <= STEP_TOL, (i, k)
        mine = step(model, sched, jnp.asarray(x), i, jnp.asarray(noise), config)
        if config.method == "ddpm":
            theirs = ref.p_sample(tmodel, _cf(x), t, _cf(noise), config.clip_denoised)
        else:
            theirs = ref.ddim_sample(tmodel, _cf(x), t, _cf(noise), config.eta, config.clip_denoised)
        assert _rel(mine, _cl(theirs)) <= STEP_TOL, i
        if i == 0 and config.method == "ddpm":  # no noise on the last step: the mean itself
            np.testing.assert_array_equal(np.asarray(mine), np.asarray(out["mean"]))


@pytest.mark.parametrize("config", [DiffusionConfig(), DiffusionConfig(clip_denoised=True),
                                    DiffusionConfig(method="ddim", num_steps=50),
                                    DiffusionConfig(method="ddim", respacing="ddim50", eta=0.7)],
                         ids=["ddpm250", "ddpm250_clip", "ddim50_eta0", "ddim50_stride_eta0.7"])
def test_full_loop_with_given_noises_equals_the_reference(config):
    p, ref = _params(), _ref(config)
    s = schedule(config).num_steps
    rng = np.random.default_rng(2)
    x_T = rng.standard_normal((N, L, C)).astype(np.float32)
    noises = rng.standard_normal((s, N, L, C)).astype(np.float32)
    run = jax.jit(lambda p, x, z: sample_with_noises(functools.partial(jax_model, p), x, z, config))
    mine = np.asarray(run(p, x_T, noises))
    theirs = _cl(ref.sample_loop(functools.partial(torch_model, p), _cf(x_T), _cf(noises), config.method,
                                 config.eta, config.clip_denoised))
    assert np.isfinite(theirs).all() and np.abs(theirs).max() > 0.1
    assert _rel(mine, theirs) <= LOOP_TOL
    if config.clip_denoised:
        # The clipped x_0 prediction, with no noise on the last step, is the sample itself.
        assert np.abs(mine).max() <= 1.0 + 1e-6


def test_sample_draws_fold_in_noise_per_step_and_matches_sample_with_noises():
    config, p, key = DiffusionConfig(num_steps=20), _params(), jax.random.key(3)
    x_T = jax.random.normal(jax.random.key(4), (N, L, C))
    noises = jnp.stack([jax.random.normal(jax.random.fold_in(key, i), x_T.shape) for i in range(20)])
    model = functools.partial(jax_model, p)
    a = jax.jit(lambda x, k: sample(model, x, k, config))(x_T, key)
    b = jax.jit(lambda x, z: sample_with_noises(model, x, z, config))(x_T, noises)
    np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-6, atol=1e-6)
    # Deterministic DDIM ignores the key.
    ddim = DiffusionConfig(method="ddim", num_steps=20)
    c0, c1 = (jax.jit(lambda x, k: sample(model, x, k, ddim))(x_T, k) for k in (key, jax.random.key(9)))
    np.testing.assert_array_equal(np.asarray(c0), np.asarray(c1))
    with pytest.raises(InvalidInputError, match="noises"):
        sample_with_noises(model, x_T, noises[:-1], config)
    with pytest.raises(InvalidInputError, match="must return"):
        sample(lambda x, t: x, x_T, key, config)  # learn_sigma needs [N, L, 2C]


# ------------------------------------------------------------------------------------ training
def _near_oracle(p, noise, framework):
    """A model that predicts the true noise up to ``0.1 tanh(x A + ...)``, as a trained one nearly
    does: at t = 0 its decoder mean is within ~0.15 of its std of x_0, where the float32 bin
    probabilities are well conditioned (see ``test_discretized_log_likelihood_equals_the_reference``)."""
    if framework == "jax":
        def model(x, t):
            out = jax_model(p, x, t)
            return out.at[..., :C].set(jnp.asarray(noise) + 0.1 * jnp.tanh(x @ p["A"]))
    else:
        def model(x, t):
            out = torch_model(p, x, t)
            mix = torch.einsum("ncl,ck->nkl", x, torch.from_numpy(p["A"]))
            return torch.cat([_cf(noise) + 0.1 * torch.tanh(mix), out[:, C:]], dim=1)
    return model


@pytest.mark.parametrize("model", ["toy", "near_oracle"])
def test_training_losses_equal_the_reference(model):
    """t covers 0 (the decoder NLL; with the near-oracle model), 1, 2, the middle, 998 and 999;
    x_start straddles the +-0.999 edge bins."""
    config, p, ref = DiffusionConfig(), _params(), NWMDiffusion("")
    rng = np.random.default_rng(5)
    x0 = rng.uniform(-1.5, 1.5, (6, L, C)).astype(np.float32)
    noise = rng.standard_normal((6, L, C)).astype(np.float32)
    if model == "toy":
        t = np.array([1, 2, 500, 500, 998, 999], np.int32)
        mine_fn, theirs_fn = functools.partial(jax_model, p), functools.partial(torch_model, p)
    else:
        t = np.array([0, 0, 0, 1, 500, 999], np.int32)
        mine_fn, theirs_fn = _near_oracle(p, noise, "jax"), _near_oracle(p, noise, "torch")
    mine = jax.jit(lambda x, t, z: training_losses(mine_fn, x, t, z, config))(x0, t, noise)
    theirs = ref.training_losses(theirs_fn, _cf(x0), torch.from_numpy(t).long(), _cf(noise))
    for k in ("loss", "mse", "vb"):
        assert mine[k].shape == (6,)
        np.testing.assert_allclose(np.asarray(mine[k]), theirs[k].numpy(), rtol=1e-5, atol=1e-6, err_msg=k)
    np.testing.assert_allclose(np.asarray(mine["loss"]), np.asarray(mine["mse"] + mine["vb"]), rtol=1e-6)
    if model == "near_oracle":  # the NLL branch at t = 0 is a different, larger term than the KLs
        assert float(mine["vb"][:3].min()) > 1.0 > float(mine["vb"][3:].max())


def test_training_losses_with_fixed_variance_are_the_mse():
    p, rng = _params(), np.random.default_rng(6)
    x0, noise = (rng.standard_normal((4, L, C)).astype(np.float32) for _ in range(2))
    t = np.array([0, 1, 500, 999], np.int32)
    mine = training_losses(functools.partial(jax_model, p, learn_sigma=False), x0, t, noise,
                           DiffusionConfig(learn_sigma=False))
    theirs = NWMDiffusion("", learn_sigma=False).training_losses(
        functools.partial(torch_model, p, learn_sigma=False), _cf(x0), torch.from_numpy(t).long(), _cf(noise))
    np.testing.assert_allclose(np.asarray(mine["loss"]), theirs["loss"].numpy(), rtol=1e-5)
    np.testing.assert_array_equal(np.asarray(mine["loss"]), np.asarray(mine["mse"]))
    assert not np.asarray(mine["vb"]).any()


def test_discretized_log_likelihood_equals_the_reference():
    """Elementwise on the three branches (x < -0.999, middle, x > 0.999) for bins within 3 std of the
    mean: ``atol 1e-4`` nats. Further out both codes compute ``1 + tanh(y)`` with y ~ -4 or beyond
    in float32, which cancels (and is floored at 1e-12), so the two differ by up to ~10 nats per
    element there: a property of the formula, kept as NWM has it."""
    x = np.repeat(np.array([-1.2, -0.9995, -0.5, 0.0, 0.3, 0.9995, 1.2], np.float32), 41)
    z = np.tile(np.linspace(-3, 3, 41, dtype=np.float32), 7)
    log_scale = np.float32(np.log(0.008))
    mean = x - z * np.exp(log_scale)
    shape = (1, 1, x.size)
    args = [a.reshape(shape) for a in (x, mean, np.full_like(x, log_scale))]
    mine = np.asarray(discretized_gaussian_log_likelihood(*map(jnp.asarray, args)))
    theirs = nwm_diffusion.bin_log_prob(*map(torch.from_numpy, args))
    np.testing.assert_allclose(mine, theirs.numpy(), atol=1e-4)
    edge, middle = mine.reshape(7, 41)[[0, 3]]
    assert np.all(edge > middle)  # the edge bin reaches to -inf: more mass than a 2/255 bin


def test_vb_trains_only_the_variance_and_mse_only_the_mean():
    """jax.grad through a model whose eps and v channels have separate parameters: vb's gradient
    on the eps parameters is exactly zero (the stop-gradient), mse's on the v parameters too."""
    config, p = DiffusionConfig(), _params()
    rng = np.random.default_rng(6)
    x0 = rng.uniform(-1.5, 1.5, (4, L, C)).astype(np.float32)
    noise = rng.standard_normal((4, L, C)).astype(np.float32)
    t = jnp.array([0, 3, 400, 999], jnp.int32)

    def sums(q):
        out = training_losses(functools.partial(jax_model, q), x0, t, noise, config)
        return jnp.stack([jnp.sum(out[k]) for k in ("vb", "mse", "loss")])

    grads = jax.jit(jax.jacrev(sums))(p)  # each leaf [3, ...]: d vb, d mse, d loss
    g_vb, g_mse, g_loss = ({k: g[j] for k, g in grads.items()} for j in range(3))
    for k in ("E", "A", "a"):  # the eps channel
        assert not np.asarray(g_vb[k]).any(), k
        assert np.abs(np.asarray(g_mse[k])).max() > 1e-3, k
        np.testing.assert_allclose(np.asarray(g_loss[k]), np.asarray(g_mse[k]), rtol=1e-6)
    for k in ("B", "b"):  # the variance channel
        assert not np.asarray(g_mse[k]).any(), k
        assert np.abs(np.asarray(g_vb[k])).max() > 1e-4, k
    assert all(np.isfinite(np.asarray(g)).all() for g in jax.tree.leaves(g_loss))


def test_sample_timesteps_are_uniform_int32_over_the_training_steps():
    t = sample_timesteps(jax.random.key(0), 20000, DiffusionConfig())
    assert t.dtype == jnp.int32 and int(t.min()) >= 0 and int(t.max()) <= 999
    assert abs(float(jnp.mean(t)) - 499.5) < 8.0  # sd of the mean ~ 2.0


# ------------------------------------------------------------------------------- analytic answer
MU, SD = np.array([1.5, -0.7], np.float32), np.array([0.5, 0.8], np.float32)


def oracle_model(config: DiffusionConfig, variance_value=None):
    """The exact ``[N, L, 2C]`` output for data ``x_0 ~ N(MU, SD^2)`` per channel.

    ``q(x_t) = N(sqrt(abar) MU, abar SD^2 + 1 - abar)``, so ``E[eps | x_t] = sqrt(1 - abar)
    (x_t - sqrt(abar) MU) / V_t``; the exact reverse variance of one respaced step is
    ``beta V_prev / V_t`` (in the learned range for SD <= 1), written back as ``v``. Built from the
    reference's tables. ``variance_value``: a fixed ``v`` instead (a deliberately wrong variance)."""
    ref = _ref(config)
    tmap = jnp.asarray(ref.timestep_map.astype(np.float32))
    names = ("ac", "ac_prev", "betas", "post_logvar_clip")
    tables = {k: jnp.asarray(getattr(ref, k).astype(np.float32)) for k in names}

    def model(x, t):
        j = jnp.searchsorted(tmap, t)
        ab, ab_prev, beta, min_log = (tables[k][j][:, None, None] for k in names)
        v_t = ab * SD**2 + 1 - ab
        eps = jnp.sqrt(1 - ab) * (x - jnp.sqrt(ab) * MU) / v_t
        log_var = jnp.log(beta * (ab_prev * SD**2 + 1 - ab_prev) / v_t)
        v = 2 * (log_var - min_log) / (jnp.log(beta) - min_log) - 1
        v = jnp.where(j[:, None, None] == 0, 0.0, v) if variance_value is None else jnp.full_like(v, variance_value)
        return jnp.concatenate([eps, jnp.broadcast_to(v, x.shape)], axis=-1)

    return model


@pytest.mark.parametrize("steps", [250, 10])
def test_oracle_ddpm_samples_gaussian_data_with_its_mean_and_std(steps):
    """DDPM with the exact reverse mean and variance samples the data distribution, for any
    respacing, up to the prior mismatch (of order sqrt(abar_T) ~ 6e-3 of the data's influence) and
    beta~ at t = 0: with 16384 samples per channel, mean and std lie within 5 standard errors
    (SE_mean = SD/128, SE_std = SD/181); seeds fixed, so the check is deterministic (measured at
    most 3 SE over 7 seeds at 250 steps). At 10 steps the variance matters: the same loop with the
    variance stuck at either end of the learned range (v = +1 or -1) misses the std by more than
    5 SE, so the check can fail."""
    config = DiffusionConfig(num_steps=steps)
    x_T = jax.random.normal(jax.random.key(7), (2048, 8, 2))
    n = x_T.shape[0] * x_T.shape[1]
    se_mean, se_std = SD / np.sqrt(n), SD / np.sqrt(2 * n)

    def errors(model):
        x = np.asarray(jax.jit(lambda x, k: sample(model, x, k, config))(x_T, jax.random.key(8))).reshape(n, 2)
        return np.abs(x.mean(0) - MU) / se_mean, np.abs(x.std(0) - SD) / se_std

    mean_err, std_err = errors(oracle_model(config))
    assert np.all(mean_err <= 5) and np.all(std_err <= 5), (mean_err, std_err)
    if steps == 10:
        for wrong in (1.0, -1.0):
            assert np.any(errors(oracle_model(config, variance_value=wrong))[1] > 5), wrong


# --------------------------------------------------------------------------- tracing, lowering
def test_jit_traces_the_model_once_and_exports_for_gpu_and_tpu():
    config, calls = DiffusionConfig(), []

    def model(p, x, t):
        calls.append(1)
        return jax_model(p, x, t)

    run = jax.jit(lambda p, x, k: sample(functools.partial(model, p), x, k, config))
    x_T, key = jnp.zeros((N, L, C)), jax.random.key(0)
    run(_params(0), x_T, key)
    run(_params(1), x_T, key)  # new weights, same program
    assert len(calls) == 1
    batched = jax.vmap(lambda x, k: sample(functools.partial(jax_model, _params()), x, k, config))
    assert batched(jnp.zeros((2, N, L, C)), jax.random.split(key, 2)).shape == (2, N, L, C)
    spec = jax.ShapeDtypeStruct
    args = (jax.tree.map(lambda a: spec(a.shape, jnp.float32), _params()), spec((N, L, C), jnp.float32),
            jax.eval_shape(lambda: jax.random.key(0)))
    exported = jax.export.export(jax.jit(run), platforms=["cuda", "tpu"])(*args)
    assert exported.platforms == ("cuda", "tpu")
    assert "custom_call" not in exported.mlir_module()  # plain XLA, nothing only a CPU runs
    loss = jax.jit(lambda p, x, t, z: training_losses(functools.partial(jax_model, p), x, t, z, config))
    exported = jax.export.export(loss, platforms=["cuda", "tpu"])(
        args[0], args[1], spec((N,), jnp.int32), args[1])
    assert exported.out_avals[0].shape == (N,)
