"""The authors' protocol as defaults (docs/protocol.md, read from github.com/20robo/raenwm).

Each test names where its pinned value comes from. Other pins live beside the code they test:
SCAND's spacing (tests/test_nwm_format.py), goals without replacement (tests/test_pipeline.py),
the truncated logit-normal time sampling (tests/test_flow.py).
"""

import dataclasses

import numpy as np
import pytest

from rae_nwm_jax.configs import load_config
from rae_nwm_jax.data import nwm_format, pipeline, token_cache
from rae_nwm_jax.train.loop import resolve_epochs
from rae_nwm_jax.train.optim import learning_rate_schedule

from helpers import tiny_encode


def test_paper_recipe_trains_on_recon_sacson_scand_for_50_epochs():
    # Authors' config/raenwm.yaml: datasets recon, sacson, scand (no tartan_drive / go_stanford);
    # train.py decays the LR linearly over epochs (50) x len(loader).
    # Their datasets.py gives a trajectory shorter than context + horizon no samples (an empty range),
    # so the recipe runs on their splits as they are: skipped and counted here, not a stop.
    for name in ("rae_nwm_b", "paper_recipe"):
        cfg = load_config(name)
        assert cfg["data"]["datasets"] == ["recon", "sacson", "scand"]
        assert cfg["train"]["epochs"] == 50 and cfg["train"]["decay_steps"] is None
        assert cfg["data"]["policy"] == "skip"


def test_epochs_define_the_run_and_the_decay(tmp_path):
    # Two datasets of different sizes, balanced: an epoch is 2 x the smaller one's records; the run is
    # epochs x (epoch // global_batch) steps and the linear decay ends exactly there.
    root = tmp_path / "data"
    nwm_format.write_synthetic_dataset(root, "recon", 3, 12, image_hw=(12, 16), num_test=1)
    nwm_format.write_synthetic_dataset(root, "sacson", 4, 14, image_hw=(12, 16), num_test=1)
    token_cache.cache_tokens(root, tmp_path / "cache", tiny_encode, encoder_id={"tiny": 1}, image_size=8,
                             batch_size=8, progress=False)
    cfg = load_config("tiny_cpu")
    cfg["model"].update(in_dim=32, grid=2, context=2)
    cfg["data"] = {**load_config("rae_nwm_b")["data"], "datasets": ["recon", "sacson"], "root": str(root),
                   "token_cache": str(tmp_path / "cache"), "max_horizon": 4, "goals_per_obs": 2,
                   "image_size": 8}
    cfg["train"].update(epochs=3, global_batch=4, decay_steps=None)
    out = resolve_epochs(cfg)
    # records per trajectory: t in [C-1, T-H) -> 12-4-1 = 7 (recon, 2 train), 14-4-1 = 9 (sacson, 3 train)
    assert pipeline.epoch_length(resolve_source(out)) == 2 * min(2 * 7, 3 * 9)
    assert out["train"]["num_steps"] == 3 * (28 // 4) == out["train"]["decay_steps"]
    schedule = learning_rate_schedule(out["train"])
    assert float(schedule(0)) == pytest.approx(cfg["train"]["lr"])
    assert float(schedule(21)) == pytest.approx(cfg["train"]["end_lr"])
    assert float(schedule(10)) > float(schedule(11)) > cfg["train"]["end_lr"]  # still decaying before the end
    unchanged = {**cfg, "train": {**cfg["train"], "epochs": None}}
    assert resolve_epochs(unchanged)["train"]["num_steps"] == 20  # epochs None: train.num_steps
    with pytest.raises(ValueError, match="train.epochs needs data.source='nwm'"):
        resolve_epochs(load_config("tiny_cpu") | {"train": {**load_config("tiny_cpu")["train"], "epochs": 2}})


def resolve_source(cfg):
    from rae_nwm_jax.train.loop import _nwm_source

    return _nwm_source(cfg, "train")


def test_token_cache_stores_float32_by_default(tmp_path):
    # Authors: latents are float32 (the encoder's LayerNorm output, never down-cast on disk).
    nwm_format.write_synthetic_dataset(tmp_path / "data", "recon", 2, 5, image_hw=(12, 16), num_test=1)
    token_cache.cache_tokens(tmp_path / "data", tmp_path / "cache", tiny_encode, encoder_id={"tiny": 1},
                             image_size=8, batch_size=8, progress=False)
    cache = token_cache.TokenCache(tmp_path / "cache", out_dtype=None)
    assert cache.dtype == "float32" and cache.tokens("recon", "traj_0").dtype == np.float32
    from rae_nwm_jax.runners.data import CacheTokensJob

    assert CacheTokensJob.__dataclass_fields__["dtype"].default == "float32"


def test_prediction_defaults_are_the_authors_protocol():
    # Authors' config/eval_config.yaml (traj_stride 8, eval_len_traj_pred 64, context 4) and
    # run_eval.sh (--num_sec_eval 5 -> 1, 2, 4, 8, 16 s; --rollout_fps_values 4; euler, --num_steps 50,
    # i.e. the 50-point grid = 49 evaluations).
    from rae_nwm_jax.eval.open_loop import PredictionConfig

    cfg = PredictionConfig()
    assert (cfg.stride, cfg.window_frames, cfg.context, cfg.max_windows) == (8, 64, 4, None)
    assert cfg.horizons == (4, 8, 16, 32, 64) and cfg.rollout_lengths == (64,) and cfg.rollout_fps == (4,)
    assert cfg.sampler.method == "euler" and cfg.sampler.num_steps == 49


def test_rollout_frames_are_reported_at_the_authors_indices():
    # Authors' evaluate.py: 4 fps -> 0-based frames 0-3, 4::4 and the last (63) of 64; 1 fps -> every frame.
    from rae_nwm_jax.eval.open_loop import rollout_report_steps

    assert [s - 1 for s in rollout_report_steps(64, 4)] == [0, 1, 2, 3, *range(4, 64, 4), 63]
    assert rollout_report_steps(64, 1) == list(range(1, 17))  # 16 one-second steps


def test_the_same_windows_serve_every_horizon():
    # Authors' EvalDataset: curr_time in range(context - 1, T - 64, 8) for every horizon; trajectories
    # of 80, 76 and 67 frames give t = {3, 11}, {3, 11} and {} (67 < 4 + 64).
    import jax

    from rae_nwm_jax.eval import open_loop as ol
    from rae_nwm_jax.eval.trajectories import Trajectory
    from rae_nwm_jax.flow.samplers import SamplerConfig

    trajs = [Trajectory(f"t{n}", np.random.default_rng(n).normal(size=(n, 4, 8)).astype(np.float32),
                        np.zeros((n, 2)), np.zeros(n), 0.25) for n in (80, 76, 67)]
    assert ol.windows(trajs, 4, 64, stride=8) == [(0, 3), (0, 11), (1, 3), (1, 11)]
    copy = lambda variables, x_t, t, y, x_cond, rel_t: x_cond[:, -1]  # noqa: E731
    cfg = ol.PredictionConfig(horizons=(4, 64), rollout_lengths=(8,), batch_size=4,
                              sampler=SamplerConfig(method="dino_reg"))
    res = ol.evaluate_prediction(copy, {}, trajs, jax.random.key(0), cfg)
    assert res["windows"] == {"direct 4": 4, "direct 64": 4, "rollout_4fps": 4}
    assert res["direct"][4]["dino"]["n"] == res["direct"][64]["dino"]["n"] == 4
    with pytest.raises(ValueError, match="window_frames=8 is shorter"):
        ol.evaluate_prediction(copy, {}, trajs, jax.random.key(0), dataclasses.replace(cfg, window_frames=8))


def test_eval_cli_uses_stride_8_windows_with_64_future_frames(tmp_path, capsys):
    import json

    from rae_nwm_jax.cli import main
    from rae_nwm_jax.model.store import save_world_model
    from rae_nwm_jax.model.world_model import WorldModelConfig

    from helpers import random_variables

    root = tmp_path / "data"
    nwm_format.write_synthetic_dataset(root, "recon", 3, 84, image_hw=(12, 16), num_test=2)
    token_cache.cache_tokens(root, tmp_path / "cache", tiny_encode, encoder_id={"tiny": 1}, image_size=8,
                             batch_size=32, progress=False)
    wm = WorldModelConfig(in_dim=32, grid=2, hidden=32, depth=1, heads=2, head_hidden=32, head_depth=1,
                          head_heads=2, fourier_dim=8)
    save_world_model(tmp_path / "wm", wm, random_variables(wm))
    assert main(["eval", "--checkpoint", str(tmp_path / "wm"), "--data", str(root), "--dataset", "recon",
                 "--cache", str(tmp_path / "cache"), "--out", str(tmp_path / "out"), "--horizons", "4", "64",
                 "--rollouts", "8", "--sampler-steps", "1"]) == 0, capsys.readouterr().err
    res = json.loads((tmp_path / "out" / "open_loop.json").read_text())
    # 2 test trajectories of 84 frames: t in range(3, 84 - 64, 8) = 3, 11, 19 each.
    assert res["windows"] == {"direct 4": 6, "direct 64": 6, "rollout_4fps": 6}


def test_tokens_normalized_unlike_the_checkpoint_are_refused(tmp_path, capsys):
    # Authors: the model always sees RAE-normalized tokens (stat.pt is part of the encoder config).
    # A cache of raw tokens fed to a checkpoint trained on normalized ones is refused, naming both and
    # the flag that overrides it; a matching cache goes through.
    from rae_nwm_jax.cli import main
    from rae_nwm_jax.model.store import save_world_model, token_normalization
    from rae_nwm_jax.model.world_model import WorldModelConfig

    from helpers import random_variables

    root = tmp_path / "data"
    nwm_format.write_synthetic_dataset(root, "recon", 2, 12, image_hw=(12, 16), num_test=1)
    for name, stats in (("raw", None), ("normed", "0" * 64)):
        token_cache.cache_tokens(root, tmp_path / name, tiny_encode, encoder_id={"tiny": 1, "stats_sha256": stats},
                                 image_size=8, batch_size=16, progress=False)
    assert token_cache.TokenCache(tmp_path / "raw").normalized is False
    assert token_cache.TokenCache(tmp_path / "normed").normalized is True
    wm = WorldModelConfig(in_dim=32, grid=2, hidden=32, depth=1, heads=2, head_hidden=32, head_depth=1,
                          head_heads=2, fourier_dim=8)
    save_world_model(tmp_path / "wm", wm, random_variables(wm), tokens={"normalized": True})
    assert token_normalization(tmp_path / "wm") is True

    def run(cache, *extra):
        return main(["eval", "--checkpoint", str(tmp_path / "wm"), "--data", str(root), "--dataset", "recon",
                     "--cache", str(tmp_path / cache), "--out", str(tmp_path / f"out_{cache}"), "--horizons", "4",
                     "--rollouts", "4", "--window-frames", "4", "--sampler-steps", "1", *extra])

    assert run("raw") == 2
    err = capsys.readouterr().err
    assert "raw (un-normalized) tokens but the world model was trained on RAE-normalized" in err
    assert "--ignore-normalization" in err
    assert run("raw", "--ignore-normalization") == 0
    assert run("normed") == 0
