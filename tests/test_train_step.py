"""Train step: optimizer vs PyTorch, EMA, constants, keys, non-finite guard, the loop on the tiny CDiT-DH.

The stand-in world model these and the other training tests use lives in ``fixtures_train``.
"""


import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from rae_nwm_jax.configs import apply_overrides, load_config
from rae_nwm_jax.train.optim import ema_update, learning_rate_schedule, make_optimizer
from rae_nwm_jax.train.state import create_train_state
from rae_nwm_jax.train.step import flatten_goals, make_train_step, make_world_model_loss
from fixtures_train import standin_config, standin_model, toy_batch


def test_schedule_is_linear_from_lr_to_end_lr():
    cfg = load_config("rae_nwm_b")["train"] | {"num_steps": 100}
    sched = learning_rate_schedule(cfg)
    # Analytic: lr(s) = 1e-4 + (1e-6 - 1e-4) * s / 100, constant afterwards.
    for s in [0, 1, 37, 100, 150]:
        expected = 1e-4 + (1e-6 - 1e-4) * min(s, 100) / 100
        np.testing.assert_allclose(float(sched(s)), expected, rtol=1e-6)
    paper = load_config("paper_recipe")["train"] | {"num_steps": 10}
    assert float(learning_rate_schedule(paper)(0)) == pytest.approx(2e-4)
    assert float(learning_rate_schedule(paper)(10)) == pytest.approx(2e-6)


def test_optimizer_matches_torch_adamw_with_clipping_and_linear_decay():
    """Reference recipe (AdamW 0.9/0.95, wd 0, clip 1.0, linear decay) vs torch.optim.AdamW +
    clip_grad_norm_ + LambdaLR on the same gradients; tolerance 1e-6 relative on the params."""
    import torch  # here, not at the top: the multi-process test imports this module in subprocesses
    cfg = load_config("rae_nwm_b")["train"] | {"num_steps": 5, "weight_decay": 0.01}
    rng = np.random.default_rng(0)
    p0 = rng.standard_normal((4, 3)).astype(np.float32)
    grads = [rng.standard_normal((4, 3)).astype(np.float32) * s for s in (0.1, 3.0, 0.5, 10.0)]

    tx = make_optimizer(cfg)
    params, state = jnp.asarray(p0), tx.init(jnp.asarray(p0))
    tp = torch.nn.Parameter(torch.tensor(p0))
    topt = torch.optim.AdamW([tp], lr=cfg["lr"], betas=(cfg["b1"], cfg["b2"]), eps=cfg["eps"],
                             weight_decay=cfg["weight_decay"])
    lr_ratio = lambda s: (cfg["lr"] + (cfg["end_lr"] - cfg["lr"]) * min(s, 5) / 5) / cfg["lr"]  # noqa: E731
    tsched = torch.optim.lr_scheduler.LambdaLR(topt, lr_ratio)
    for g in grads:
        updates, state = tx.update(jnp.asarray(g), state, params)
        params = optax.apply_updates(params, updates)
        tp.grad = torch.tensor(g)
        torch.nn.utils.clip_grad_norm_([tp], cfg["grad_clip"])
        topt.step()
        tsched.step()
        np.testing.assert_allclose(np.asarray(params), tp.detach().numpy(), rtol=1e-6, atol=1e-8)


def test_ema_update_is_the_exponential_average():
    ema = {"w": jnp.zeros(3)}
    for k in range(1, 4):
        ema = ema_update(ema, {"w": jnp.full(3, float(k))}, 0.9)
    # Analytic: 0.9^2*0.1*1 + 0.9*0.1*2 + 0.1*3
    np.testing.assert_allclose(np.asarray(ema["w"]), 0.081 + 0.18 + 0.3, rtol=1e-6)


def test_flatten_goals_pairs_each_goal_with_its_context():
    b = toy_batch(n=3, g=2)
    f = flatten_goals(jax.tree.map(jnp.asarray, b))
    assert f["x"].shape == (6, 4, 16) and f["x_cond"].shape == (6, 2, 4, 16)
    for obs in range(3):
        for g in range(2):
            row = obs * 2 + g
            np.testing.assert_array_equal(f["x"][row], b["goals"][obs, g])
            np.testing.assert_array_equal(f["x_cond"][row], b["context"][obs])
            np.testing.assert_array_equal(f["y"][row], b["actions"][obs, g])
            assert float(f["rel_t"][row]) == b["rel_t"][obs, g]


def _standin_step(config):
    init_fn, apply_fn, _ = standin_model(config)
    tx = make_optimizer(config["train"])
    loss_fn = make_world_model_loss(apply_fn, config["train"])
    step = jax.jit(make_train_step(loss_fn, tx, config["train"]))
    return create_train_state(init_fn(jax.random.PRNGKey(0)), tx), step, loss_fn


def test_step_updates_params_not_constants_and_folds_the_step_into_the_key():
    config = standin_config()
    state, step, loss_fn = _standin_step(config)
    batch = jax.tree.map(jnp.asarray, toy_batch())
    key = jax.random.PRNGKey(3)
    assert "W" not in str(jax.tree_util.tree_structure(state.opt_state))  # constants unseen by optax
    new, metrics = step(state, batch, key)
    assert int(new.step) == 1 and int(metrics["finite"]) == 1
    np.testing.assert_array_equal(new.constants["W"], state.constants["W"])
    assert not np.allclose(new.params["out"]["kernel"], state.params["out"]["kernel"])
    # The step's loss is loss_fn at fold_in(key, step), before the update.
    expected, _ = jax.jit(loss_fn)(state.params, state.constants, batch, jax.random.fold_in(key, 0))
    np.testing.assert_allclose(float(metrics["loss"]), float(expected), rtol=1e-6)
    # Same key and batch, next step -> a different fold-in, hence a different noise draw.
    _, m2 = step(new.replace(params=state.params, opt_state=state.opt_state), batch, key)
    assert float(m2["loss"]) != float(metrics["loss"])
    # EMA after one step: decay * p0 + (1 - decay) * p1.
    d = config["train"]["ema_decay"]
    np.testing.assert_allclose(new.ema_params["out"]["kernel"],
                               d * state.params["out"]["kernel"] + (1 - d) * new.params["out"]["kernel"], rtol=1e-6)


def test_nonfinite_step_under_skip_updates_no_parameter_and_advances_step_schedule_and_ema():
    """A NaN batch under the default "skip" (the authors' gradient scaler, docs/protocol.md#training-recipe:
    "skips the update and training goes on (EMA and LR schedule still advance)"): no parameter or Adam
    moment changes; the step counter, the schedule's counter (not Adam's) and the EMA (toward the
    unchanged params) advance; the next finite step trains."""
    config = standin_config()
    assert config["train"]["on_nonfinite"] == "skip"  # the default
    state, step, _ = _standin_step(config)
    batch = jax.tree.map(jnp.asarray, toy_batch())
    key = jax.random.PRNGKey(3)
    s1, _ = step(state, batch, key)
    bad = {**batch, "goals": jnp.full_like(batch["goals"], jnp.nan)}
    s2, m = step(s1, bad, key)
    assert int(m["finite"]) == 0
    same = lambda a, b: jax.tree.map(np.testing.assert_array_equal, a, b)  # noqa: E731
    same(s2.params, s1.params)
    adam, _, sched = s2.opt_state[1]
    adam1, _, sched1 = s1.opt_state[1]
    same((adam.mu, adam.nu, adam.count), (adam1.mu, adam1.nu, adam1.count))
    assert int(s2.step) == int(s1.step) + 1 and int(sched.count) == int(sched1.count) + 1
    d = config["train"]["ema_decay"]
    jax.tree.map(lambda e2, e1, p: np.testing.assert_allclose(e2, d * e1 + (1 - d) * p, rtol=1e-6),
                 s2.ema_params, s1.ema_params, s1.params)
    s3, m3 = step(s2, batch, key)  # and training goes on
    assert int(m3["finite"]) == 1 and not np.allclose(s3.params["out"]["kernel"], s1.params["out"]["kernel"])


def test_dino_reg_objective_regresses_the_goal_tokens_from_the_last_context_frame():
    """DINO-Reg (supplement C): loss = MSE(f(x_t=last context frame, t=1 | context, action, k), goal),
    no noise drawn."""
    config = standin_config(**{"train.objective": "dino_reg"})
    init_fn, apply_fn, _ = standin_model(config)
    variables = init_fn(jax.random.PRNGKey(0))
    loss_fn = jax.jit(make_world_model_loss(apply_fn, config["train"]))
    batch = jax.tree.map(jnp.asarray, toy_batch())
    f = flatten_goals(batch)
    pred = apply_fn(variables, f["x_cond"][:, -1], jnp.ones(4), f["y"], f["x_cond"], f["rel_t"])
    expected = float(jnp.mean((pred - f["x"]) ** 2))
    for key in (0, 1):  # deterministic: the key does not matter
        loss, _ = loss_fn(variables["params"], variables["constants"], batch, jax.random.PRNGKey(key))
        np.testing.assert_allclose(float(loss), expected, rtol=1e-6)


def test_nonfinite_step_under_stop_leaves_the_state_untouched():
    state, step, _ = _standin_step(standin_config(**{"train.on_nonfinite": "stop"}))
    batch = jax.tree.map(jnp.asarray, toy_batch())
    batch["goals"] = batch["goals"].at[0, 0, 0, 0].set(jnp.nan)
    new, metrics = step(state, batch, jax.random.PRNGKey(0))
    assert int(metrics["finite"]) == 0
    for a, b in zip(jax.tree.leaves(new), jax.tree.leaves(state)):
        np.testing.assert_array_equal(a, b)


def test_overrides_parse_literals_and_reject_unknown_keys():
    config = load_config("tiny_cpu")
    out = apply_overrides(config, ["train.lr=2e-4", "mesh.fsdp=2", "train.objective=dino_reg", "train.time_shift=None"])
    assert out["train"]["lr"] == 2e-4 and out["mesh"]["fsdp"] == 2 and out["train"]["time_shift"] is None
    assert out["train"]["objective"] == "dino_reg" and config["train"]["lr"] == 1e-3  # input untouched
    with pytest.raises(KeyError, match="no key 'lrr' under train"):
        apply_overrides(config, ["train.lrr=1"])
    with pytest.raises(ValueError, match="section.key=value"):
        apply_overrides(config, ["train.lr"])


def test_overrides_are_cast_to_the_type_they_replace_and_ranges_checked_up_front():
    from rae_nwm_jax.errors import ConfigError
    from rae_nwm_jax.configs import check_train_config

    config = load_config("rae_nwm_b")
    out = apply_overrides(config, ["train.num_steps=12", "train.lr=1", "data.datasets=recon", "train.progress=false",
                                   "train.seed=3.0"])  # fmt: skip
    assert out["train"]["num_steps"] == 12 and out["train"]["lr"] == 1.0 and isinstance(out["train"]["lr"], float)
    assert out["data"]["datasets"] == ["recon"] and out["train"]["progress"] is False  # not the string 'recon'
    assert apply_overrides(config, ["data.datasets=('recon', 'scand')"])["data"]["datasets"] == ["recon", "scand"]
    assert out["train"]["seed"] == 3 and isinstance(out["train"]["seed"], int)
    for bad, needle in [("train.num_steps=abc", "train.num_steps takes an integer"),
                        ("train.lr=fast", "train.lr takes a number"),
                        ("train.progress=maybe", "train.progress takes True or False"),
                        ("train=3", "a section")]:  # fmt: skip
        with pytest.raises(ConfigError, match=needle):
            apply_overrides(config, [bad])
    for bad, needle in [("train.checkpoint_every=0", "train.checkpoint_every=0: must be >= 1"),
                        ("train.global_batch=0", "train.global_batch=0: must be >= 1"),
                        ("train.lr=-1e-4", "train.lr=-0.0001: must be a finite number > 0")]:  # fmt: skip
        with pytest.raises(ConfigError, match=needle):
            check_train_config(apply_overrides(config, [bad]))
    check_train_config(config)


def test_bfloat16_compute_keeps_float32_master_weights():
    """model.dtype=bfloat16 (bf16 activations): the step's matmuls run in bf16, while the params, Adam
    moments, EMA and the loss stay float32. Dtypes are static, so tracing the real step proves it
    without compiling; the bf16 forward's numbers are tested with the model (test_model.py)."""
    from rae_nwm_jax.model.world_model import CDiTDH, abstract_variables, config_from_dict

    config = apply_overrides(load_config("tiny_cpu"), ["model.depth=1", "model.dtype='bfloat16'"])
    cfg, tcfg = config_from_dict(config), config["train"]
    module, tx = CDiTDH(cfg), make_optimizer(config["train"])
    cond = lambda v, t, y, r: module.apply(v, t, y, r, method=CDiTDH.condition)  # noqa: E731
    step = make_train_step(make_world_model_loss(module.apply, tcfg, cond), tx, tcfg)
    state = jax.eval_shape(lambda v: create_train_state(v, tx), abstract_variables(cfg))
    f32 = jnp.float32
    b, g, c, l, d = 2, 2, cfg.context, cfg.tokens, cfg.in_dim
    batch = {"context": jax.ShapeDtypeStruct((b, c, l, d), f32), "goals": jax.ShapeDtypeStruct((b, g, l, d), f32),
             "actions": jax.ShapeDtypeStruct((b, g, 3), f32), "rel_t": jax.ShapeDtypeStruct((b, g), f32)}
    new, metrics = jax.eval_shape(step, state, batch, jax.random.key(0))
    floats = [x for x in jax.tree.leaves((new.params, new.ema_params, new.opt_state)) if jnp.issubdtype(x.dtype, jnp.floating)]
    assert floats and all(x.dtype == f32 for x in floats)
    assert metrics["loss"].dtype == f32 and metrics["grad_norm"].dtype == f32
    jaxpr = str(jax.make_jaxpr(step)(state, batch, jax.random.key(0)))
    assert "dot_general" in jaxpr and "bf16[" in jaxpr  # the activations are bf16


@pytest.mark.slow
def test_full_size_train_step_lowers_ahead_of_time():
    # CDiT-B/2 + DDT head with the reference recipe (configs/rae_nwm_b.py): lower one training step
    # on abstract shapes (no parameter memory), so shape bugs at the paper size show here.
    from rae_nwm_jax.configs import load_config
    from rae_nwm_jax.model.world_model import CDiTDH, abstract_variables, config_from_dict
    from rae_nwm_jax.train.optim import make_optimizer
    from rae_nwm_jax.train.state import create_train_state
    from rae_nwm_jax.train.step import make_train_step, make_world_model_loss

    config = load_config("rae_nwm_b")
    cfg, tcfg = config_from_dict(config), config["train"]
    module = CDiTDH(cfg)
    optimizer = make_optimizer(tcfg)
    cond = lambda v, t, y, r: module.apply(v, t, y, r, method=CDiTDH.condition)  # noqa: E731
    step = make_train_step(make_world_model_loss(module.apply, tcfg, cond), optimizer, tcfg)
    state = jax.eval_shape(lambda v: create_train_state(v, optimizer), abstract_variables(cfg))
    b, g, c, l, d = 1, config["data"]["goals_per_obs"], cfg.context, cfg.tokens, cfg.in_dim
    f32 = jnp.float32
    batch = {"context": jax.ShapeDtypeStruct((b, c, l, d), f32), "goals": jax.ShapeDtypeStruct((b, g, l, d), f32),
             "actions": jax.ShapeDtypeStruct((b, g, 3), f32), "rel_t": jax.ShapeDtypeStruct((b, g), f32)}
    lowered = jax.jit(step).lower(state, batch, jax.random.key(0))  # compiling adds nothing to the shape check
    out_state, metrics = jax.eval_shape(step, state, batch, jax.random.key(0))
    assert jax.tree.map(lambda a: (a.shape, a.dtype), out_state.params) == \
        jax.tree.map(lambda a: (a.shape, a.dtype), state.params)
    assert set(metrics) >= {"loss", "grad_norm", "lr", "finite"}
    # The whole network is in the program: forward + backward of 4 samples is ~3 x 4 x 177 GFLOPs
    # (docs/protocol.md#compute-cost); XLA's count must be at least the forward passes alone.
    cost = lowered.cost_analysis()
    cost = cost[0] if isinstance(cost, (list, tuple)) else cost
    assert cost["flops"] > b * g * 170e9
