"""PyTorch / numpy re-statement of the Gaussian diffusion NWM trains and samples with
(facebookresearch/nwm ``diffusion/``: ``gaussian_diffusion.py``, ``respace.py``,
``diffusion_utils.py``; DiT's copy of OpenAI's IDDPM code), channels-first like the authors' code.

What it keeps of theirs, on purpose, because the JAX package is pinned against it:

* the tables are numpy float64, built from the respaced betas ``1 - abar_k / abar_prev_k`` and
  then re-accumulated with ``cumprod``; each lookup converts one table to float32 before the
  arithmetic (their ``_extract_into_tensor``), and every formula after that runs in float32 torch;
* respacing strides are accumulated in float and rounded with Python's ``round``; ``"ddimN"``
  takes the first integer stride giving N steps;
* the network is called with the original timestep ``timestep_map[t]`` (an int64 tensor), never
  the respaced index;
* learned-range variance ``exp(frac log beta + (1 - frac) log beta~_clipped)``, ``frac = (v+1)/2``;
  fixed-large variance ``[beta~_1, beta_1, beta_2, ...]``;
* no noise at index 0 (DDPM and DDIM); DDIM's sigma from the float32 ``abar`` values;
* the hybrid loss ``mse + vb`` where vb sees a detached copy of the epsilon output, and is the
  discretized-Gaussian decoder NLL at t = 0, the posterior KL elsewhere, in bits.

Nothing here imports ``rae_nwm_jax``. Tensors are ``[N, C, *spatial]`` (``[N, C, L]`` in the tests).
"""

from __future__ import annotations

import math

import numpy as np
import torch


def kept_steps(total: int, spec: str) -> list[int]:
    """Sorted original steps a respacing spec keeps (``"250"``, ``"10,15,20"``, ``""``, ``"ddim50"``)."""
    if spec == "":
        return list(range(total))
    if spec.startswith("ddim"):
        n = int(spec[4:])
        stride = next((k for k in range(1, total) if len(range(0, total, k)) == n), None)
        if stride is None:
            raise ValueError(f"no integer stride gives {n} of {total} steps")
        return list(range(0, total, stride))
    sections = [int(c) for c in spec.split(",")]
    base, remainder = total // len(sections), total % len(sections)
    out, offset = [], 0
    for idx, want in enumerate(sections):
        length = base + int(idx < remainder)
        if want > length:
            raise ValueError(f"cannot take {want} steps from a section of {length}")
        step = (length - 1) / (want - 1) if want > 1 else 1
        where = 0.0
        for _ in range(want):
            out.append(offset + round(where))
            where = where + step
        offset += length
    return sorted(set(out))


def named_betas(name: str, total: int) -> np.ndarray:
    if name == "linear":
        s = 1000 / total
        return np.linspace(0.0001 * s, 0.02 * s, total, dtype=np.float64)
    if name == "squaredcos_cap_v2":
        f = lambda u: math.cos((u + 0.008) / 1.008 * math.pi / 2) ** 2  # noqa: E731
        return np.array([min(1 - f((k + 1) / total) / f(k / total), 0.999) for k in range(total)])
    raise ValueError(name)


def _lookup(table: np.ndarray, t: torch.Tensor, like: torch.Tensor) -> torch.Tensor:
    """float64 table -> float32 values at ``t``, shaped ``[N, 1, ...]`` for ``like``."""
    vals = torch.from_numpy(table)[t].float()
    return vals.view(-1, *([1] * (like.dim() - 1))) + torch.zeros_like(like)


def _std_normal_cdf_tanh(x):
    return 0.5 * (1.0 + torch.tanh(np.sqrt(2.0 / np.pi) * (x + 0.044715 * torch.pow(x, 3))))


def bin_log_prob(x, mean, log_scale):
    d = x - mean
    inv = torch.exp(-log_scale)
    upper = _std_normal_cdf_tanh(inv * (d + 1.0 / 255.0))
    lower = _std_normal_cdf_tanh(inv * (d - 1.0 / 255.0))
    left_tail = torch.log(upper.clamp(min=1e-12))
    right_tail = torch.log((1.0 - lower).clamp(min=1e-12))
    middle = torch.log((upper - lower).clamp(min=1e-12))
    return torch.where(x < -0.999, left_tail, torch.where(x > 0.999, right_tail, middle))


def _gauss_kl(m1, lv1, m2, lv2):
    return 0.5 * (-1.0 + lv2 - lv1 + torch.exp(lv1 - lv2) + (m1 - m2) ** 2 * torch.exp(-lv2))


def _per_sample_mean(x):
    return x.mean(dim=list(range(1, x.dim())))


class NWMDiffusion:
    """One (respaced) process of ``total`` original steps; methods follow their GaussianDiffusion."""

    def __init__(self, respacing: str = "", total: int = 1000, betas: str = "linear", learn_sigma: bool = True):
        self.learn_sigma = learn_sigma
        full = np.cumprod(1.0 - named_betas(betas, total))
        self.timestep_map = np.array(kept_steps(total, respacing), dtype=np.int64)
        b, prev = [], 1.0
        for k in self.timestep_map:
            b.append(1.0 - full[k] / prev)
            prev = full[k]
        b = np.array(b, dtype=np.float64)
        assert (b > 0).all() and (b <= 1).all()
        self.betas = b
        self.num_timesteps = len(b)
        a = 1.0 - b
        self.ac = np.cumprod(a)
        self.ac_prev = np.concatenate([[1.0], self.ac[:-1]])
        self.sqrt_ac = np.sqrt(self.ac)
        self.sqrt_1m_ac = np.sqrt(1.0 - self.ac)
        self.sqrt_recip_ac = np.sqrt(1.0 / self.ac)
        self.sqrt_recipm1_ac = np.sqrt(1.0 / self.ac - 1)
        self.post_var = b * (1.0 - self.ac_prev) / (1.0 - self.ac)
        self.post_logvar_clip = np.log(np.concatenate([[self.post_var[1]], self.post_var[1:]]))
        self.post_c1 = b * np.sqrt(self.ac_prev) / (1.0 - self.ac)
        self.post_c2 = (1.0 - self.ac_prev) * np.sqrt(a) / (1.0 - self.ac)
        self.fixed_large = np.concatenate([[self.post_var[1]], b[1:]])

    # --- forward process and posterior
    def q_sample(self, x0, t, noise):
        return _lookup(self.sqrt_ac, t, x0) * x0 + _lookup(self.sqrt_1m_ac, t, x0) * noise

    def posterior(self, x0, xt, t):
        mean = _lookup(self.post_c1, t, xt) * x0 + _lookup(self.post_c2, t, xt) * xt
        return mean, _lookup(self.post_var, t, xt), _lookup(self.post_logvar_clip, t, xt)

    # --- the model's reverse step
    def call_model(self, model, x, t):
        return model(x, torch.from_numpy(self.timestep_map)[t])

    def p_mean_variance(self, model, x, t, clip_denoised=False, output=None):
        out = self.call_model(model, x, t) if output is None else output
        c = x.shape[1]
        if self.learn_sigma:
            assert out.shape[1] == 2 * c
            eps, v = torch.split(out, c, dim=1)
            lo = _lookup(self.post_logvar_clip, t, x)
            hi = _lookup(np.log(self.betas), t, x)
            w = (v + 1) / 2
            log_var = w * hi + (1 - w) * lo
            var = torch.exp(log_var)
        else:
            eps = out
            var = _lookup(self.fixed_large, t, x)
            log_var = _lookup(np.log(self.fixed_large), t, x)
        x0 = _lookup(self.sqrt_recip_ac, t, x) * x - _lookup(self.sqrt_recipm1_ac, t, x) * eps
        if clip_denoised:
            x0 = x0.clamp(-1, 1)
        mean, _, _ = self.posterior(x0, x, t)
        return {"mean": mean, "variance": var, "log_variance": log_var, "pred_xstart": x0}

    def p_sample(self, model, x, t, noise, clip_denoised=False):
        o = self.p_mean_variance(model, x, t, clip_denoised)
        keep = (t != 0).float().view(-1, *([1] * (x.dim() - 1)))
        return o["mean"] + keep * torch.exp(0.5 * o["log_variance"]) * noise

    def ddim_sample(self, model, x, t, noise, eta=0.0, clip_denoised=False):
        o = self.p_mean_variance(model, x, t, clip_denoised)
        x0 = o["pred_xstart"]
        eps = (_lookup(self.sqrt_recip_ac, t, x) * x - x0) / _lookup(self.sqrt_recipm1_ac, t, x)
        ab = _lookup(self.ac, t, x)
        ab_prev = _lookup(self.ac_prev, t, x)
        sig = eta * torch.sqrt((1 - ab_prev) / (1 - ab)) * torch.sqrt(1 - ab / ab_prev)
        keep = (t != 0).float().view(-1, *([1] * (x.dim() - 1)))
        return x0 * torch.sqrt(ab_prev) + torch.sqrt(1 - ab_prev - sig**2) * eps + keep * sig * noise

    def sample_loop(self, model, x_T, noises, method="ddpm", eta=0.0, clip_denoised=False):
        """``noises[k]`` is the noise drawn at index ``k``; indices run ``S-1 .. 0``."""
        x = x_T
        with torch.no_grad():
            for k in reversed(range(self.num_timesteps)):
                t = torch.full((x.shape[0],), k, dtype=torch.long)
                if method == "ddpm":
                    x = self.p_sample(model, x, t, noises[k], clip_denoised)
                else:
                    x = self.ddim_sample(model, x, t, noises[k], eta, clip_denoised)
        return x

    # --- training
    def vb_bits(self, x0, xt, t, output):
        true_mean, _, true_lv = self.posterior(x0, xt, t)
        o = self.p_mean_variance(None, xt, t, clip_denoised=False, output=output)
        kl = _per_sample_mean(_gauss_kl(true_mean, true_lv, o["mean"], o["log_variance"])) / np.log(2.0)
        nll = -bin_log_prob(x0, o["mean"], 0.5 * o["log_variance"])
        nll = _per_sample_mean(nll) / np.log(2.0)
        return torch.where(t == 0, nll, kl)

    def training_losses(self, model, x0, t, noise):
        """``{"loss", "mse", "vb"}`` [N]; ``t`` long indices of this (unspaced, for training) process."""
        xt = self.q_sample(x0, t, noise)
        out = self.call_model(model, xt, t)
        c = x0.shape[1]
        if not self.learn_sigma:
            mse = _per_sample_mean((noise - out) ** 2)
            return {"loss": mse, "mse": mse, "vb": torch.zeros_like(mse)}
        eps, v = torch.split(out, c, dim=1)
        vb = self.vb_bits(x0, xt, t, torch.cat([eps.detach(), v], dim=1))
        mse = _per_sample_mean((noise - eps) ** 2)
        return {"loss": mse + vb, "mse": mse, "vb": vb}
