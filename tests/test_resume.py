"""Kill and resume: the loss sequence continues exactly as an uninterrupted run; NaN stops cleanly."""

import json
import os
import signal

import grain
import jax
import numpy as np
import pytest

from rae_nwm_jax.train.loop import _synthetic_sample, train
from fixtures_train import standin_config, standin_model

STEPS = 8


def _run(workdir, hooks=(), data_fn=None, **overrides):
    config = standin_config(**{"train.num_steps": STEPS, "train.checkpoint_every": 2, **overrides})
    return train(config, str(workdir), model=standin_model(config), devices=jax.devices()[:1], hooks=hooks,
                 data_fn=data_fn)


@pytest.fixture(scope="module")
def uninterrupted(tmp_path_factory):
    workdir = tmp_path_factory.mktemp("full")
    out = _run(workdir, **{"train.eval_every": 4})  # evaluation reads the EMA, never changes the state
    out["records"] = [json.loads(line) for line in open(workdir / "metrics.jsonl")]
    return out


def test_periodic_eval_logs_the_ema_loss(uninterrupted):
    evals = [r for r in uninterrupted["records"] if "eval/loss_ema" in r]
    assert [r["step"] for r in evals] == [4, 8] and all(np.isfinite(r["eval/loss_ema"]) for r in evals)
    assert evals[0]["eval/loss_ema"] != evals[1]["eval/loss_ema"]


def _steps(workdir):
    return sorted(int(d) for d in os.listdir(workdir / "checkpoints") if d.isdigit())


def _assert_same_state(a, b):
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b), strict=True):
        np.testing.assert_allclose(np.asarray(x), np.asarray(y), rtol=1e-6, atol=0)


def test_sigterm_saves_and_resume_continues_the_sequence(tmp_path, uninterrupted):
    """SIGTERM after step 3 -> checkpoint 3, clean return; the resumed run's losses 4..8 and final
    params / Adam state / EMA equal the uninterrupted run's (same program, same data order and keys;
    1e-6 relative leaves room only for non-bitwise CPU reductions)."""

    def preempt(step, metrics):
        if step == 3:
            os.kill(os.getpid(), signal.SIGTERM)

    first = _run(tmp_path, hooks=[preempt])
    assert first["status"] == "preempted" and first["step"] == 3
    assert 3 in _steps(tmp_path)
    assert signal.getsignal(signal.SIGTERM) is signal.SIG_DFL or callable(signal.getsignal(signal.SIGTERM))
    second = _run(tmp_path)
    assert second["status"] == "done" and len(second["losses"]) == STEPS - 3
    np.testing.assert_allclose(first["losses"] + second["losses"], uninterrupted["losses"], rtol=1e-6)
    _assert_same_state(second["state"], uninterrupted["state"])


def _records(workdir, name="metrics.jsonl"):
    return [json.loads(line)["step"] for line in open(workdir / name)]


def test_crash_resumes_from_the_last_periodic_checkpoint(tmp_path, uninterrupted, capsys):
    """A kill after step 5's metrics were written but before its checkpoint (the last one is 4): the
    resume says where it starts, replays 5..8 exactly, and metrics.jsonl then holds each step once
    (the orphaned record of step 5 moves to metrics.dropped.jsonl)."""

    def crash(step, metrics):
        if step == 6:
            raise RuntimeError("simulated node failure")

    with pytest.raises(RuntimeError, match="simulated node failure"):
        _run(tmp_path, hooks=[crash])
    assert _steps(tmp_path)[-1] == 4 and _records(tmp_path) == [1, 2, 3, 4, 5]
    capsys.readouterr()
    resumed = _run(tmp_path)
    assert f"resumed from {tmp_path / 'checkpoints'}/4" in capsys.readouterr().out
    np.testing.assert_allclose(resumed["losses"], uninterrupted["losses"][4:], rtol=1e-6)
    _assert_same_state(resumed["state"], uninterrupted["state"])
    assert _records(tmp_path) == list(range(1, STEPS + 1))
    assert _records(tmp_path, "metrics.dropped.jsonl") == [5]


def test_model_mismatch_on_resume_touches_nothing(tmp_path, capsys):
    """Resuming with another model width is refused with what differs and what to do, before any
    checkpoint is read or renamed; the right config then resumes from the newest step."""
    from rae_nwm_jax.train.checkpoint import CheckpointError

    _run(tmp_path, **{"train.num_steps": 4})
    before = sorted(os.listdir(tmp_path / "checkpoints"))
    config = standin_config(**{"train.num_steps": 6, "train.checkpoint_every": 2, "model.hidden": 64})
    with pytest.raises(CheckpointError, match=r"model\.hidden: saved 32, requested 64.*new --workdir"):
        train(config, str(tmp_path), model=standin_model(config), devices=jax.devices()[:1])
    assert sorted(os.listdir(tmp_path / "checkpoints")) == before and not any("corrupt" in d for d in before)
    out = _run(tmp_path, **{"train.num_steps": 6})
    assert out["step"] == 6 and len(out["losses"]) == 2


def test_new_run_in_a_workdir_with_history_says_so(tmp_path, capsys):
    import shutil

    _run(tmp_path, **{"train.num_steps": 2})
    shutil.rmtree(tmp_path / "checkpoints")
    capsys.readouterr()
    out = _run(tmp_path, **{"train.num_steps": 2})
    assert "no checkpoint: starting a new run at step 0" in capsys.readouterr().out and out["step"] == 2
    assert _records(tmp_path) == [1, 2] and _records(tmp_path, "metrics.dropped.jsonl") == [1, 2]


def _data_with_nan_batch(bad_batch):
    def data_fn(config, split):
        m, b, g = config["model"], config["train"]["global_batch"], config["data"]["goals_per_obs"]

        def make(i):
            s = _synthetic_sample(0, int(i), m["grid"], m["in_dim"], m["context"], g)
            if int(i) // b == bad_batch:
                s["goals"][:] = np.nan
            return s

        return iter(grain.MapDataset.range(1 << 20).map(make).batch(b).to_iter_dataset())

    return data_fn


@pytest.mark.parametrize("log_every", [1, 4])
def test_nonfinite_loss_stops_with_the_last_good_checkpoint_intact(tmp_path, log_every):
    # log_every=4: the metrics of steps 5-6 reach the host at the checkpoint step 6, before its save
    out = _run(tmp_path, data_fn=_data_with_nan_batch(5), **{"train.log_every": log_every,  # the 6th batch is NaN
                                                             "train.on_nonfinite": "stop"})
    assert out["status"] == "nonfinite" and out["step"] == 5 and len(out["losses"]) == 5
    assert _steps(tmp_path) == [2, 4]  # nothing saved at or after the bad step
    assert all(np.isfinite(np.asarray(x)).all() for x in jax.tree.leaves(out["state"].params))


def test_nonfinite_step_is_skipped_by_default_and_training_goes_on(tmp_path):
    """The authors' behaviour (train.on_nonfinite='skip', the default): the NaN 6th batch is skipped,
    training runs to the end with every checkpoint saved and readable (the step counter advanced),
    the skip is counted in the metrics, and the params stay finite."""
    out = _run(tmp_path, data_fn=_data_with_nan_batch(5))
    assert out["status"] == "done" and out["step"] == STEPS and out["skipped"] == [6]
    assert len(out["losses"]) == STEPS and np.isnan(out["losses"][5]) and np.isfinite(out["losses"][6:]).all()
    assert _steps(tmp_path)[-1] == STEPS and all(np.isfinite(np.asarray(x)).all() for x in jax.tree.leaves(out["state"].params))
    assert _run(tmp_path, data_fn=_data_with_nan_batch(5))["step"] == STEPS  # the last checkpoint restores
    records = [json.loads(line) for line in open(tmp_path / "metrics.jsonl")]
    assert [r.get("nonfinite_skipped") for r in records if r["step"] >= 6][0] == 1


def test_metrics_reach_the_host_only_when_needed(tmp_path, monkeypatch):
    """No per-step host sync: with log_every=4 and no hooks, 8 steps transfer metrics twice (steps 4
    and 8, four steps each), and the log still has both records."""
    from rae_nwm_jax.train import loop

    calls = []
    real = loop._host_metrics
    monkeypatch.setattr(loop, "_host_metrics", lambda pending: calls.append([s for s, _ in pending]) or real(pending))
    out = _run(tmp_path, **{"train.log_every": 4, "train.checkpoint_every": 1000})
    assert calls == [[1, 2, 3, 4], [5, 6, 7, 8]] and len(out["losses"]) == STEPS
    assert _records(tmp_path) == [4, 8]


def test_a_second_training_in_the_same_workdir_is_refused_naming_the_first(tmp_path):
    """Two trainings in one workdir would write every metric step twice and delete each other's
    checkpoints: while one holds the workdir, a second is refused before it writes anything, with
    the holder's pid; once the holder is gone (even by kill -9) the workdir trains normally."""
    import subprocess
    import sys

    from rae_nwm_jax.locks import FolderLockedError

    holder = subprocess.Popen([sys.executable, "-c", "import sys; from rae_nwm_jax.locks import folder_lock\n"
                               f"with folder_lock({str(tmp_path)!r}, 'training'):\n"
                               "    print('held', flush=True); sys.stdin.read()"],
                              stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)  # fmt: skip
    try:
        assert holder.stdout.readline().strip() == "held"
        with pytest.raises(FolderLockedError, match=rf"another training holds .*pid {holder.pid} on "):
            _run(tmp_path, **{"train.num_steps": 2})
        assert sorted(os.listdir(tmp_path)) == [".rae-nwm.lock"]  # no metrics, no checkpoints
    finally:
        holder.kill()
        holder.wait()
    out = _run(tmp_path, **{"train.num_steps": 2})
    assert out["step"] == 2 and _records(tmp_path) == [1, 2]
