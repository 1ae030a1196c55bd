"""Model presets (CDiT-S/B/L/XL-2 with the DDT head) and ``rae-nwm plan-memory``'s per-chip figures."""

import jax
import pytest

from rae_nwm_jax.cli import main
from rae_nwm_jax.configs import load_config
from rae_nwm_jax.model.world_model import config_from_dict, count_parameters, unused_reference_parameters
from rae_nwm_jax.train import sharding as shd
from rae_nwm_jax.train.memory import parse_mesh, plan_memory, state_bytes_per_chip
from rae_nwm_jax.train.optim import make_optimizer
from rae_nwm_jax.train.state import create_train_state
from fixtures_train import standin_config, standin_model

# NWM's CDiT sizes (hidden, depth, heads); every preset keeps the paper's DDT head (2048 wide, 2 deep, 16 heads).
NWM_SIZES = {"cdit_s2": (384, 12, 6), "cdit_b2": (768, 12, 12), "cdit_l2": (1024, 24, 16), "cdit_xl2": (1152, 28, 16)}


def test_presets_have_nwm_sizes_and_the_b_preset_is_the_paper_model(capsys):
    for name, (hidden, depth, heads) in NWM_SIZES.items():
        m = load_config(name)["model"]
        assert (m["hidden"], m["depth"], m["heads"]) == (hidden, depth, heads), name
        assert (m["head_hidden"], m["head_depth"], m["head_heads"], m["use_ddt_head"]) == (2048, 2, 16, True), name
    assert load_config("cdit_b2") == load_config("rae_nwm_b")
    cfg = config_from_dict(load_config("cdit_b2"))
    ours = sum(count_parameters(cfg).values())  # jax.eval_shape: nothing allocated
    # The paper model's counts, ours and the reference's: docs/protocol.md#parameter-counts
    assert ours == 362_070_868 and ours + unused_reference_parameters(cfg) == 365_220_692
    assert main(["params", "--config", "cdit_b2"]) == 0
    assert "365.22M" in capsys.readouterr().out


def test_parse_mesh():
    assert parse_mesh("data=8") == {"data": 8, "fsdp": 1}
    assert parse_mesh("data=2,fsdp=4") == {"data": 2, "fsdp": 4}
    with pytest.raises(ValueError, match="axis=size pairs"):
        parse_mesh("model=8")


@pytest.fixture(scope="module")
def standin_plans():
    config = standin_config()
    return config, {m: plan_memory(config, parse_mesh(m), 2, model=standin_model(config), devices=jax.devices())
                    for m in ("data=8", "fsdp=8")}


def test_state_bytes_are_the_shards_one_chip_holds(standin_plans):
    """The plan's state bytes equal the bytes of the shards device 0 really holds once the state is
    placed on the mesh; FSDP holds less per chip than data parallelism; XLA's compiled step takes the
    whole state as arguments and aliases (donates) it."""
    config, plans = standin_plans
    init_fn = standin_model(config)[0]
    tx = make_optimizer(config["train"])
    state = create_train_state(init_fn(jax.random.PRNGKey(0)), tx)
    for mesh_text, plan in plans.items():
        mesh_cfg = {**config["mesh"], **parse_mesh(mesh_text)}
        sh = shd.train_state_shardings(jax.eval_shape(lambda: state), shd.make_mesh(mesh_cfg), mesh_cfg, tx)
        placed = shd.shard_state(state, sh)
        held = {part: sum(x.addressable_shards[0].data.nbytes for x in jax.tree.leaves(tree))
                for part, tree in [("params", placed.params), ("AdamW moments", placed.opt_state),
                                   ("EMA", placed.ema_params), ("constants + step", (placed.constants, placed.step))]}
        assert plan.state == held == state_bytes_per_chip(jax.eval_shape(lambda: state), sh)
        assert plan.xla["argument"] > plan.state_total and plan.xla["alias"] >= plan.state_total - 4  # step: int32
        assert plan.xla["temp"] > 0 and plan.peak > plan.state_total
    assert plans["fsdp=8"].state["params"] < plans["data=8"].state["params"]
    assert plans["fsdp=8"].state_total < plans["data=8"].state_total


def test_plan_memory_command_on_the_tiny_config(capsys):
    """tiny_cpu's state per chip: under data=8 every chip holds each float32 parameter in params, EMA
    and Adam's two moments; under fsdp=8 the params, moments and EMA shrink."""
    from rae_nwm_jax.model.world_model import abstract_variables
    from rae_nwm_jax.runners.memory import PlanMemoryJob, run_plan_memory

    n = sum(x.size for x in jax.tree.leaves(abstract_variables(config_from_dict(load_config("tiny_cpu")))["params"]))
    data, fsdp = (run_plan_memory(PlanMemoryJob(config="tiny_cpu", mesh=m, state_only=True)).results["state"]
                  for m in ("data=8", "fsdp=8"))
    assert data["params"] == data["EMA"] == 4 * n
    assert 0 < data["AdamW moments"] - 2 * 4 * n <= 16  # + the int32 step counters
    for part in ("params", "AdamW moments", "EMA"):
        assert fsdp[part] < data[part] / 2
    assert main(["plan-memory", "--config", "tiny_cpu", "--mesh", "data=2,fsdp=4", "--state-only"]) == 0
    out = capsys.readouterr().out
    assert "tiny_cpu: mesh data=2,fsdp=4" in out and "state total (exact)" in out
