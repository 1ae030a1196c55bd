"""Two processes on loopback (gloo CPU collectives) train like one process, and their checkpoint loads in one."""

import json
import os
import socket
import subprocess
import sys

import jax
import numpy as np
import pytest

from rae_nwm_jax.train import sharding as shd
from rae_nwm_jax.train.checkpoint import CheckpointError, Checkpointer
from rae_nwm_jax.train.distributed import maybe_initialize_distributed
from rae_nwm_jax.train.loop import synthetic_iterator, train
from rae_nwm_jax.train.optim import make_optimizer
from rae_nwm_jax.train.state import create_train_state
from fixtures_train import standin_config, standin_model

TESTS = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(TESTS)
STEPS = 4
WORKER = """
import json, sys
import jax
jax.config.update("jax_num_cpu_devices", 2)
from rae_nwm_jax.train.distributed import maybe_initialize_distributed
info = maybe_initialize_distributed()
from rae_nwm_jax.train.loop import train
from fixtures_train import standin_config, standin_model
config = standin_config(**{{"train.num_steps": {steps}, "mesh.data": 2, "mesh.fsdp": 2}})
out = train(config, sys.argv[1], model=standin_model(config))
with open(f"{{sys.argv[1]}}/process_{{jax.process_index()}}.json", "w") as f:
    json.dump({{"info": info, "losses": out["losses"], "devices": jax.device_count(),
               "local_devices": jax.local_device_count()}}, f)
"""


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.mark.parametrize("env,match", [
    ({"RAE_NWM_COORDINATOR": "localhost"}, "must be host:port"),
    ({"RAE_NWM_COORDINATOR": "127.0.0.1:1234", "RAE_NWM_NUM_PROCESSES": "2"}, "RAE_NWM_PROCESS_ID is not"),
    ({"RAE_NWM_COORDINATOR": "127.0.0.1:1234", "RAE_NWM_NUM_PROCESSES": "2", "RAE_NWM_PROCESS_ID": "2"},
     r"must be in \[0, RAE_NWM_NUM_PROCESSES=2\)"),
    ({"RAE_NWM_COORDINATOR": "127.0.0.1:1234", "RAE_NWM_NUM_PROCESSES": "two", "RAE_NWM_PROCESS_ID": "0"},
     "must be an integer"),
])
def test_bad_distributed_environment_is_explained(monkeypatch, env, match):
    for k, v in env.items():
        monkeypatch.setenv(k, v)
    with pytest.raises(ValueError, match=match):
        maybe_initialize_distributed()


def test_single_process_without_cluster_environment(monkeypatch):
    for k in ("RAE_NWM_COORDINATOR", "SLURM_JOB_ID", "TPU_WORKER_HOSTNAMES", "RAE_NWM_AUTO_DISTRIBUTED"):
        monkeypatch.delenv(k, raising=False)
    assert maybe_initialize_distributed() == {"mode": "single-process", "process_index": 0, "process_count": 1}


@pytest.mark.slow  # three JAX processes
def test_two_processes_agree_with_one(tmp_path):
    """Global batch 8 split 4 + 4 over two hosts x 2 CPU devices (data=2, fsdp=2) vs one device:
    losses within 1e-5 relative (reduction order differs); the 2-process checkpoint restores on 1 device."""
    script = tmp_path / "worker.py"
    script.write_text(WORKER.format(steps=STEPS))
    env = {k: v for k, v in os.environ.items() if not k.startswith(("XLA_", "JAX_"))}
    env.update(JAX_PLATFORMS="cpu", PYTHONPATH=os.pathsep.join([ROOT, TESTS]), RAE_NWM_NUM_PROCESSES="2",
               RAE_NWM_COORDINATOR=f"127.0.0.1:{_free_port()}")
    workdir = tmp_path / "run"
    workdir.mkdir()
    procs = [subprocess.Popen([sys.executable, str(script), str(workdir)], env={**env, "RAE_NWM_PROCESS_ID": str(i)},
                              stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True) for i in range(2)]
    try:
        outs = [p.communicate(timeout=400)[0] for p in procs]
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
    for p, out in zip(procs, outs):
        assert p.returncode == 0, out[-3000:]
    results = [json.loads((workdir / f"process_{i}.json").read_text()) for i in range(2)]
    assert [r["info"]["mode"] for r in results] == ["explicit", "explicit"]
    assert all(r["devices"] == 4 and r["local_devices"] == 2 for r in results)
    np.testing.assert_array_equal(results[0]["losses"], results[1]["losses"])

    config = standin_config(**{"train.num_steps": STEPS})
    single = train(config, str(tmp_path / "single"), model=standin_model(config), devices=jax.devices()[:1])
    np.testing.assert_allclose(results[0]["losses"], single["losses"], rtol=1e-5)

    # The checkpoint written by two hosts (one JSON data state per process) restores in one process.
    mesh = shd.make_mesh(config["mesh"], jax.devices()[:1])
    init_fn, _, _ = standin_model(config)
    tx = make_optimizer(config["train"])
    abstract = jax.eval_shape(lambda k: create_train_state(init_fn(k), tx), jax.random.PRNGKey(0))
    target = shd.with_shardings(abstract, shd.train_state_shardings(abstract, mesh, config["mesh"], tx))
    ckpt_dir = workdir / "checkpoints"
    assert sorted(f for f in os.listdir(ckpt_dir / str(STEPS) / "data") if f.endswith(".json")) == \
        ["process_0-of-2.json", "process_1-of-2.json"]
    with Checkpointer(str(ckpt_dir)) as ckpt:
        with pytest.raises(CheckpointError, match="different number of processes"):
            ckpt.restore(target, synthetic_iterator(config, 0, 1))
        state = ckpt.restore(target)[1]  # the model state alone
        assert ckpt.all_steps()[-1] == STEPS  # nothing was set aside as corrupt
    for a, b in zip(jax.tree.leaves(state.params), jax.tree.leaves(single["state"].params)):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-5, atol=1e-7)
