"""Model presets (CDiT-S/B/L/XL-2 with the DDT head) and ``rae-nwm plan-memory``'s per-chip figures."""

import jax
import pytest

from rae_nwm_jax.cli import main
from rae_nwm_jax.configs import available_configs, load_config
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


# ------------------------------------------------------------------ small_cpu on one's own data

OWN = ["--set", "data.root={data}", "--set", "data.token_cache={cache}", "--set", "data.datasets=('mybot',)",
       "--set", "data.spacings={{'mybot': 0.31}}"]  # the README's own-robot recipe, as typed


@pytest.fixture(scope="module")
def own_cache(tmp_path_factory):
    """A dataset of one's own ('mybot': 5 train trajectories of 24 frames, one of 10 and one absent
    from the cache, both in the train split) and its token cache from a random 1-layer 8 px DINOv2
    with 2 px patches: tokens 4 x 4 x 32."""
    from transformers import Dinov2WithRegistersConfig

    from rae_nwm_jax.cli import main
    from rae_nwm_jax.data import nwm_format as nf
    from rae_nwm_jax.encoders import dinov2
    from rae_nwm_jax.encoders.encoder import save_converted

    root = tmp_path_factory.mktemp("own")
    hf = Dinov2WithRegistersConfig(hidden_size=32, num_hidden_layers=1, num_attention_heads=2, intermediate_size=64,
                                   patch_size=2, image_size=8, num_register_tokens=0)  # fmt: skip
    save_converted(root / "enc", hf.to_json_string(), dinov2.init_params(dinov2.DinoV2Config.from_hf(hf),
                                                                         jax.random.key(0)))
    names = nf.write_synthetic_dataset(root / "data", "mybot", 6, 24, image_hw=(12, 16), num_test=1)
    nf.write_synthetic_dataset(root / "short", "mybot", 1, 10, image_hw=(12, 16), num_test=0)
    (root / "short" / "mybot" / "traj_0").rename(root / "data" / "mybot" / "short_0")
    assert main(["cache-tokens", "--data", str(root / "data"), "--encoder", str(root / "enc"), "--out",
                 str(root / "cache"), "--image-size", "8", "--unnormalized", "--batch", "8"]) == 0
    nf.write_synthetic_dataset(root / "late", "mybot", 1, 24, image_hw=(12, 16), num_test=0)
    (root / "late" / "mybot" / "traj_0").rename(root / "data" / "mybot" / "late_0")  # after caching
    nf.write_splits(root / "data" / nf.SPLITS_DIR, "mybot", {"train": names[:5] + ["short_0", "late_0"],
                                                             "test": names[5:]})
    return root


def test_small_cpu_trains_on_ones_own_token_cache_with_its_shape_and_says_what_it_uses(own_cache, tmp_path, capsys):
    """`rae-nwm train --config small_cpu` with only the README's four --set lines: the model's token
    width and grid and the frame size come from the cache (4 x 4 tokens of 32 at 8 px) into the
    checkpoint's config, and the run first prints what it trains on (trajectories used / skipped and
    why, samples per dataset)."""
    from rae_nwm_jax.cli import main
    from rae_nwm_jax.train.checkpoint import trained_config

    own = [a.format(data=own_cache / "data", cache=own_cache / "cache") for a in OWN]
    fast = ["--set", "train.num_steps=2", "--set", "train.checkpoint_every=2", "--set", "train.progress=False",
            "--set", "train.tensorboard=False"]  # fmt: skip
    assert main(["train", "--config", "small_cpu", "--workdir", str(tmp_path / "w"), *own, *fast]) == 0
    out = capsys.readouterr().out
    # 24 frames - (1 context + 16 horizon) + 1 = 8 samples per used trajectory.
    assert "training (train split) data, 1 dataset (a trajectory of T >= 17 frames" in out
    assert "  mybot: 5 trajectories used, 2 skipped (1 missing_tokens, 1 too_short); 40 samples (observations); " \
           "spacing 0.31 m" in out
    saved = trained_config(tmp_path / "w")
    assert (saved["model"]["in_dim"], saved["model"]["grid"], saved["data"]["image_size"]) == (32, 4, 8)
    assert saved["model"]["hidden"] == load_config("demo")["model"]["hidden"]  # the demo's model size


@pytest.mark.parametrize("sets, named, before_workdir", [
    (["--set", "data.root={data}"], ["--set data.token_cache=CACHE", "--set \"data.datasets=('mybot',)\""], True),
    ([*OWN, "--set", "model.in_dim=64"], ["model.in_dim=64", "tokens of 32 channels", "[16, 32]"], True),
    ([*OWN, "--set", "model.grid=2"], ["model.grid=2", "a 4 x 4 token grid"], True),
    # The frame size is the pipeline's check, when the data is opened.
    ([*OWN, "--set", "data.image_size=16"], ["data.image_size is 16", "cache-tokens --image-size 8",
                                             "--set data.image_size=8"], False),
])
def test_small_cpu_without_its_data_or_against_the_cache_is_refused_naming_both(own_cache, tmp_path, capsys, sets,
                                                                                named, before_workdir):
    from rae_nwm_jax.cli import main

    sets = [a.format(data=own_cache / "data", cache=own_cache / "cache") for a in sets]
    assert main(["train", "--config", "small_cpu", "--workdir", str(tmp_path / "w"), *sets]) == 2
    err = capsys.readouterr().err
    assert all(n in err for n in named) and "Traceback" not in err, err
    assert (tmp_path / "w").exists() != before_workdir


def test_a_cache_whose_tokens_are_not_a_square_grid_is_refused_naming_its_shape(own_cache, tmp_path):
    import json
    import shutil

    from rae_nwm_jax.errors import InputError
    from rae_nwm_jax.train.loop import resolve_token_cache

    shutil.copytree(own_cache / "cache", tmp_path / "cache")
    index = json.loads((tmp_path / "cache" / "index.json").read_text())
    (tmp_path / "cache" / "index.json").write_text(json.dumps({**index, "token_shape": [8, 32]}))
    config = load_config("small_cpu")
    config["data"].update(root="data", token_cache=str(tmp_path / "cache"), datasets=("mybot",))
    with pytest.raises(InputError, match=r"holds 8 tokens of 32 channels per frame, not a square grid"):
        resolve_token_cache(config)
    config["model"]["in_dim"] = None
    with pytest.raises(InputError, match="model.in_dim and model.grid None means \"from the token cache\""):
        resolve_token_cache({**config, "data": {**config["data"], "source": "synthetic"}})


@pytest.mark.parametrize("name", [n for n in available_configs() if load_config(n).get("data", {}).get("source") == "nwm"])
def test_every_preset_of_nwm_data_reads_a_dataset_of_ones_own_given_its_spacing(own_cache, name):
    """Each preset's data section takes the own-robot --set lines (model and frame size from the cache,
    short goals, so the 10-frame trajectory is long enough too) and opens 'mybot' with its data.spacings
    entry: one epoch counts the samples of the 6 cached trajectories."""
    from rae_nwm_jax.configs import apply_overrides
    from rae_nwm_jax.train.loop import resolve_epochs, resolve_token_cache

    own = [a.format(data=own_cache / "data", cache=own_cache / "cache") for a in OWN[1::2]]
    config = apply_overrides(load_config(name), [*own, "model.in_dim=None", "model.grid=None", "data.image_size=None",
                                                 "data.max_horizon=4", "data.policy=skip", "train.epochs=1"])
    config = resolve_epochs(resolve_token_cache(config))
    context, batch = config["model"]["context"], config["train"]["global_batch"]
    assert config["train"]["num_steps"] == (5 * (24 - 4 - context + 1) + (10 - 4 - context + 1)) // batch
