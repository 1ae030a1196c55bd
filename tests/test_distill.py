"""Few-step distillation: the reflow objective, and `rae-nwm distill` through the training loop to a
student that loads, records its sampler and plans through the public API."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from rae_nwm_jax.flow import path, reflow
from rae_nwm_jax.flow.samplers import SamplerConfig, time_grid

from helpers import random_variables


def test_reflow_regresses_the_straight_path_to_the_teachers_answer():
    """Teacher velocity c (constant): its Euler solve from eps ends at x0 = eps + (t_end - 1) c, so a
    student answering v = 0 pays mean((eps - x0)^2) = (1 - t_end)^2 mean(c^2), whatever eps and t; a
    student answering eps - x0 exactly (it sees x_t and t: eps - x0 = (1 - t_end) c) pays 0."""
    n, c_len, l, d = 3, 2, 4, 5
    x_cond = jax.random.normal(jax.random.key(0), (n, c_len, l, d))
    y, rel_t = jnp.zeros((n, 3)), jnp.full((n,), 1 / 128)
    c = jax.random.normal(jax.random.key(1), (1, l, d))
    teacher = SamplerConfig("euler", 3)
    t_end = float(time_grid(3, path.shift_factor(l, d))[-1])

    def net(variables, x_t, t, y, x_cond, rel_t):
        return jnp.broadcast_to(variables["v"], x_t.shape)

    for key in (0, 1):
        loss = reflow.reflow_loss(net, {"v": jnp.zeros((1, l, d))}, {"v": c}, jax.random.key(key), x_cond, y, rel_t,
                                  teacher_sampler=teacher, student_steps=2)  # fmt: skip
        assert float(loss) == pytest.approx((1 - t_end) ** 2 * float(jnp.mean(c**2)), rel=1e-5)
    exact = reflow.reflow_loss(net, {"v": (1 - t_end) * c}, {"v": c}, jax.random.key(0), x_cond, y, rel_t,
                               teacher_sampler=teacher, student_steps=2)  # fmt: skip
    assert float(exact) < 1e-10


@pytest.mark.slow  # compiles the tiny model's reflow step (teacher solve + student step)
def test_distill_trains_a_student_that_loads_records_its_sampler_and_plans(tmp_path, capsys):
    from rae_nwm_jax.api import load_world_model
    from rae_nwm_jax.cli import main
    from rae_nwm_jax.configs import load_config
    from rae_nwm_jax.model.store import save_world_model
    from rae_nwm_jax.model.world_model import config_from_dict
    from rae_nwm_jax.planning.cem import CEMConfig, WorldModelRollout, cem_plan
    from rae_nwm_jax.planning.trajectory_samplers import get_prior

    from rae_nwm_jax.configs import apply_overrides

    wm_cfg = config_from_dict(apply_overrides(load_config("tiny_cpu"), ["model.depth=1"]), "tiny_cpu")
    teacher = random_variables(wm_cfg, scale=0.1)
    save_world_model(tmp_path / "teacher", wm_cfg, teacher)
    student = tmp_path / "student"
    base = ["distill", "--teacher", str(tmp_path / "teacher"), "--workdir", str(student), "--student-steps", "2",
            "--teacher-steps", "1", "--set", "train.progress=False", "--set", "train.tensorboard=False",
            "--set", "train.checkpoint_every=3", "--set", "model.depth=1"]  # fmt: skip
    assert main(base + ["--train-steps", "3"]) == 2  # a world-model folder carries no training config
    assert "--config" in capsys.readouterr().err
    assert main(base + ["--train-steps", "3", "--config", "tiny_cpu"]) == 0  # resuming is the training loop's (test_resume)
    wm = load_world_model(student)
    assert wm.sampler == SamplerConfig("euler", 2) and "step 3" in wm.source
    # What eval / plan / navigate / serve use without --steps: the student's 2 (the teacher: 49).
    assert wm.sampler_for() == SamplerConfig("euler", 2) and wm.sampler_for(steps=8).num_steps == 8
    assert wm.sampler_for("dpm2m", 8, 3.0) == SamplerConfig("dpm2m", 8, 3.0)  # --sampler-shift
    assert load_world_model(tmp_path / "teacher").sampler_for() == SamplerConfig("euler", 49)
    assert "teacher" not in wm.variables["constants"]
    moved = [not np.allclose(a, b) for a, b in zip(jax.tree.leaves(wm.variables["params"]),
                                                   jax.tree.leaves(teacher["params"]))]  # fmt: skip
    assert any(moved)  # the student trained away from the teacher it started as
    cem = CEMConfig(num_samples=4, num_elites=2, horizon=2, trajectory="line")
    ctx = jax.random.normal(jax.random.key(0), (2, wm_cfg.context, wm_cfg.tokens, wm_cfg.in_dim))
    res = cem_plan(wm.variables, ctx, ctx[:, -1], *get_prior("default").arrays(1), jax.random.key(1),
                   rollout_fn=WorldModelRollout(wm.apply_fn, wm.sampler), cfg=cem)
    assert res.actions.shape == (2, 2, 3) and np.isfinite(np.asarray(res.score)).all()


def test_the_reflow_objective_takes_its_teacher_from_the_caller():
    """The training loop never loads a model itself: a reflow config without the teacher's weights is
    refused naming the commands that load them, a teacher of another architecture is refused, and
    distillation_teacher (what rae-nwm train / distill pass in) reads nothing for other objectives."""
    from rae_nwm_jax.configs import apply_overrides, load_config
    from rae_nwm_jax.errors import ConfigError
    from rae_nwm_jax.model.world_model import config_from_dict
    from rae_nwm_jax.runners.train import distillation_teacher
    from rae_nwm_jax.train.loop import build_world_model

    config = apply_overrides(load_config("tiny_cpu"), ["model.depth=1"])
    assert distillation_teacher(config) is None
    config["train"].update(objective="reflow", distill={"teacher": "nowhere", "teacher_sampler": "euler",
                                                        "teacher_steps": 1, "student_steps": 1})
    with pytest.raises(ConfigError, match="rae-nwm distill"):
        build_world_model(config)
    cfg = config_from_dict(config)
    teacher = random_variables(cfg, scale=0.1)
    init_fn = build_world_model(config, (cfg, teacher))[0]
    variables = init_fn(jax.random.key(0))
    assert variables["params"] is teacher["params"] and variables["constants"]["teacher"] is teacher["params"]
    other = config_from_dict(apply_overrides(config, ["model.depth=2"]))
    with pytest.raises(ConfigError, match="the student has the teacher's architecture"):
        build_world_model(config, (other, teacher))
