"""A normal (wheel, not editable) install works from any folder: the built-in configs ship inside the
package, and the console script runs `params` and a few steps of `train` (the demo through the
same install is in test_demo.py)."""

import json
import math
import os
import subprocess

import pytest

pytestmark = pytest.mark.xdist_group("wheel")


def test_wheel_install_runs_params_and_train_from_an_empty_folder(installed, tmp_path):
    out = installed(["params", "--config", "rae_nwm_b"])
    assert out.returncode == 0, out.stderr
    assert "total" in out.stdout and "362.07M" in out.stdout  # CDiT-B/2 + DDT head: docs/protocol.md#parameter-counts
    probe = subprocess.run([str(installed.venv / "bin" / "python"), "-c",
                            "import rae_nwm_jax.configs as c; print(c.CONFIG_DIR)"],
                           capture_output=True, text=True, cwd=tmp_path)  # fmt: skip
    assert str(installed.venv / "lib") in probe.stdout, probe  # the installed copy, not this checkout
    # A few steps of the real tiny CDiT-DH through the console script (this also is the CLI training
    # test): JSONL metrics with the gate statistics, TensorBoard events, a final checkpoint. (Resuming
    # is tested in-process in test_resume.py, user errors of `train` / `params` in test_cli.py.)
    workdir = tmp_path / "run"
    argv = ["train", "--config", "tiny_cpu", "--workdir", str(workdir), "--set", "train.num_steps=2",
            "--set", "train.progress=False", "--set", "model.depth=1"]
    out = installed(argv)
    assert out.returncode == 0, out.stderr[-3000:]
    assert f"{workdir}: done at step 2" in out.stdout
    records = [json.loads(line) for line in (workdir / "metrics.jsonl").read_text().splitlines()]
    assert [r["step"] for r in records] == [1, 2]
    for key in ("loss", "grad_norm", "lr", "observations_per_s", "gate/mean", "gate/p_dyn_median"):
        assert math.isfinite(records[0][key]), key
    assert 0.0 < records[0]["gate/mean"] < 1.0  # a sigmoid gate
    assert records[0]["lr"] == pytest.approx(1e-3)
    assert os.listdir(workdir / "tensorboard") and (workdir / "checkpoints" / "2").is_dir()
