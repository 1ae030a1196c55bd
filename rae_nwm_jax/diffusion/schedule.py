"""The Gaussian diffusion's noise schedule and its timestep respacing, host-side numpy float64.

NWM (facebookresearch/nwm) trains and samples with the DiT / IDDPM diffusion: ``train.py`` builds
``create_diffusion("")`` (the full 1000-step process) and ``isolated_nwm_infer.py`` samples with
``create_diffusion("250")`` (250 of those steps). The schedule follows NWM's
``diffusion/gaussian_diffusion.py`` (``get_named_beta_schedule`` and the tables
``GaussianDiffusion.__init__`` builds) and ``diffusion/respace.py`` (``space_timesteps``,
``SpacedDiffusion``):

* betas: ``"linear"``, DDPM's (Ho et al. 2020, section 4) ``beta_t`` from 1e-4 to 0.02 over 1000
  steps, both ends scaled by ``1000 / T`` for other ``T``; ``"squaredcos_cap_v2"``, IDDPM's cosine
  schedule (Nichol & Dhariwal 2021, Eq. 17) ``alpha_bar(t) = cos^2((t + 0.008) / 1.008 * pi / 2)``
  discretised as ``beta_i = min(1 - alpha_bar((i + 1) / T) / alpha_bar(i / T), 0.999)``.
* the forward marginal ``q(x_t | x_0) = N(sqrt(abar_t) x_0, (1 - abar_t) I)`` (DDPM Eq. 4) and
  the posterior ``q(x_{t-1} | x_t, x_0) = N(c1_t x_0 + c2_t x_t, beta~_t I)`` (DDPM Eqs. 6-7):
  ``c1 = beta sqrt(abar_prev) / (1 - abar)``, ``c2 = (1 - abar_prev) sqrt(alpha) / (1 - abar)``,
  ``beta~ = beta (1 - abar_prev) / (1 - abar)``; ``beta~_0 = 0``, so its log is "clipped" by
  repeating ``beta~_1`` at index 0.
* respacing: keep the original steps ``timestep_map [S]`` and give the kept chain the betas
  ``1 - abar_{k_j} / abar_{k_{j-1}}``, so its ``abar`` are the original ones at the kept steps
  (IDDPM section 4). The network is always called with the ORIGINAL timestep ``timestep_map[i]``.

Every table is float64 here; the device code casts each to float32 before indexing, as NWM's
``_extract_into_tensor`` does. ``Schedule`` and the config are built once per config (``lru_cache``).
"""

from __future__ import annotations

import dataclasses
import functools
import math

import numpy as np

from rae_nwm_jax.errors import InvalidInputError

SCHEDULES = ("linear", "squaredcos_cap_v2")
METHODS = ("ddpm", "ddim")


def space_timesteps(num_timesteps: int, section_counts: str) -> list[int]:
    """The original steps a respaced process keeps, sorted (NWM's ``respace.space_timesteps``).

    ``section_counts``: ``"250"``, comma-separated counts ``"10,15,20"`` (the process is cut into
    that many near-equal sections, each strided to its count; the first ``T mod n`` sections are one
    step longer), ``""`` (every step) or ``"ddimN"`` (the first integer stride ``k`` with
    ``len(range(0, T, k)) == N``, DDIM's even striding; it never keeps step T - 1 unless k = 1).

    Within a section of ``size`` steps and ``count`` kept ones, the stride is
    ``(size - 1) / (count - 1)`` accumulated in float and rounded half-to-even (Python ``round``):
    accumulation, not ``round(j * stride)``, which differs for 278 of the counts 1..1000 at T = 1000.
    """
    spec = section_counts.strip()
    if spec == "":
        return list(range(num_timesteps))
    if spec.startswith("ddim"):
        try:
            want = int(spec[len("ddim"):])
        except ValueError:
            raise InvalidInputError(f"respacing {section_counts!r}: 'ddimN' needs an integer N") from None
        for stride in range(1, num_timesteps):
            kept = range(0, num_timesteps, stride)
            if len(kept) == want:
                return list(kept)
        raise InvalidInputError(f"respacing {section_counts!r}: no integer stride keeps exactly {want} of "
                                f"{num_timesteps} steps; pick another N or plain integer respacing")
    try:
        counts = [int(c) for c in spec.split(",")]
    except ValueError:
        raise InvalidInputError(f"respacing {section_counts!r}: expected '250', '10,15,20', '' or 'ddim50'") from None
    size_per, extra = divmod(num_timesteps, len(counts))
    kept, start = set(), 0
    for j, count in enumerate(counts):
        size = size_per + (1 if j < extra else 0)
        if count < 1 or size < count:
            raise InvalidInputError(f"respacing {section_counts!r}: cannot keep {count} steps of a section of "
                                    f"{size} (train_steps {num_timesteps}, {len(counts)} sections)")
        stride = 1.0 if count <= 1 else (size - 1) / (count - 1)
        pos = 0.0
        for _ in range(count):
            kept.add(start + round(pos))
            pos += stride
        start += size
    return sorted(kept)


def betas_for(name: str, num_timesteps: int) -> np.ndarray:
    """``[T]`` float64 betas of a named schedule (module docstring)."""
    if name == "linear":
        scale = 1000.0 / num_timesteps
        return np.linspace(scale * 1e-4, scale * 0.02, num_timesteps, dtype=np.float64)
    if name == "squaredcos_cap_v2":
        def alpha_bar(u):
            return math.cos((u + 0.008) / 1.008 * math.pi / 2) ** 2

        return np.array([min(1.0 - alpha_bar((i + 1) / num_timesteps) / alpha_bar(i / num_timesteps), 0.999)
                         for i in range(num_timesteps)], dtype=np.float64)
    raise InvalidInputError(f"diffusion schedule must be one of {SCHEDULES}, got {name!r}")


@dataclasses.dataclass(frozen=True)
class DiffusionConfig:
    """The Gaussian diffusion NWM samples and trains with (hashable: a static jit argument).

    num_steps: S, the respaced sampling steps, ``space_timesteps(train_steps, str(S))``; 250 is
      NWM's evaluation and planning value (``create_diffusion("250")``). Training always uses the
      full ``train_steps`` process (``create_diffusion("")``).
    respacing: a ``space_timesteps`` spec (``"ddim50"``, ``"10,15,20"``, ``""``) that, when set,
      replaces ``num_steps``; ``None`` uses ``str(num_steps)``.
    train_steps: T of the original process (1000).
    schedule: ``"linear"`` (NWM's) or ``"squaredcos_cap_v2"``.
    method: ``"ddpm"`` (ancestral sampling, NWM's ``p_sample_loop``) or ``"ddim"`` (DDIM Eq. 12).
    eta: DDIM's noise scale (0: deterministic; 1: DDPM's posterior variance); only for ``"ddim"``.
    clip_denoised: clip the x_0 prediction to [-1, 1] before it is used (NWM samples with False).
    learn_sigma: the network outputs ``[N, L, 2C]``, epsilon then the learned-range variance values
      (NWM's); False: ``[N, L, C]`` epsilon with the fixed-large variance ``beta_t``.
    """

    num_steps: int = 250
    respacing: str | None = None
    train_steps: int = 1000
    schedule: str = "linear"
    method: str = "ddpm"
    eta: float = 0.0
    clip_denoised: bool = False
    learn_sigma: bool = True

    def __post_init__(self):
        if self.train_steps < 2:
            raise InvalidInputError(f"diffusion train_steps must be >= 2, got {self.train_steps}")
        if self.schedule not in SCHEDULES:
            raise InvalidInputError(f"diffusion schedule must be one of {SCHEDULES}, got {self.schedule!r}")
        if self.method not in METHODS:
            raise InvalidInputError(f"diffusion method must be one of {METHODS}, got {self.method!r}")
        if self.eta < 0 or (self.eta != 0 and self.method != "ddim"):
            raise InvalidInputError(f"diffusion eta must be >= 0 and is used only by method='ddim'; got eta="
                                    f"{self.eta} with method={self.method!r}")
        betas = betas_for(self.schedule, self.train_steps)
        if not (np.all(betas > 0) and np.all(betas <= 1)):
            raise InvalidInputError(f"the {self.schedule!r} schedule with train_steps={self.train_steps} has betas "
                                    f"outside (0, 1]; use train_steps >= 20")
        if self.respacing is None and not 2 <= self.num_steps <= self.train_steps:
            raise InvalidInputError(f"diffusion num_steps must be in [2, train_steps={self.train_steps}], got "
                                    f"{self.num_steps}")
        if len(space_timesteps(self.train_steps, self.respacing_spec)) < 2:
            # With one step the clipped posterior log-variance has no index 1 to borrow (NWM's code
            # builds an empty table there too).
            raise InvalidInputError(f"respacing {self.respacing!r} keeps fewer than 2 steps; keep at least 2")

    @property
    def respacing_spec(self) -> str:
        """The ``space_timesteps`` spec of the sampling process."""
        return self.respacing if self.respacing is not None else str(self.num_steps)

    @property
    def num_evaluations(self) -> int:
        """Network evaluations per prediction: one per kept step (the flow samplers' counterpart)."""
        return len(space_timesteps(self.train_steps, self.respacing_spec))

    @property
    def shift(self) -> None:
        """No time-grid shift (a flow sampler's setting); reports read it from either kind of sampler."""
        return None


@dataclasses.dataclass(frozen=True, eq=False)
class Schedule:
    """One (possibly respaced) process: ``[S]`` float64 tables indexed by the step ``i`` in [0, S).

    ``timestep_map [S]`` int64 holds the original timestep of each step (what the network sees).
    ``large_variance`` / ``large_log_variance`` are the fixed-large choice (``beta_i``, with
    ``beta~_1`` at i = 0 for a better decoder likelihood); the learned range interpolates between
    ``posterior_log_variance_clipped`` and ``log_betas``.
    """

    timestep_map: np.ndarray
    betas: np.ndarray
    log_betas: np.ndarray
    alphas_cumprod: np.ndarray
    alphas_cumprod_prev: np.ndarray
    sqrt_alphas_cumprod: np.ndarray
    sqrt_one_minus_alphas_cumprod: np.ndarray
    sqrt_recip_alphas_cumprod: np.ndarray
    sqrt_recipm1_alphas_cumprod: np.ndarray
    posterior_variance: np.ndarray
    posterior_log_variance_clipped: np.ndarray
    posterior_mean_coef1: np.ndarray
    posterior_mean_coef2: np.ndarray
    large_variance: np.ndarray
    large_log_variance: np.ndarray

    @property
    def num_steps(self) -> int:
        return int(self.betas.shape[0])


def build_schedule(base_betas: np.ndarray, kept: list[int]) -> Schedule:
    """The process that keeps the original steps ``kept`` of the chain with ``base_betas [T]``."""
    base_abar = np.cumprod(1.0 - np.asarray(base_betas, np.float64))
    timestep_map = np.asarray(kept, np.int64)
    kept_abar = base_abar[timestep_map]
    betas = 1.0 - kept_abar / np.append(1.0, kept_abar[:-1])
    alphas = 1.0 - betas
    abar = np.cumprod(alphas)  # recomputed from the new betas, as NWM's GaussianDiffusion does
    abar_prev = np.append(1.0, abar[:-1])
    post_var = betas * (1.0 - abar_prev) / (1.0 - abar)
    large_var = np.append(post_var[1], betas[1:])
    return Schedule(
        timestep_map=timestep_map,
        betas=betas,
        log_betas=np.log(betas),
        alphas_cumprod=abar,
        alphas_cumprod_prev=abar_prev,
        sqrt_alphas_cumprod=np.sqrt(abar),
        sqrt_one_minus_alphas_cumprod=np.sqrt(1.0 - abar),
        sqrt_recip_alphas_cumprod=np.sqrt(1.0 / abar),
        sqrt_recipm1_alphas_cumprod=np.sqrt(1.0 / abar - 1.0),
        posterior_variance=post_var,
        posterior_log_variance_clipped=np.log(np.append(post_var[1], post_var[1:])),
        posterior_mean_coef1=betas * np.sqrt(abar_prev) / (1.0 - abar),
        posterior_mean_coef2=(1.0 - abar_prev) * np.sqrt(alphas) / (1.0 - abar),
        large_variance=large_var,
        large_log_variance=np.log(large_var),
    )


@functools.lru_cache(maxsize=32)
def schedule(config: DiffusionConfig) -> Schedule:
    """The sampling process of ``config``: ``config.respacing_spec`` steps of the ``train_steps`` chain."""
    return build_schedule(betas_for(config.schedule, config.train_steps),
                          space_timesteps(config.train_steps, config.respacing_spec))


@functools.lru_cache(maxsize=32)
def training_schedule(config: DiffusionConfig) -> Schedule:
    """The full ``train_steps`` process training uses (respacing ``""``; ``timestep_map`` = identity)."""
    return build_schedule(betas_for(config.schedule, config.train_steps), list(range(config.train_steps)))
