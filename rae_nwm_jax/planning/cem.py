"""Cross-entropy-method planning in token space (docs/protocol.md#cem), as one jitted program.

For each planning problem (context frames + goal tokens) CEM samples candidates from a Gaussian
over control points, expands them to per-step actions (``trajectory_samplers``), rolls every
candidate out with the world model, scores the **final** predicted latent against the goal with
the DINO distance, and refits the Gaussian to the elites. Problems are ``vmap``ped, the
optimisation steps run in ``lax.scan``, and :func:`plan_sharded` spreads problems over devices.
The score is pluggable (``score_fn``, static, e.g. an image score of the decoded final frame; see
``planning.scores.dino_score`` for the signature).

The world model enters as a static ``rollout_fn(variables, context [N, C, L, D], actions [N, T, 3],
frames_per_step: int, key) -> tokens [N, T, L, D]`` (normalized actions; each step predicts
``frames_per_step`` frames ahead, ``rel_t = frames_per_step / 128``); :class:`WorldModelRollout`
makes one from a world model's ``apply``. Variables are an argument of the jitted program, never
closed over. Pass the same (or an equal) ``rollout_fn`` each call: a fresh lambda recompiles.
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from rae_nwm_jax.errors import InvalidInputError
from rae_nwm_jax.flow.rollout import rollout
from rae_nwm_jax.flow.samplers import SamplerConfig
from rae_nwm_jax.options import renamed_fields
from rae_nwm_jax.planning import trajectory_samplers as ts
from rae_nwm_jax.planning.motion_prior import MotionPrior
from rae_nwm_jax.planning.scores import dino_score


@dataclasses.dataclass(frozen=True)
class WorldModelRollout:
    """A ``rollout_fn`` for :func:`cem_plan` from ``apply_fn(variables, x_t, t, y, x_cond, rel_t)``.

    Sequential rollout (``flow.rollout.rollout``): predictions are fed back as context. Hashable,
    so equal instances reuse the compiled planner.
    """

    apply_fn: Callable
    sampler: SamplerConfig = SamplerConfig()  # or, for NWM, a diffusion.DiffusionConfig

    def __call__(self, variables, context, actions, frames_per_step, key):
        return rollout(self.apply_fn, variables, key, context, actions, frames_per_step, self.sampler)


@renamed_fields(sampler="trajectory")
@dataclasses.dataclass(frozen=True)
class CEMConfig:
    """CEM settings. Defaults are the authors' planning script (120 samples, top-3, 1 step).

    ``trajectory`` is the candidates' parametrisation (``trajectory_samplers``), not the world
    model's ODE sampler (``WorldModelRollout.sampler``)."""

    num_samples: int = 120
    horizon: int = 8  # per-step actions; the goal is ``horizon`` frames ahead
    num_elites: int = 3  # NWM uses 5
    opt_steps: int = 1  # the authors' script uses 1; the paper sweeps 1..15
    trajectory: str = "curve"  # "curve" (3 control points) or "line" (1)
    rollout_stride: int = 1  # frames per world-model step; actions are summed per stride
    num_repeat_eval: int = 1  # rollouts averaged per candidate (the world model is stochastic)
    # The authors' optional motion prior (planning.motion_prior); prior_mix 0 turns it off.
    prior_mix: float = 0.0
    backtrack_allow: float = 0.0
    prior_beta: float = 0.8

    def __post_init__(self):
        ts.num_control_points(self.trajectory)  # validates the name
        self.motion_prior  # validates the prior's values
        if not 2 <= self.num_elites <= self.num_samples:
            raise InvalidInputError(f"CEMConfig: num_elites={self.num_elites} must be in [2, num_samples="
                             f"{self.num_samples}] (the unbiased std needs two elites)")
        if self.opt_steps < 1 or self.num_repeat_eval < 1:
            raise InvalidInputError("CEMConfig: opt_steps and num_repeat_eval must be >= 1")
        if self.rollout_stride < 1 or self.horizon % self.rollout_stride:
            raise InvalidInputError(f"CEMConfig: horizon={self.horizon} must be a positive multiple of "
                             f"rollout_stride={self.rollout_stride}")

    @property
    def num_control_points(self) -> int:
        return ts.num_control_points(self.trajectory)

    @property
    def motion_prior(self) -> MotionPrior:
        return MotionPrior(self.prior_mix, self.backtrack_allow, self.prior_beta)

    @property
    def rollout_steps(self) -> int:
        return self.horizon // self.rollout_stride


class CEMResult(NamedTuple):
    """Planner output for ``N`` problems (``P`` control points, ``H`` steps, ``S`` opt steps)."""

    mu: jax.Array  # [N, P, 3] the plan: final Gaussian mean over (dx, dy, b)
    sigma: jax.Array  # [N, P, 3] final Gaussian std
    actions: jax.Array  # [N, H, 3] the plan's per-step actions (normalized dxy, yaw rad)
    trajectory: jax.Array  # [N, H, 2] cumsum of unnormalized dxy, waypoint-spacing units
    final_yaw: jax.Array  # [N] sum of per-step yaws, radians
    score: jax.Array  # [N] score (score_fn; DINO distance by default) of the plan's final predicted latent
    elite_scores: jax.Array  # [N, S, K] elite scores of each optimisation step, ascending


def stride_actions(actions, stride: int):
    """Sum per-step actions ``[..., H, 3]`` over groups of ``stride`` -> ``[..., H / stride, 3]``.

    Both dxy (min-max with symmetric bounds is linear) and yaw add, as in the reference rollout.
    """
    h = actions.shape[-2]
    return actions.reshape(*actions.shape[:-2], h // stride, stride, 3).sum(axis=-2)


def cem_update(samples, scores, num_elites: int):
    """CEM refit: the ``num_elites`` lowest-score samples give ``mu = mean``, ``sigma = std``.

    Args:
      samples: ``[M, P, 3]`` candidates; scores: ``[M]`` (lower is better).
    Returns:
      ``(mu [P, 3], sigma [P, 3], elite_scores [K])`` with the unbiased (ddof=1) std.
    """
    neg_top, idx = jax.lax.top_k(-scores, num_elites)
    elites = samples[idx]
    return elites.mean(axis=0), elites.std(axis=0, ddof=1), -neg_top


def _score_candidates(variables, context, goal, ctrl, key, rollout_fn, cfg: CEMConfig, score):
    """Score ``[M]`` (lower is better) of each candidate ``ctrl [M, P, 3]`` for one problem.

    ``context [C, L, D]``, ``goal [L, D]``; ``score = (score_fn, score_variables, score_input)``.
    Each candidate is rolled out ``num_repeat_eval`` times with independent noise and the scores
    of its final predicted frame averaged.
    """
    m = ctrl.shape[0]
    expand = functools.partial(ts.candidate_actions, horizon=cfg.horizon, motion=cfg.motion_prior)
    actions = jax.vmap(expand)(ctrl)
    actions = stride_actions(actions, cfg.rollout_stride)
    reps = cfg.num_repeat_eval
    actions = jnp.tile(actions, (reps, 1, 1))
    ctx = jnp.broadcast_to(context, (reps * m, *context.shape))
    pred = rollout_fn(variables, ctx, actions, cfg.rollout_stride, key)
    expected = (reps * m, cfg.rollout_steps, *context.shape[1:])
    if pred.shape != expected:
        raise InvalidInputError(f"rollout_fn returned shape {pred.shape}, expected {expected} "
                         "([N, T, L, D] predicted tokens for every step)")
    score_fn, score_variables, score_input = score
    scores = score_fn(score_variables, pred[:, -1], goal, score_input)
    if scores.shape != (reps * m,):
        raise InvalidInputError(f"score_fn returned shape {scores.shape}, expected ({reps * m},): one score "
                                "per final predicted frame")
    return scores.reshape(reps, m).mean(axis=0)


def _plan_one(variables, context, goal, mu0, sigma0, key, score_variables, score_input, rollout_fn,
              cfg: CEMConfig, score_fn):
    """CEM for one problem: ``context [C, L, D]``, ``goal [L, D]``, prior ``mu0, sigma0 [P, 3]``."""

    k_eps, k_roll = jax.random.split(key)
    # All steps' noise in one draw: fewer PRNG instances keeps the CPU compile short.
    eps = jax.random.normal(k_eps, (cfg.opt_steps, cfg.num_samples, *mu0.shape), mu0.dtype)
    roll_keys = jax.random.split(k_roll, cfg.opt_steps + 1)
    score = (score_fn, score_variables, score_input)

    def step(carry, xs):
        mu, sigma = carry
        step_eps, step_key = xs
        samples = mu + sigma * step_eps
        scores = _score_candidates(variables, context, goal, samples, step_key, rollout_fn, cfg, score)
        mu, sigma, elite_scores = cem_update(samples, scores, cfg.num_elites)
        return (mu, sigma), elite_scores

    (mu, sigma), elite_scores = jax.lax.scan(step, (mu0, sigma0), (eps, roll_keys[:-1]))
    final = _score_candidates(variables, context, goal, mu[None], roll_keys[-1], rollout_fn, cfg, score)[0]
    actions = ts.candidate_actions(mu, cfg.horizon, cfg.motion_prior)
    return CEMResult(mu=mu, sigma=sigma, actions=actions,
                     trajectory=ts.predicted_trajectory(actions),
                     final_yaw=actions[:, 2].sum(), score=final, elite_scores=elite_scores)


def _check_inputs(context, goal, mu0, sigma0, cfg: CEMConfig):
    if context.ndim != 4 or goal.ndim != 3 or context.shape[0] != goal.shape[0] \
            or context.shape[2:] != goal.shape[1:]:
        raise InvalidInputError(f"cem_plan: expected context [N, C, L, D] and goal [N, L, D], got "
                         f"{context.shape} and {goal.shape}")
    want = (cfg.num_control_points, 3)
    for name, a in (("mu0", mu0), ("sigma0", sigma0)):
        if a.shape[-2:] != want or a.ndim not in (2, 3):
            raise InvalidInputError(f"cem_plan: {name} has shape {a.shape}; the {cfg.trajectory!r} trajectory "
                             f"needs [{want[0]}, 3] or [N, {want[0]}, 3] (see ControlPointPrior.arrays)")


def problem_keys(key, n: int):
    """``n`` typed keys from one key (``fold_in(key, i)``) or checked as given (``[n]`` keys)."""
    if not jax.dtypes.issubdtype(key.dtype, jax.dtypes.prng_key):
        key = jax.random.wrap_key_data(key)
    if key.ndim == 0:
        return jax.vmap(jax.random.fold_in, in_axes=(None, 0))(key, jnp.arange(n))
    if key.shape != (n,):
        raise InvalidInputError(f"cem_plan: got keys of shape {key.shape} for {n} problems; pass one key or {n}")
    return key


@functools.partial(jax.jit, static_argnames=("rollout_fn", "cfg", "score_fn"))
def cem_plan(variables, context, goal, mu0, sigma0, key, *, rollout_fn, cfg: CEMConfig, score_fn=dino_score,
             score_variables=None, score_inputs=None) -> CEMResult:
    """Plan ``N`` problems at once.

    Args:
      variables: world-model variables, passed to ``rollout_fn`` unchanged.
      context: ``[N, C, L, D]`` context tokens; goal: ``[N, L, D]`` goal tokens.
      mu0, sigma0: prior ``[P, 3]`` (shared) or ``[N, P, 3]`` (per problem), normalized units.
      key: one PRNG key (problem ``i`` uses ``fold_in(key, i)``, so results do not depend on ``N``),
        or ``N`` keys, one per problem (a typed key array ``[N]`` or raw ``uint32 [N, 2]``): then a
        problem's answer depends only on its own inputs and key, whatever its neighbours.
      score_fn: static ``(score_variables, final [M, L, D], goal [L, D], score_input) -> [M]``, lower
        is better (default: the DINO distance, ``planning.scores.dino_score``).
      score_variables: a pytree handed to every ``score_fn`` call (e.g. decoder and LPIPS weights).
      score_inputs: a pytree with a leading problem axis ``N`` (e.g. goal images ``[N, H, W, 3]``);
        problem ``i``'s slice is ``score_fn``'s ``score_input``.
    Returns:
      :class:`CEMResult` with a leading problem axis.
    """
    _check_inputs(context, goal, mu0, sigma0, cfg)
    n = context.shape[0]
    mu0 = jnp.broadcast_to(mu0, (n, *mu0.shape[-2:])).astype(jnp.float32)
    sigma0 = jnp.broadcast_to(sigma0, (n, *sigma0.shape[-2:])).astype(jnp.float32)
    keys = problem_keys(key, n)
    plan_one = functools.partial(_plan_one, rollout_fn=rollout_fn, cfg=cfg, score_fn=score_fn)
    return jax.vmap(plan_one, in_axes=(None, 0, 0, 0, 0, 0, None, 0))(
        variables, context, goal, mu0, sigma0, keys, score_variables, score_inputs)


def problem_mesh(devices=None) -> Mesh:
    """A 1-D mesh with axis ``"problems"`` over ``devices`` (default: all devices)."""
    devices = jax.devices() if devices is None else devices
    return Mesh(np.asarray(devices), ("problems",))


def plan_sharded(variables, context, goal, mu0, sigma0, key, *, rollout_fn, cfg: CEMConfig,
                 mesh: Mesh | None = None, score_fn=dino_score, score_variables=None,
                 score_inputs=None) -> CEMResult:
    """:func:`cem_plan` with problems (and ``score_inputs``) sharded over a 1-D mesh, variables and
    ``score_variables`` replicated.

    ``N`` is padded (repeating the last problem) to a multiple of the mesh size; the padding is
    dropped from the result, which equals the unsharded result for the same ``key`` (one key, or
    ``N`` per-problem keys, as :func:`cem_plan` takes them).
    """
    mesh = problem_mesh() if mesh is None else mesh
    n = context.shape[0]
    pad = -n % mesh.size

    def padded(a):
        a = jnp.asarray(a)
        if pad:
            a = jnp.concatenate([a, jnp.repeat(a[-1:], pad, axis=0)], axis=0)
        return jax.device_put(a, NamedSharding(mesh, PartitionSpec("problems")))

    per_problem = [padded(a) if a.ndim == 3 else a for a in (mu0, sigma0)]
    typed = jax.dtypes.issubdtype(key.dtype, jax.dtypes.prng_key)
    if key.ndim > (0 if typed else 1):  # one key per problem: padded and sharded like the problems
        key = padded(jax.random.key_data(key) if typed else key)
    variables, score_variables = jax.device_put((variables, score_variables), NamedSharding(mesh, PartitionSpec()))
    result = cem_plan(variables, padded(context), padded(goal), *per_problem, key, rollout_fn=rollout_fn, cfg=cfg,
                      score_fn=score_fn, score_variables=score_variables,
                      score_inputs=jax.tree.map(padded, score_inputs))
    return jax.tree.map(lambda a: a[:n], result) if pad else result
