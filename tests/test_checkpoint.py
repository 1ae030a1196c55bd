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
from test_train_step import standin_config, standin_model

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
    # The failed read's late "Event loop is closed" reports (hundreds of tracebacks on stderr after a
    # real corrupt step) are dropped; any other unraisable exception still reaches the previous hook.
    import sys
    import types

    hook, seen = sys.unraisablehook, []
    assert type(hook).__name__ == "_QuietClosedLoops"
    previous, hook.previous = hook.previous, seen.append
    try:
        hook(types.SimpleNamespace(exc_value=RuntimeError("Event loop is closed")))
        hook(types.SimpleNamespace(exc_value=ValueError("something else")))
    finally:
        hook.previous = previous
    assert [type(u.exc_value) for u in seen] == [ValueError]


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
