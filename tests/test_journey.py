"""One's own robot, first try: the README's own-robot recipe, line for line, from raw bags to a
deployed planner.

The commands are read from the README's block (after ``<!-- own-robot journey -->``) and run as they
stand in an empty folder holding what a user would have: two bags of one robot (ROS1 and ROS2 MCAP,
a 160x120 compressed camera at 10 Hz and odometry at 20 Hz, with a stop, an odometry dropout and a
corrupt frame: ``fixtures_data``), three RECON HDF5 files, and ``facebook/dinov2-with-registers-base`` in the Hugging Face
cache (a random 1-layer stand-in of its kind; nothing is downloaded). Only the training is shortened
(``train.num_steps``), which the test adds. Then the exported planner runs in a fresh interpreter
that can import nothing but the standard library and the packages ``planner.json`` says it needs
(and their own dependencies), on raw camera frames, and gives the live planner's answer.
"""

import importlib.metadata
import json
import os
import re
import shlex
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from rae_nwm_jax.cli import main

from fixtures_data import write_bag, write_recon
from fixtures_torch import make_hf_model
from helpers import cache_hub_repo

pytest.importorskip("rosbags")
pytestmark = pytest.mark.slow

ROOT = Path(__file__).resolve().parents[1]
# What the test adds to the README's lines: a shorter training and smaller sampling and CEM budgets.
SHORTENED = {"train": ["--set", "train.num_steps=4", "--set", "train.checkpoint_every=4", "--set", "train.progress=False"],
             "eval": ["--sampler-steps", "2"], "plan": ["--sampler-steps", "2", "--max-problems", "2"],
             "export": ["--sampler-steps", "2", "--samples", "8", "--elites", "2"]}
TOPICS = {"image": "/camera/image_raw/compressed", "odom": "/odom"}


def readme_journey() -> list[list[str]]:
    """The ``rae-nwm`` commands of the README's own-robot block, each as its argv."""
    text = (ROOT / "README.md").read_text()
    block = text.split("<!-- own-robot journey -->", 1)[1].split("```bash", 1)[1].split("```", 1)[0]
    lines = block.replace("\\\n", " ").splitlines()
    return [shlex.split(line, comments=True)[1:] for line in lines if line.strip().startswith("rae-nwm ")]


def requirement_closure(requires: list[str]) -> set[str]:
    """The distributions ``requires`` names and everything they require (extras excluded)."""
    seen, todo = set(), [re.split(r"[<>=!~ \[;]", r)[0].strip().lower() for r in requires]
    while todo:
        name = todo.pop().replace("_", "-")
        if name in seen:
            continue
        seen.add(name)
        for req in importlib.metadata.requires(name) or []:
            if "extra ==" not in req:
                todo.append(re.split(r"[<>=!~ \[;]", req)[0].strip().lower())
    return seen


def site_of_only(dists: set[str], folder: Path) -> Path:
    """``folder`` holding links to the installed modules (and metadata) of ``dists`` and nothing else:
    the site-packages of an interpreter that has only those packages."""
    import importlib.util

    folder.mkdir()
    for module, owners in importlib.metadata.packages_distributions().items():
        if not any(o.lower().replace("_", "-") in dists for o in owners):
            continue
        spec = importlib.util.find_spec(module)
        if spec is None or spec.origin in (None, "built-in", "frozen"):
            continue
        src = Path(spec.submodule_search_locations[0]) if spec.submodule_search_locations else Path(spec.origin)
        if not (folder / src.name).exists():
            (folder / src.name).symlink_to(src)
    for name in dists:
        meta = Path(importlib.metadata.distribution(name)._path)  # its .dist-info: jax reads versions from it
        if not (folder / meta.name).exists():
            (folder / meta.name).symlink_to(meta)
    return folder


def test_own_robot_from_raw_bags_to_an_exported_planner_as_the_readme_writes_it(tmp_path, monkeypatch, capsys):
    commands = readme_journey()
    assert [c[0] for c in commands] == ["prepare", "prepare", "split", "split", "stats", "convert", "cache-tokens",
                                        "train", "eval", "fit-prior", "plan", "export"]
    (tmp_path / "bags").mkdir()
    write_bag(tmp_path / "bags" / "drive1.bag", ros2=False, topics=TOPICS, scale=5)
    write_bag(tmp_path / "bags" / "drive2", ros2=True, topics=TOPICS, compressed=True, scale=5)
    (tmp_path / "recon_raw").mkdir()
    for i in range(3):  # three RECON recordings of 24 frames
        write_recon(tmp_path / "recon_raw" / f"jackal_{i}_0_r00.hdf5", 24, seed=i)
    make_hf_model(tmp_path / "hf", True, layers=1, image_size=56)  # 4x4 positions at 56 px, as the recipe runs it
    cache_hub_repo(tmp_path / "hub", "facebook/dinov2-with-registers-base", {"": tmp_path / "hf"})
    monkeypatch.setenv("HF_HUB_CACHE", str(tmp_path / "hub"))
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    monkeypatch.chdir(tmp_path)
    printed = {}
    for argv in commands:
        rc = main([*argv, *SHORTENED.get(argv[0], [])])
        out = capsys.readouterr()
        assert rc == 0, (argv, out.err[-3000:])
        printed[argv[0]] = printed.get(argv[0], "") + out.out

    summary = json.loads((tmp_path / "data" / "mybot" / "prepare_summary.json").read_text())
    names = sorted(p.name for p in (tmp_path / "data" / "mybot").iterdir() if (p / "traj_data.pkl").is_file())
    assert len(names) >= 4 and {n.rsplit("_", 1)[0] for n in names} >= {"bags_drive1", "bags_drive2"}, names
    assert "mean step" in printed["prepare"] or "spacing" in printed["prepare"]
    assert len([p for p in (tmp_path / "data" / "recon").iterdir() if (p / "traj_data.pkl").is_file()]) == 3
    for dataset in ("mybot", "recon"):  # no recording on both sides
        split = {s: set((tmp_path / "data" / "data_splits" / dataset / s / "traj_names.txt").read_text().split())
                 for s in ("train", "test")}
        assert split["train"] and split["test"]
        assert not {n.rsplit("_", 1)[0] for n in split["train"]} & {n.rsplit("_", 1)[0] for n in split["test"]}
    from rae_nwm_jax.data.token_cache import TokenCache
    from rae_nwm_jax.train.checkpoint import trained_config

    assert TokenCache(tmp_path / "cache").normalized is True and TokenCache(tmp_path / "cache").token_shape == (16, 32)
    trained = trained_config(tmp_path / "runs" / "mybot")
    assert (trained["model"]["in_dim"], trained["model"]["grid"], trained["data"]["image_size"]) == (32, 4, 56)
    assert "mybot" in printed["train"] and "recon" in printed["train"] and "trajectories" in printed["train"]
    assert json.loads((tmp_path / "eval_mybot" / "open_loop.json").read_text())["windows"]
    prior = json.loads((tmp_path / "mybot_prior.json").read_text())
    assert len(prior["mu"]) == 3 and prior["mu"][0][0] > 0  # fitted per control point, driving forward
    plan = json.loads((tmp_path / "plan_mybot" / "plan_metrics.json").read_text())
    cem = plan["metrics"]["CEM + world model"]
    assert cem["ate_m"] == pytest.approx(cem["ate"] * 0.25) and plan["prior"]["mu"] == prior["mu"]

    # The exported planner in a fresh interpreter with only what planner.json says it needs, on raw
    # 160x120 camera frames, against the live planner on the same frames and keys.
    meta = json.loads((tmp_path / "planner" / "planner.json").read_text())
    dists = requirement_closure(meta["requires"])
    assert {"jax", "numpy", "flatbuffers"} <= dists and not {"flax", "rae-nwm-jax", "pillow", "orbax-checkpoint"} & dists
    site = site_of_only(dists, tmp_path / "site")
    rng = np.random.default_rng(0)
    ctx = rng.integers(0, 256, (2, meta["context"], 120, 160, 3), dtype=np.uint8)
    goal = rng.integers(0, 256, (2, 120, 160, 3), dtype=np.uint8)
    np.savez(tmp_path / "frames.npz", ctx=ctx, goal=goal)
    script = f"""
import sys
sys.path.insert(0, {str(site)!r})
sys.path.insert(0, {str(tmp_path / 'planner')!r})
import numpy as np
from load_planner import load_planner, step_key
z = np.load({str(tmp_path / 'frames.npz')!r})
keys = np.stack([step_key(3, 0), step_key(3, 1)])
np.savez({str(tmp_path / 'exported.npz')!r}, keys, *load_planner({str(tmp_path / 'planner')!r})(z["ctx"], z["goal"], keys))
for name in ("flax", "rae_nwm_jax", "PIL", "orbax"):  # what the live planner needs is not here
    try:
        __import__(name)
        raise SystemExit(name + " is importable")
    except ImportError:
        pass
"""
    # -I -S: no site-packages, no PYTHONPATH, no user site: the standard library and `site` only.
    env = {**os.environ, "XLA_FLAGS": os.environ["TESTS_ONE_DEVICE_XLA_FLAGS"]}
    res = subprocess.run([sys.executable, "-I", "-S", "-c", script], capture_output=True, text=True, env=env,
                         timeout=600)
    assert res.returncode == 0, res.stderr[-3000:] + res.stdout[-500:]
    got = np.load(tmp_path / "exported.npz")
    from rae_nwm_jax.runners.serve import ExportPlannerJob, build_planner
    from rae_nwm_jax.options import from_args
    from rae_nwm_jax.cli import build_parser

    export = [*next(c for c in commands if c[0] == "export"), *SHORTENED["export"]]
    job = from_args(ExportPlannerJob, build_parser(export).parse_args(export))
    live = build_planner(job).plan_images(ctx, goal, got["arr_0"])
    # One fused exported program against the live encoder and planner programs: float32 rounding.
    np.testing.assert_allclose(got["arr_1"], live.actions, rtol=0, atol=1e-5)
    np.testing.assert_allclose(got["arr_3"], live.score, rtol=0, atol=1e-5)
