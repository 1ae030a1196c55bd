"""Outputs are checked before any work, results are on disk as they are produced, and a full disk
is one clear line: an unwritable or full output folder is refused at once (exit 2, nothing computed);
a plan or eval stopped late keeps its finished pieces and a rerun resumes them to the same numbers;
a disk that fills during training stops it with the checkpoints intact and a rerun resumes."""

import json
import os
import subprocess
import sys

import numpy as np
import pytest

from rae_nwm_jax.cli import main

from helpers import mounted_tmpfs

# One bad output per command that writes one: the output check runs before the inputs are read, so
# the other arguments need not exist.
COMMANDS = {
    "plan": lambda o: ["plan", "--checkpoint", "wm", "--cache", "c", "--data", "d", "--dataset", "recon", "--out", o],
    "eval": lambda o: ["eval", "--checkpoint", "wm", "--data", "d", "--dataset", "recon", "--cache", "c", "--out", o],
    "train": lambda o: ["train", "--config", "tiny_cpu", "--workdir", o],
    "cache-tokens": lambda o: ["cache-tokens", "--data", "d", "--encoder", "e", "--out", o],
    "export raenwm": lambda o: ["export", "raenwm", "ckpt", f"{os.path.dirname(o)}/wm.pt"],
    "encode": lambda o: ["encode", "e", "a.png", "--out", f"{os.path.dirname(o)}/t.npy"],
    "split": lambda o: ["split", "d", "--dataset", "recon", "--split-root", o],
    "prepare recon": lambda o: ["prepare", "recon", "raw", o],
    "convert raenwm": lambda o: ["convert", "raenwm", "x.pth.tar", o],
    "navigate": lambda o: ["navigate", "--checkpoint", "wm", "--encoder", "e", "--out", o],
}


@pytest.fixture(scope="module")
def readonly(tmp_path_factory):
    with mounted_tmpfs(tmp_path_factory.mktemp("ro"), readonly=True) as ro:
        yield ro


@pytest.mark.parametrize("command", sorted(COMMANDS))
def test_an_unwritable_output_is_refused_before_any_work(command, readonly, tmp_path, capsys, monkeypatch):
    """An output on a read-only mount (`plan ... --out /ro/p`) is refused at once by every command
    (exit 2, naming the path), never after minutes of work lost in a traceback."""
    monkeypatch.chdir(tmp_path)
    out = str(readonly / "out")
    assert main(COMMANDS[command](out)) == 2
    err = capsys.readouterr().err
    assert "not writable" in err and "read-only" in err.lower() and str(readonly) in err, err


def test_an_output_folder_on_a_full_disk_is_refused_before_any_work(tmp_path, capsys):
    """A disk with less room than a job needs (64 MiB for a report; a training run's checkpoint) is
    refused up front, naming what is free and what is needed."""
    with mounted_tmpfs(tmp_path / "small", size="2m") as small:
        assert main(COMMANDS["plan"](str(small / "p"))) == 2
        err = capsys.readouterr().err
        assert "free and this job needs at least 64 MiB" in err, err
        assert not (small / "p").exists()  # nothing made for a refused job


def test_a_training_whose_disk_fills_stops_in_one_line_and_resumes(tmp_path):
    """The disk has room for the up-front check (1.2 checkpoints) and fills at a later checkpoint:
    one line (was ~1,200: orbax's writer threads, coroutines and tasks each reporting the same
    error), exit 2, the earlier checkpoints intact; with room again, the same command resumes from
    the last of them and every metric step is written once."""
    env = {**os.environ, "XLA_FLAGS": os.environ["TESTS_ONE_DEVICE_XLA_FLAGS"]}
    cmd = [sys.executable, "-m", "rae_nwm_jax.cli", "train", "--config", "tiny_cpu", "--set", "train.num_steps=8",
           "--set", "train.checkpoint_every=2", "--set", "train.keep_checkpoints=3", "--set", "train.progress=False",
           "--set", "train.tensorboard=False"]  # fmt: skip
    with mounted_tmpfs(tmp_path / "disk", size="3200k") as disk:  # a checkpoint of tiny_cpu: 1.4 MiB
        work = disk / "w"
        res = subprocess.run([*cmd, "--workdir", str(work)], capture_output=True, text=True, env=env, timeout=600)
        assert res.returncode == 2, res.stderr[-3000:]
        # The error is the last line and no traceback or late report comes with it. At most one
        # other line may precede it: orbax's own advice when a save waited long for the one before
        # ("consider checkpointing less frequently", seen on a loaded machine).
        lines = res.stderr.strip().splitlines()
        assert len(lines) <= 2 and "Traceback" not in res.stderr and "Exception ignored" not in res.stderr, \
            res.stderr[:3000]
        assert "rae-nwm train: error: the disk holding" in lines[-1] and "is full" in lines[-1], res.stderr[:3000]
        kept = sorted(int(p.name) for p in (work / "checkpoints").iterdir() if p.name.isdigit())
        assert kept and kept[-1] < 8, kept
        assert f"the checkpoints of steps {kept} are intact and a rerun resumes from step {kept[-1]}" in lines[-1]
        subprocess.run(["mount", "-o", "remount,size=64m", str(disk)], check=True)
        res = subprocess.run([*cmd, "--workdir", str(work)], capture_output=True, text=True, env=env, timeout=600)
        assert res.returncode == 0, res.stderr[-3000:]
        assert f"resumed from {work}/checkpoints/{kept[-1]}" in res.stdout
        steps = [json.loads(line)["step"] for line in (work / "metrics.jsonl").read_text().splitlines()]
        assert steps == sorted(set(steps)) and steps[-1] == 8  # every step once


@pytest.fixture(scope="module")
def tiny_plan_inputs(tmp_path_factory):
    """The tiny_cpu world model (random weights) and a token cache of a synthetic recon dataset."""
    import jax

    from rae_nwm_jax.configs import load_config
    from rae_nwm_jax.data import nwm_format, token_cache
    from rae_nwm_jax.model.store import save_world_model
    from rae_nwm_jax.model.world_model import abstract_variables, config_from_dict

    root = tmp_path_factory.mktemp("journal")
    wm = config_from_dict(load_config("tiny_cpu"), "tiny_cpu")
    rng = np.random.default_rng(0)
    save_world_model(root / "wm", wm, jax.tree.map(lambda s: 0.1 * rng.normal(size=s.shape).astype(np.float32),
                                                    abstract_variables(wm)))
    nwm_format.write_synthetic_dataset(root / "data", "recon", 2, 12, image_hw=(12, 16), num_test=1)

    def encode(images):
        b = images.shape[0]
        p = images.reshape(b, 4, 2, 4, 2, 3).transpose(0, 1, 3, 2, 4, 5).reshape(b, 16, 12)
        return np.concatenate([p, p, p], -1)[..., :32]

    token_cache.cache_tokens(root / "data", root / "cache", encode, encoder_id={"name": "patches"}, image_size=8,
                             batch_size=6, progress=False)
    return root


def _plan_job(root, out):
    from rae_nwm_jax.planning.cem import CEMConfig
    from rae_nwm_jax.runners.evaluate import PlanJob

    return PlanJob(checkpoint=str(root / "wm"), cache=str(root / "cache"), data=str(root / "data"), dataset="recon",
                   out=str(out), cem=CEMConfig(num_samples=4, num_elites=2, horizon=2, trajectory="line"),
                   sampler_steps=1, every=2, batch=1, max_problems=3)


def test_a_plan_stopped_late_keeps_its_finished_batches_and_a_rerun_resumes_them(tiny_plan_inputs, tmp_path,
                                                                                monkeypatch):
    """A plan that fails at its third batch (a full disk, a kill, a bug) keeps the two batches it
    finished on disk; the same job run again plans only the rest, and its report equals that of a run
    never stopped (each batch has its own key)."""
    from rae_nwm_jax.planning import cem
    from rae_nwm_jax.runners.evaluate import run_plan

    whole = run_plan(_plan_job(tiny_plan_inputs, tmp_path / "whole"))
    assert not (tmp_path / "whole" / "plan_metrics.partial.jsonl").exists()  # the report replaced the journal
    real, calls = cem.plan_sharded, []

    def failing_at_the_third(*a, **k):
        calls.append(1)
        if len(calls) == 3:
            raise RuntimeError("stopped")
        return real(*a, **k)

    monkeypatch.setattr(cem, "plan_sharded", failing_at_the_third)
    with pytest.raises(RuntimeError, match="stopped"):
        run_plan(_plan_job(tiny_plan_inputs, tmp_path / "p"))
    journal = (tmp_path / "p" / "plan_metrics.partial.jsonl").read_text().splitlines()
    assert [json.loads(line)["unit"] for line in journal[1:]] == ["batch 0", "batch 1"]
    calls.clear()
    resumed = run_plan(_plan_job(tiny_plan_inputs, tmp_path / "p"))
    assert len(calls) == 1  # only the third batch was planned again
    assert json.dumps(resumed.results, sort_keys=True) == json.dumps(whole.results, sort_keys=True)


def test_an_eval_stopped_late_keeps_its_finished_horizons_and_a_rerun_resumes_them(tiny_plan_inputs, tmp_path,
                                                                                  monkeypatch):
    """`eval` keeps each finished horizon and rollout on disk as it goes: stopped in the rollout, a
    rerun computes only the rollout, and its report equals an uninterrupted run's."""
    from rae_nwm_jax.eval import open_loop
    from rae_nwm_jax.runners.evaluate import EvalJob, run_eval

    job = lambda out: EvalJob(checkpoint=str(tiny_plan_inputs / "wm"), data=str(tiny_plan_inputs / "data"),  # noqa: E731
                              dataset="recon", cache=str(tiny_plan_inputs / "cache"), out=str(out), sampler_steps=1,
                              prediction=open_loop.PredictionConfig(horizons=(1, 2), rollout_lengths=(2,),
                                                                    window_frames=2, stride=2, batch_size=2))
    whole = run_eval(job(tmp_path / "whole"))
    real, calls = open_loop._evaluate_rollout, []

    def failing(*a, **k):
        calls.append(1)
        raise RuntimeError("stopped")

    monkeypatch.setattr(open_loop, "_evaluate_rollout", failing)
    with pytest.raises(RuntimeError, match="stopped"):
        run_eval(job(tmp_path / "e"))
    units = [json.loads(line)["unit"] for line in (tmp_path / "e" / "open_loop.partial.jsonl").read_text().splitlines()[1:]]
    assert units == ["direct 1", "direct 2"]
    monkeypatch.setattr(open_loop, "_evaluate_rollout", lambda *a, **k: (calls.append(2), real(*a, **k))[1])
    calls.clear()
    monkeypatch.setattr(open_loop, "predict", None)  # the direct horizons must come from the journal
    resumed = run_eval(job(tmp_path / "e"))
    assert calls == [2]
    assert json.dumps(resumed.results) == json.dumps(whole.results)  # same keys in the same order, same values
