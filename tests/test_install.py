"""A normal (wheel, not editable) install works from any folder: the built-in configs ship inside the
package, and the console script runs `params` and a few steps of `train` (the demo through the
same install is in test_demo.py)."""

import json
import subprocess

import pytest

pytestmark = pytest.mark.xdist_group("wheel")


def test_wheel_install_runs_params_and_train_from_an_empty_folder(installed, tmp_path):
    out = installed(["params", "--config", "rae_nwm_b"])
    assert out.returncode == 0, out.stderr
    assert "total" in out.stdout and "362.07M" in out.stdout  # REFERENCE.md: CDiT-B/2 + DDT head
    probe = subprocess.run([str(installed.venv / "bin" / "python"), "-c",
                            "import rae_nwm_jax.configs as c; print(c.CONFIG_DIR)"],
                           capture_output=True, text=True, cwd=tmp_path)  # fmt: skip
    assert str(installed.venv / "lib") in probe.stdout, probe  # the installed copy, not this checkout
    workdir = tmp_path / "run"
    out = installed(["train", "--config", "tiny_cpu", "--workdir", str(workdir), "--set", "train.num_steps=2",
                     "--set", "train.checkpoint_every=2", "--set", "train.progress=False",
                     "--set", "train.tensorboard=False"])  # fmt: skip
    assert out.returncode == 0, out.stderr[-3000:]
    assert "done at step 2" in out.stdout
    steps = [json.loads(line)["step"] for line in (workdir / "metrics.jsonl").read_text().splitlines()]
    assert steps == [1, 2] and (workdir / "checkpoints" / "2").is_dir()
    bad = installed(["params", "--config", "no_such_preset"])
    assert bad.returncode == 2 and "rae_nwm_b" in bad.stderr and "Traceback" not in bad.stderr
