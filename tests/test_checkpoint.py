"""Orbax checkpoints: cross-mesh restore (8 <-> 1 devices), data iterator state, keep-last-N, corruption."""

import logging
import os

import jax
import numpy as np
import pytest

from rae_nwm_jax.train import sharding as shd
from rae_nwm_jax.train.checkpoint import CheckpointError, Checkpointer
from rae_nwm_jax.train.loop import synthetic_iterator
from rae_nwm_jax.train.optim import make_optimizer
from rae_nwm_jax.train.state import create_train_state
from fixtures_train import standin_config, standin_model

MESHES = {"eight": ({"data": 4, "fsdp": 2}, None), "one": ({"data": 1, "fsdp": 1}, 1)}


def _setup(which):
    mesh_cfg, ndev = MESHES[which]
    config = standin_config(**{f"mesh.{k}": v for k, v in mesh_cfg.items()})
    mesh = shd.make_mesh(config["mesh"], jax.devices()[:ndev] if ndev else None)
    init_fn, _, _ = standin_model(config)
    tx = make_optimizer(config["train"])

    def init(key):
        return create_train_state(init_fn(key), tx)

    abstract = jax.eval_shape(init, jax.random.PRNGKey(0))
    shardings = shd.train_state_shardings(abstract, mesh, config["mesh"], tx)
    return config, init, shd.with_shardings(abstract, shardings), shardings


def _trained_like_state(which, step):
    """A state with distinct values everywhere (params, moments, EMA, step) on mesh ``which``."""
    config, init, target, shardings = _setup(which)
    state = jax.jit(init, out_shardings=shardings)(jax.random.PRNGKey(0))
    leaves, treedef = jax.tree.flatten(state)
    bumped = [x + (i + 1) * 0.25 if np.issubdtype(x.dtype, np.floating) else x + step for i, x in enumerate(leaves)]
    return config, jax.device_put(jax.tree.unflatten(treedef, bumped), shardings), target


def _assert_same(a, b):
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b), strict=True):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


@pytest.mark.parametrize("src,dst", [("eight", "one"), ("one", "eight")])
def test_restore_onto_a_different_mesh(tmp_path, src, dst):
    config, state, _ = _trained_like_state(src, step=7)
    it = synthetic_iterator(config, 0, 1)
    for _ in range(3):
        next(it)
    ckpt = Checkpointer(str(tmp_path), keep=2)
    ckpt.save(7, state, it, config)
    ckpt.close()
    expected_next = next(it)

    _, _, target, shardings = _setup(dst)
    fresh = synthetic_iterator(config, 0, 1)
    with Checkpointer(str(tmp_path)) as ckpt:
        step, restored = ckpt.restore(target, fresh)
    assert step == 7 and int(restored.step) == 7
    _assert_same(restored, state)
    for leaf, sh in zip(jax.tree.leaves(restored), jax.tree.leaves(shardings)):
        assert leaf.sharding == sh  # placed as the target mesh asks, not as saved
    got_next = next(fresh)  # the iterator resumes where it was saved
    for k in expected_next:
        np.testing.assert_array_equal(got_next[k], expected_next[k])


def test_keeps_the_last_n_and_saves_the_config(tmp_path):
    config, state, _ = _trained_like_state("one", step=1)
    ckpt = Checkpointer(str(tmp_path), keep=2)
    it = synthetic_iterator(config, 0, 1)
    for s in range(1, 5):
        ckpt.save(s, state.replace(step=state.step * 0 + s), it, config)
    ckpt.close()
    assert ckpt.all_steps() == [3, 4]
    assert os.path.exists(tmp_path / "4" / "config") and os.path.exists(tmp_path / "4" / "data" / "process_0-of-1.json")


def _corrupt(step_dir):
    """Truncate every array data file of the state item (what a bad copy or a full disk leaves)."""
    n = 0
    for root, _, files in os.walk(os.path.join(step_dir, "state")):
        if os.path.basename(root) == "d":
            for f in files:
                with open(os.path.join(root, f), "r+b") as fh:
                    fh.truncate(3)
                n += 1
    assert n > 0


def test_corrupted_latest_is_reported_and_the_previous_one_used(tmp_path, caplog):
    config, state, target = _trained_like_state("one", step=1)
    ckpt = Checkpointer(str(tmp_path), keep=5)
    it = synthetic_iterator(config, 0, 1)
    ckpt.save(1, state.replace(step=state.step * 0 + 1), it, config)
    ckpt.save(2, state.replace(step=state.step * 0 + 2), it, config)
    ckpt.close()
    _corrupt(str(tmp_path / "2"))
    # An interrupted save: orbax's temporary directory, never committed; must be ignored.
    os.makedirs(tmp_path / "3.orbax-checkpoint-tmp-1234" / "state")

    with caplog.at_level(logging.WARNING):
        with Checkpointer(str(tmp_path)) as ckpt:
            step, restored = ckpt.restore(target, synthetic_iterator(config, 0, 1))
    assert step == 1 and int(restored.step) == 1
    assert any("checkpoint" in r.message and str(tmp_path / "2") in r.message and "unreadable" in r.message
               for r in caplog.records)
    assert os.path.isdir(tmp_path / "2.corrupt") and not os.path.exists(tmp_path / "2")  # kept, set aside
    _assert_same(restored.params, state.params)
    # The failed read's late "Event loop is closed" reports are dropped; any other unraisable
    # exception still reaches the previous hook.
    import sys
    import types

    hook, seen = sys.unraisablehook, []
    assert type(hook).__name__ == "_QuietFailedOps"
    previous, hook.previous = hook.previous, seen.append
    try:
        hook(types.SimpleNamespace(exc_value=RuntimeError("Event loop is closed"), object=None))
        hook(types.SimpleNamespace(exc_value=ValueError("something else"), object=None))
    finally:
        hook.previous = previous
    assert [type(u.exc_value) for u in seen] == [ValueError]


def _world_model_workdir(root, steps, depth=8):
    """A training workdir of the tiny world model (``depth`` blocks: a few hundred arrays, as a real
    model has) with checkpoints at ``steps``, written the way the training loop lays them out."""
    import json

    import orbax.checkpoint as ocp

    from helpers import random_variables
    from rae_nwm_jax.configs import load_config
    from rae_nwm_jax.model.world_model import config_from_dict

    config = load_config("tiny_cpu")
    config["model"].update(depth=depth, hidden=64)
    variables = random_variables(config_from_dict(config))
    for step in steps:
        d = root / "checkpoints" / str(step)
        with ocp.StandardCheckpointer() as ckptr:
            params = variables["params"]
            state = {"params": params, "ema_params": params, "constants": variables["constants"],
                     "opt_state": {"mu": params, "nu": params}, "step": np.int32(step)}
            ckptr.save(d / "state", jax.device_put(state))  # device arrays, as the loop saves them
        (d / "config").mkdir()
        (d / "config" / "metadata").write_text(json.dumps(config))
    return root


def test_an_unreadable_step_gives_one_warning_not_thousands_of_orbax_tracebacks(tmp_path):
    """Loading a run past a step with one truncated array file (what eval, plan and serve do): one
    warning naming the step it skipped, not the 10,000-40,000 lines of "Exception ignored in:
    <coroutine object _read_array_index_and_device_put>" that the read's other coroutines report.
    In a subprocess, as a user runs it: pytest's own unraisable-exception hook would hide them."""
    import subprocess
    import sys

    work = _world_model_workdir(tmp_path / "run", [1, 2])
    files = sorted((work / "checkpoints" / "2" / "state").rglob("d/*"), key=lambda p: -p.stat().st_size)
    with open(files[0], "r+b") as fh:
        fh.truncate(100)
    script = ("import gc; from rae_nwm_jax.train.checkpoint import load_trained_world_model; "
              f"print(load_trained_world_model({str(work)!r})[2].name); gc.collect()")
    env = {**os.environ, "XLA_FLAGS": os.environ["TESTS_ONE_DEVICE_XLA_FLAGS"]}
    res = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, env=env, timeout=300)
    assert res.returncode == 0 and res.stdout.split() == ["1"], res.stderr[-3000:]
    assert "checkpoints/2 is unreadable" in res.stderr and "using checkpoint" in res.stderr
    assert "Exception ignored" not in res.stderr and "never retrieved" not in res.stderr, res.stderr[:2000]
    assert len(res.stderr.splitlines()) < 20, res.stderr[:2000]


def test_a_damaged_converted_folder_is_an_input_error_naming_it(tmp_path):
    """A converted world-model folder whose variables/ checkpoint is truncated: an error that names
    the folder and says to re-create it, not an orbax traceback."""
    from helpers import random_variables
    from rae_nwm_jax.configs import load_config
    from rae_nwm_jax.errors import InvalidInputError
    from rae_nwm_jax.model.store import read_world_model_folder, save_world_model
    from rae_nwm_jax.model.world_model import config_from_dict

    cfg = config_from_dict(load_config("tiny_cpu"))
    save_world_model(tmp_path / "wm", cfg, random_variables(cfg))
    for f in (tmp_path / "wm" / "variables").rglob("d/*"):
        with open(f, "r+b") as fh:
            fh.truncate(3)
    with pytest.raises(InvalidInputError, match=r"world-model folder .*wm: its variables/ checkpoint is unreadable"):
        read_world_model_folder(tmp_path / "wm")


def test_no_readable_checkpoint_is_an_error_not_a_fresh_start(tmp_path):
    config, state, target = _trained_like_state("one", step=1)
    ckpt = Checkpointer(str(tmp_path))
    ckpt.save(1, state.replace(step=state.step * 0 + 1), synthetic_iterator(config, 0, 1), config)
    ckpt.close()
    _corrupt(str(tmp_path / "1"))
    with Checkpointer(str(tmp_path)) as ckpt, pytest.raises(CheckpointError, match="no readable checkpoint"):
        ckpt.restore(target, synthetic_iterator(config, 0, 1))
    with Checkpointer(str(tmp_path / "empty")) as ckpt:
        assert ckpt.restore(target, synthetic_iterator(config, 0, 1)) is None
