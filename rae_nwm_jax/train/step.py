"""One optimizer step, pure: ``train_step(state, batch, key) -> (state, metrics)``.

``loss_fn(params, constants, batch, key) -> (loss, aux)`` is the objective (flow matching, Eq. 5, or
DINO-Reg, supplement C); ``aux`` is a dict of scalar metrics (e.g. gate statistics). The step key is
``fold_in(key, state.step)``, so a resumed run draws exactly the keys an uninterrupted one would.

Gradient accumulation (``train.grad_accum = k``): the global batch is cut into ``k`` micro-batches
inside the step (``jax.lax.scan``), their gradients, losses and metrics averaged, then one optimizer
update, EMA update and non-finite guard: the update of the ``k``-times larger batch. The same random
draws too: every observation gets its own key (``observation_keys``: ``split(step key, B)`` over the
global batch), so a row's noise and flow time do not depend on which micro-batch it falls in.
"""

from __future__ import annotations

from typing import Any, Callable

import einops
import jax
import jax.numpy as jnp
import optax

from rae_nwm_jax.train.optim import ema_update, learning_rate_schedule
from rae_nwm_jax.train.state import TrainState

LossFn = Callable[[Any, Any, Any, jax.Array], tuple[jax.Array, dict]]


def make_train_step(loss_fn: LossFn, optimizer: optax.GradientTransformation, train_cfg: dict):
    """Build the (unjitted) step; ``sharding.jit_train_step`` adds shardings and donation.

    Mixed precision is the model's business (``model.dtype = "bfloat16"``: bf16 activations, params
    cast on use); the params, gradients, optimizer moments and EMA here stay float32. A step whose
    loss or gradient norm is not finite reports ``finite = 0`` and updates no parameter or moment
    (``train.on_nonfinite``, ``nonfinite_policy``).
    ``loss_fn`` receives one key per observation (``observation_keys``); with ``train.grad_accum = k``
    it sees ``k`` micro-batches of ``B / k`` observations (``micro_batches``) and their keys.
    """
    ema_decay = float(train_cfg["ema_decay"])
    schedule = learning_rate_schedule(train_cfg)
    accum = int(train_cfg.get("grad_accum", 1))  # configs saved before gradient accumulation lack the key
    skip = nonfinite_policy(train_cfg) == "skip"

    def train_step(state: TrainState, batch, key: jax.Array):
        rng = jax.random.fold_in(key, state.step)

        def objective(params, micro, keys):
            loss, aux = loss_fn(params, state.constants, micro, keys)
            return loss.astype(jnp.float32), {k: jnp.asarray(v, jnp.float32) for k, v in aux.items()}

        grad_fn = jax.value_and_grad(objective, has_aux=True)
        keys = observation_keys(rng, _batch_size(batch))
        if accum == 1:
            (loss, aux), grads = grad_fn(state.params, batch, keys)
        else:
            (loss, aux), grads = _accumulate(grad_fn, state.params, micro_batches(batch, accum),
                                             micro_batches(keys, accum), accum)
        grad_norm = optax.tree.norm(grads)
        updates, opt_state = optimizer.update(grads, state.opt_state, state.params)
        params = optax.apply_updates(state.params, updates)
        new = state.replace(
            step=state.step + 1,
            params=params,
            opt_state=opt_state,
            ema_params=ema_update(state.ema_params, params, ema_decay),
        )
        finite = jnp.isfinite(loss) & jnp.isfinite(grad_norm)
        if skip:
            # The authors' gradient scaler: no update, but the step, the LR schedule and the EMA (toward
            # the unchanged params) advance, and training goes on.
            kept = state.replace(step=state.step + 1, opt_state=advance_schedule(state.opt_state),
                                 ema_params=ema_update(state.ema_params, state.params, ema_decay))
        else:
            kept = state  # "stop": the loop stops at this step; the state is the last good one
        new = jax.tree.map(lambda n, o: jnp.where(finite, n, o), new, kept)
        metrics = {
            "loss": loss,
            "grad_norm": grad_norm,
            "lr": schedule(state.step),
            "finite": finite.astype(jnp.int32),
            **aux,
        }
        return new, metrics

    return train_step


NONFINITE_POLICIES = ("skip", "stop")


def nonfinite_policy(train_cfg: dict) -> str:
    """``train.on_nonfinite``: ``"skip"`` (default, the authors': a step whose loss or gradient norm is
    not finite changes no parameter or Adam moment, the step counter, LR schedule and EMA advance,
    training goes on) or ``"stop"`` (the state is left as it was and the loop stops there)."""
    policy = train_cfg.get("on_nonfinite", "skip")  # configs saved before the option: the authors' default
    if policy not in NONFINITE_POLICIES:
        raise ValueError(f"train.on_nonfinite must be one of {NONFINITE_POLICIES}, got {policy!r}")
    return policy


def advance_schedule(opt_state):
    """``opt_state`` with every optax schedule counter (``ScaleByScheduleState.count``) one step on and
    everything else (Adam's count and moments) unchanged: a skipped step's slot of the LR schedule."""
    def bump(s):
        if isinstance(s, optax.ScaleByScheduleState):
            return s._replace(count=optax.safe_int32_increment(s.count))
        return s

    return jax.tree.map(bump, opt_state, is_leaf=lambda s: isinstance(s, optax.ScaleByScheduleState))


def _batch_size(batch) -> int:
    return jax.tree.leaves(batch)[0].shape[0]


def _is_one_key(key) -> bool:
    typed = jax.dtypes.issubdtype(key.dtype, jax.dtypes.prng_key)
    return key.ndim == (0 if typed else 1)


def observation_keys(key: jax.Array, n: int) -> jax.Array:
    """One PRNG key per observation of a batch of ``n``: ``split(key, n)`` (``[n]`` keys are returned
    as they are). Observation ``i``'s draws depend only on key ``i``, whatever batch it is part of."""
    return jax.random.split(key, n) if _is_one_key(key) else key


def micro_batches(tree, k: int):
    """``[B, ...]`` leaves -> ``[k, B/k, ...]``: micro-batch ``j`` holds rows ``j, j+k, j+2k, ...``.

    Each device holds a contiguous block of the global batch's rows (``sharding.batch_sharding``);
    this interleaved cut gives every micro-batch an equal part of each block, so it keeps the batch
    sharding and no rows move between devices.
    """
    n = _batch_size(tree)
    if n % k:
        raise ValueError(f"train.grad_accum={k} does not divide the batch of {n} observations")
    return jax.tree.map(lambda a: a.reshape((n // k, k) + a.shape[1:]).swapaxes(0, 1), tree)


def _accumulate(grad_fn, params, micro, keys, k: int):
    """Mean of ``grad_fn(params, micro_j, keys_j) = ((loss, aux), grads)`` over the ``k`` micro-batches
    (equal sizes, so the mean of their means is the mean over the whole batch)."""
    first = jax.tree.map(lambda a: a[0], (micro, keys))
    total = jax.tree.map(lambda s: jnp.zeros(s.shape, s.dtype), jax.eval_shape(grad_fn, params, *first))

    def add(acc, xs):
        return jax.tree.map(jnp.add, acc, grad_fn(params, *xs)), None

    total, _ = jax.lax.scan(add, total, (micro, keys))
    return jax.tree.map(lambda x: x / k, total)


def flatten_goals(batch: dict) -> dict:
    """Pipeline batch -> model batch: each observation's ``G`` goals share its context.

    ``{"context" [B,C,L,D], "goals" [B,G,L,D], "actions" [B,G,3], "rel_t" [B,G]}`` ->
    ``{"x" [B*G,L,D], "x_cond" [B*G,C,L,D], "y" [B*G,3], "rel_t" [B*G]}`` (row ``b*G + g``). Done on
    device, so the context crosses the host-device link once, not ``G`` times.
    """
    b, g = batch["goals"].shape[:2]
    return {
        "x": einops.rearrange(batch["goals"], "b g l d -> (b g) l d"),
        "x_cond": einops.repeat(batch["context"], "b c l d -> (b g) c l d", g=g),
        "y": batch["actions"].reshape(b * g, 3),
        "rel_t": batch["rel_t"].reshape(b * g).astype(jnp.float32),
    }


def gate_metrics(cond) -> dict:
    """Per-step gate monitor from a ``GlobalCondition``: the mean gate ``g`` and the batch medians of
    supplement D's ``P_dyn`` and ``R_dyn`` (``model.conditioning.dynamics_share``)."""
    from rae_nwm_jax.model.conditioning import dynamics_share

    p_dyn, r_dyn = dynamics_share(cond)
    return {"gate/mean": jnp.mean(cond.g.astype(jnp.float32)), "gate/p_dyn_median": jnp.median(p_dyn),
            "gate/r_dyn_median": jnp.median(r_dyn)}


OBJECTIVES = ("flow", "dino_reg", "reflow", "diffusion")


def diffusion_training_config(train_cfg: dict):
    """``train.diffusion`` (NWM's objective) as the ``DiffusionConfig`` of its training process: the
    un-respaced schedule (``create_diffusion("")``: ``train_steps`` = 1000 linear betas by default)."""
    from rae_nwm_jax.diffusion import DiffusionConfig

    d = dict(train_cfg.get("diffusion") or {})
    steps = int(d.pop("train_steps", 1000))
    schedule = d.pop("schedule", "linear")
    learn_sigma = bool(d.pop("learn_sigma", True))
    if d:
        raise ValueError(f"train.diffusion: unknown settings {sorted(d)} (known: train_steps, schedule, learn_sigma)")
    return DiffusionConfig(num_steps=steps, train_steps=steps, schedule=schedule, learn_sigma=learn_sigma)


def make_world_model_loss(apply_fn, train_cfg: dict, condition_fn=None) -> LossFn:
    """The world-model objective on a pipeline batch (``flatten_goals``).

    ``train.objective``: ``"flow"`` (Eq. 5, times per ``train.time_sampling``/``train.time_shift``),
    ``"dino_reg"`` (supplement C), ``"diffusion"`` (NWM's: noise MSE plus the variational bound of the
    learned variance, ``diffusion.training_losses``, settings in ``train.diffusion``) or ``"reflow"`` (distillation from the teacher kept in
    ``constants["teacher"]``, settings in ``train.distill``: ``flow.reflow.reflow_loss``). With ``condition_fn(variables, t, y, rel_t) -> GlobalCondition``
    (CDiT-DH's ``condition`` method) ``aux`` carries ``gate_metrics`` at training-distributed times.
    ``key``: one key, or one per observation (``observation_keys``); the flow and reflow objectives
    draw each observation's noise and times from its own key.
    """
    from rae_nwm_jax.flow.path import dino_reg_loss, flow_matching_loss, sample_time, shift_factor

    objective = train_cfg["objective"]
    if objective not in OBJECTIVES:
        raise ValueError(f"train.objective must be one of {OBJECTIVES}, got {objective!r}")
    if objective == "diffusion":
        from rae_nwm_jax import diffusion
        from rae_nwm_jax.flow.rollout import conditional_velocity

        dcfg = diffusion_training_config(train_cfg)
    if objective == "reflow":
        from rae_nwm_jax.flow.reflow import reflow_loss
        from rae_nwm_jax.flow.samplers import SamplerConfig

        distill = train_cfg["distill"]
        teacher_sampler = SamplerConfig(distill["teacher_sampler"], int(distill["teacher_steps"]))
        student_steps = int(distill["student_steps"])
    shift = train_cfg["time_shift"]
    time_sampling = train_cfg["time_sampling"]

    def apply_f32(*args):
        # The squared error and its mean are taken in float32 whatever the compute dtype.
        return apply_fn(*args).astype(jnp.float32)

    def row_loss(variables, teacher, b, key):
        """The random objectives on flattened rows ``b`` (``flatten_goals``) with one key."""
        x, x_cond = b["x"].astype(jnp.float32), b["x_cond"].astype(jnp.float32)
        if objective == "diffusion":  # NWM's: train.py's diffusion.training_losses on uniform steps
            k_t, k_noise = jax.random.split(key)
            t = diffusion.sample_timesteps(k_t, x.shape[0], dcfg)
            model = conditional_velocity(apply_f32, variables, x_cond, b["y"], b["rel_t"])  # NWM's eps and variance
            noise = jax.random.normal(k_noise, x.shape, jnp.float32)
            return jnp.mean(diffusion.training_losses(model, x, t, noise, dcfg)["loss"])
        if objective == "reflow":
            return reflow_loss(apply_f32, variables, {"params": teacher, "constants": variables["constants"]}, key,
                               x_cond, b["y"], b["rel_t"], teacher_sampler=teacher_sampler,
                               student_steps=student_steps, shift=shift)  # fmt: skip
        return flow_matching_loss(apply_f32, variables, key, x, x_cond, b["y"], b["rel_t"], shift=shift,
                                  time_sampling=time_sampling)

    def loss_fn(params, constants, batch, key):
        # A distillation run keeps the frozen teacher's params among the constants (train.distill).
        teacher = constants.get("teacher") if isinstance(constants, dict) else None
        if teacher is not None:
            constants = {k: v for k, v in constants.items() if k != "teacher"}
        variables = {"params": params, "constants": constants}
        keys = observation_keys(key, batch["goals"].shape[0])
        b = flatten_goals(batch)
        if objective == "dino_reg":  # deterministic: the whole batch at once
            loss = dino_reg_loss(apply_f32, variables, b["x"].astype(jnp.float32), b["x_cond"].astype(jnp.float32),
                                 b["y"], b["rel_t"])  # fmt: skip
        else:
            # Each observation draws from its own key (its G goals' noise and times), so its draws do not
            # depend on the batch it is in (train.grad_accum); every observation has the same number of
            # elements, so the mean of the per-observation MSEs is the batch MSE.
            def one(obs, k):
                return row_loss(variables, teacher, flatten_goals(jax.tree.map(lambda a: a[None], obs)), k)

            loss = jnp.mean(jax.vmap(one)(batch, keys))
        if condition_fn is None:
            return loss, {}
        g, l, d = batch["goals"].shape[1:]
        s = shift_factor(l, d) if shift is None else shift
        t = jax.vmap(lambda k: sample_time(jax.random.fold_in(k, 1), g, s, time_sampling))(keys).reshape(-1)
        cond = condition_fn(variables, t, b["y"], b["rel_t"])
        return loss, jax.tree.map(jax.lax.stop_gradient, gate_metrics(cond))

    return loss_fn
