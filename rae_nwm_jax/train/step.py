"""One optimizer step, pure: ``train_step(state, batch, key) -> (state, metrics)``.

``loss_fn(params, constants, batch, key) -> (loss, aux)`` is the objective (flow matching, Eq. 5, or
DINO-Reg, supplement C); ``aux`` is a dict of scalar metrics (e.g. gate statistics). The step key is
``fold_in(key, state.step)``, so a resumed run draws exactly the keys an uninterrupted one would.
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
    loss or gradient norm is not finite leaves the state untouched and reports ``finite = 0``.
    """
    ema_decay = float(train_cfg["ema_decay"])
    schedule = learning_rate_schedule(train_cfg)

    def train_step(state: TrainState, batch, key: jax.Array):
        rng = jax.random.fold_in(key, state.step)

        def objective(params):
            loss, aux = loss_fn(params, state.constants, batch, rng)
            return loss.astype(jnp.float32), aux

        (loss, aux), grads = jax.value_and_grad(objective, has_aux=True)(state.params)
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
        new = jax.tree.map(lambda n, o: jnp.where(finite, n, o), new, state)
        metrics = {
            "loss": loss,
            "grad_norm": grad_norm,
            "lr": schedule(state.step),
            "finite": finite.astype(jnp.int32),
            **{k: jnp.asarray(v, jnp.float32) for k, v in aux.items()},
        }
        return new, metrics

    return train_step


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


def make_world_model_loss(apply_fn, train_cfg: dict, condition_fn=None) -> LossFn:
    """The world-model objective on a pipeline batch (``flatten_goals``).

    ``train.objective``: ``"flow"`` (Eq. 5, times per ``train.time_sampling``/``train.time_shift``),
    ``"dino_reg"`` (supplement C) or ``"reflow"`` (distillation from the teacher kept in
    ``constants["teacher"]``, settings in ``train.distill``: ``flow.path.reflow_loss``). With ``condition_fn(variables, t, y, rel_t) -> GlobalCondition``
    (CDiT-DH's ``condition`` method) ``aux`` carries ``gate_metrics`` at training-distributed times.
    """
    from rae_nwm_jax.flow.path import dino_reg_loss, flow_matching_loss, sample_time, shift_factor

    objective = train_cfg["objective"]
    if objective not in ("flow", "dino_reg", "reflow"):
        raise ValueError(f"train.objective must be 'flow', 'dino_reg' or 'reflow', got {objective!r}")
    if objective == "reflow":
        from rae_nwm_jax.flow.path import reflow_loss
        from rae_nwm_jax.flow.samplers import SamplerConfig

        distill = train_cfg["distill"]
        teacher_sampler = SamplerConfig(distill["teacher_sampler"], int(distill["teacher_steps"]))
        student_steps = int(distill["student_steps"])
    shift = train_cfg["time_shift"]
    time_sampling = train_cfg["time_sampling"]

    def apply_f32(*args):
        # The squared error and its mean are taken in float32 whatever the compute dtype.
        return apply_fn(*args).astype(jnp.float32)

    def loss_fn(params, constants, batch, key):
        # A distillation run keeps the frozen teacher's params among the constants (train.distill).
        teacher = constants.get("teacher") if isinstance(constants, dict) else None
        if teacher is not None:
            constants = {k: v for k, v in constants.items() if k != "teacher"}
        variables = {"params": params, "constants": constants}
        b = flatten_goals(batch)
        x, x_cond = b["x"].astype(jnp.float32), b["x_cond"].astype(jnp.float32)
        if objective == "reflow":
            loss = reflow_loss(apply_f32, variables, {"params": teacher, "constants": constants}, key, x_cond,
                               b["y"], b["rel_t"], teacher_sampler=teacher_sampler, student_steps=student_steps,
                               shift=shift)  # fmt: skip
        elif objective == "flow":
            loss = flow_matching_loss(apply_f32, variables, key, x, x_cond, b["y"], b["rel_t"],
                                      shift=shift, time_sampling=time_sampling)
        else:
            loss = dino_reg_loss(apply_f32, variables, x, x_cond, b["y"], b["rel_t"])
        if condition_fn is None:
            return loss, {}
        n, l, d = x.shape
        t = sample_time(jax.random.fold_in(key, 1), n, shift_factor(l, d) if shift is None else shift, time_sampling)
        cond = condition_fn(variables, t, b["y"], b["rel_t"])
        return loss, jax.tree.map(jax.lax.stop_gradient, gate_metrics(cond))

    return loss_fn
