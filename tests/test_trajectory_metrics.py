"""ATE / RPE / final errors against hand-computed examples; the planning evaluation and `rae-nwm plan`."""

import json

import numpy as np
import pytest

from rae_nwm_jax.eval.plots import markdown_table
from rae_nwm_jax.eval.trajectory_metrics import (ate, final_position_error, final_yaw_error, rpe,
                                                 summarize, trajectory_metrics)

GT = np.array([[1.0, 0.0], [2.0, 0.0], [3.0, 0.0]])
# Errors per pose: (0, 0), (0, 1), (0, 2) -> squared norms 0, 1, 4.
PRED = np.array([[1.0, 0.0], [2.0, 1.0], [3.0, 2.0]])


def test_ate_by_hand():
    np.testing.assert_allclose(ate(PRED, GT), np.sqrt(5 / 3), rtol=1e-6)
    # A constant offset is not aligned away.
    np.testing.assert_allclose(ate(GT + [3.0, 4.0], GT), 5.0, rtol=1e-6)


def test_rpe_by_hand():
    # Deltas pred: (1, 1), (1, 1); gt: (1, 0), (1, 0) -> errors of norm 1 and 1.
    np.testing.assert_allclose(rpe(PRED, GT), 1.0, rtol=1e-6)
    # A constant offset has zero RPE but nonzero ATE.
    np.testing.assert_allclose(rpe(GT + [3.0, 4.0], GT), 0.0, atol=1e-6)
    # Uneven: pred deltas (1, 0), (1, 3) vs gt (1, 0), (1, 0) -> sqrt((0 + 9) / 2).
    pred = np.array([[1.0, 0.0], [2.0, 0.0], [3.0, 3.0]])
    np.testing.assert_allclose(rpe(pred, GT), np.sqrt(4.5), rtol=1e-6)


def test_final_errors_and_wrap():
    np.testing.assert_allclose(final_position_error(PRED, GT), 2.0, rtol=1e-6)
    np.testing.assert_allclose(final_yaw_error(np.pi - 0.1, -np.pi + 0.1), 0.2, atol=1e-5)
    np.testing.assert_allclose(final_yaw_error(0.3, 0.1), 0.2, atol=1e-6)


def test_batched_metrics_table():
    pred = np.stack([PRED, GT])
    gt = np.stack([GT, GT])
    m = trajectory_metrics(pred, gt, np.array([0.5, 0.0]), np.zeros(2))
    np.testing.assert_allclose(m["ate"], [np.sqrt(5 / 3), 0.0], rtol=1e-6, atol=1e-7)
    s = summarize(m)
    np.testing.assert_allclose(s["rpe"], 0.5, rtol=1e-6)
    np.testing.assert_allclose(s["final_yaw_err"], 0.25, rtol=1e-6)
    table = markdown_table({"recon": s}, first_col="dataset")
    assert table.splitlines()[0] == "| dataset | ate | rpe | final_pos_err | final_yaw_err |"
    assert "| recon | 0.645 | 0.500 | 1.000 | 0.250 |" in table


def test_shape_errors():
    with pytest.raises(ValueError, match="same shape"):
        ate(PRED, GT[:2])
    with pytest.raises(ValueError, match="at least 2"):
        rpe(PRED[:1], GT[:1])


# --- planning evaluation on a split ------------------------------------------------------------

L, J = 3, 6
RAW = 0.01  # raw-pose channels, small so the Fourier features shape the DINO distance
POS_SCALE = 2.0  # metres per unit of the pose code: the basin around the goal is ~2 m wide
_RNG = np.random.default_rng(0)
FREQS = _RNG.normal(size=(J, 3)).astype(np.float32)
PHASE = _RNG.uniform(0, 2 * np.pi, size=(L, J)).astype(np.float32)


def encode_world_pose(pos, yaw):
    """Tokens [..., L, 2J + 3] of a world pose: Fourier features plus the raw pose (decodable)."""
    import jax.numpy as jnp

    q = jnp.concatenate([pos / POS_SCALE, yaw[..., None]], -1)
    arg = (q @ FREQS.T)[..., None, :] + PHASE
    raw = jnp.broadcast_to(RAW * q[..., None, :], (*arg.shape[:-1], 3))
    return jnp.concatenate([jnp.cos(arg), jnp.sin(arg), raw], -1) / np.sqrt(J)


def pose_rollout(variables, context, actions, frames_per_step, key):
    """Start pose decoded from the last context frame; steps summed in its frame (spacing 1 m)."""
    import jax.numpy as jnp

    from rae_nwm_jax.geometry import rotate
    from rae_nwm_jax.planning.trajectory_samplers import predicted_trajectory

    q0 = context[:, -1, 0, -3:] * np.sqrt(J) / RAW
    p0, yaw0 = q0[:, :2] * POS_SCALE, q0[:, 2]
    rel = predicted_trajectory(actions)
    pos = p0[:, None] + rotate(rel, yaw0[:, None])
    yaw = yaw0[:, None] + jnp.cumsum(actions[..., 2], -1)
    return encode_world_pose(pos, yaw)


def test_evaluate_planning_recovers_straight_paths(tmp_path):
    # Robots drive (1.0, 0.2) m per frame in their own frame without turning; the line sampler can
    # represent this exactly (b cancels the heading turn), so CEM should recover the ground truth
    # poses t+1..t+H in frame t: checks goal offset, frame and spacing conventions. Bound 0.05 m
    # (observed <= 0.002 m).
    import jax

    from rae_nwm_jax.eval.planning import evaluate_planning, write_planning_report
    from rae_nwm_jax.eval.trajectories import Trajectory
    from rae_nwm_jax.planning import CEMConfig, ControlPointPrior

    trajs = []
    for yaw0, p0 in ((0.3, (1.0, -2.0)), (-1.0, (0.0, 3.0))):
        t = np.arange(14)
        step = np.array([np.cos(yaw0) * 1.0 - np.sin(yaw0) * 0.2, np.sin(yaw0) * 1.0 + np.cos(yaw0) * 0.2])
        pos = np.asarray(p0) + t[:, None] * step
        yaw = np.full(14, yaw0)
        tokens = np.asarray(encode_world_pose(pos.astype(np.float32), yaw.astype(np.float32)))
        trajs.append(Trajectory(f"t{len(trajs)}", tokens, pos, yaw, spacing=1.0))
    cfg = CEMConfig(num_samples=120, horizon=4, num_elites=10, opt_steps=10, trajectory="line")
    prior = ControlPointPrior((0.015, 0.0, 0.0), (0.005, 0.005, 0.1))
    run = evaluate_planning({}, trajs, rollout_fn=pose_rollout, cfg=cfg, prior=prior,
                            key=jax.random.key(0), context=2, every=3, batch_size=4)
    per = run.metrics
    # Starts t = 1, 4, 7 (t + 4 < 14) in each of the 2 trajectories.
    assert len(per["ate"]) == 6 and run.starts.tolist() == [[j, t] for j in (0, 1) for t in (1, 4, 7)]
    assert per["ate"].max() < 0.05 and per["final_yaw_err"].max() < 0.02, per
    # The plans and the logged poses travel with the metrics (the figure draws them): ATE recomputed.
    np.testing.assert_allclose(np.sqrt(((run.trajectory - run.truth) ** 2).sum(-1).mean(-1)), per["ate"], rtol=1e-5)
    paths = write_planning_report({"toy": summarize(per)}, tmp_path, run=run, meta={"problems": 6})
    assert "| toy |" in paths["md"].read_text() and paths["plans"].stat().st_size > 1000


def test_plan_metrics_in_metres_follow_each_problems_spacing(tmp_path):
    # Two datasets' spacings (0.25 and 0.5 m per waypoint unit) in one evaluation: every problem's ATE,
    # RPE and final position error in metres is its waypoint-unit value times its own trajectory's
    # spacing (float32 metrics, rtol 1e-6); the yaw error has no metre twin. The report states the spacing.
    import jax

    from rae_nwm_jax.eval.planning import planning_baselines, write_planning_report
    from rae_nwm_jax.eval.trajectories import Trajectory
    from rae_nwm_jax.planning import CEMConfig, ControlPointPrior

    rng = np.random.default_rng(1)
    trajs = [Trajectory(f"t{i}", np.zeros((12, 1, 1), np.float32), np.cumsum(rng.normal(0.3, 0.1, (12, 2)), 0),
                        rng.normal(0, 0.3, 12), spacing=s) for i, s in enumerate((0.25, 0.5))]
    cfg = CEMConfig(horizon=4, trajectory="line")
    base = planning_baselines(trajs, cfg, ControlPointPrior((0.01, 0.0, 0.0), (0.01, 0.01, 0.1)), jax.random.key(0),
                              context=2, every=3)
    per = base["random (prior sample)"]
    spacing = np.repeat([0.25, 0.5], 3)  # starts t = 1, 4, 7 of each trajectory
    for metric in ("ate", "rpe", "final_pos_err"):
        np.testing.assert_allclose(per[f"{metric}_m"], per[metric] * spacing, rtol=1e-6)
    assert "final_yaw_err_m" not in per and per["ate"].min() > 0
    row = summarize({k: v for k, v in per.items() if k != "trajectory"})
    paths = write_planning_report({"random": row}, tmp_path, spacing=0.25)
    md = paths["md"].read_text()
    assert "| planner | ate | rpe | final_pos_err | final_yaw_err | ate_m | rpe_m | final_pos_err_m |" in md
    assert "spacing of 0.25 m per unit" in md and json.loads(paths["json"].read_text())["spacing"] == 0.25


@pytest.mark.slow  # compiles the tiny CDiT-DH inside the planner
def test_cli_plan_end_to_end(tmp_path, capsys):
    import jax

    from rae_nwm_jax.cli import main
    from rae_nwm_jax.configs import load_config
    from rae_nwm_jax.model.store import save_world_model
    from rae_nwm_jax.data import nwm_format, token_cache
    from rae_nwm_jax.model.world_model import abstract_variables, config_from_dict

    wm = config_from_dict(load_config("tiny_cpu"), "tiny_cpu")  # 4x4 grid of 32 channels
    rng = np.random.default_rng(0)
    variables = jax.tree.map(lambda s: 0.1 * rng.normal(size=s.shape).astype(np.float32),
                             abstract_variables(wm))
    save_world_model(tmp_path / "wm", wm, variables)

    def encode(images):  # [B, 8, 8, 3] -> 4x4 patches of 2x2 pixels, 12 values tiled to 32 channels
        b = images.shape[0]
        p = images.reshape(b, 4, 2, 4, 2, 3).transpose(0, 1, 3, 2, 4, 5).reshape(b, 16, 12)
        return np.concatenate([p, p, p], -1)[..., :32]

    data = tmp_path / "data"
    nwm_format.write_synthetic_dataset(data, "recon", 2, 10, image_hw=(12, 16), num_test=1)
    token_cache.cache_tokens(data, tmp_path / "cache", encode, encoder_id={"name": "patches"},
                             image_size=8, dtype="float32", batch_size=5, progress=False)
    out = tmp_path / "plan"
    assert main(["plan", "--checkpoint", str(tmp_path / "wm"), "--cache", str(tmp_path / "cache"),
                 "--data", str(data), "--dataset", "recon", "--out", str(out), "--trajectory", "line",
                 "--samples", "4", "--elites", "2", "--horizon", "2", "--sampler-steps", "1",
                 "--every", "2", "--batch", "2", "--max-problems", "3"]) == 0
    assert "| CEM + world model |" in capsys.readouterr().out
    saved = json.loads((out / "plan_metrics.json").read_text())
    assert saved["problems"] == 3 and saved["cem"]["num_samples"] == 4 and saved["prior"] == {
        "mu": [0.01367, 0.0, 0.0], "sigma": [0.00117, 0.00625, 0.1]}  # recon's (DATASET_PRIORS)
    assert set(saved["metrics"]) == {"CEM + world model", "random (prior sample)", "prior mean"}
    assert set(saved["metrics"]["CEM + world model"]) == {"ate", "rpe", "final_pos_err", "final_yaw_err", "score",
                                                          "ate_m", "rpe_m", "final_pos_err_m"}
    for name, row in saved["metrics"].items():  # recon: 0.25 m per waypoint unit, stated with the table
        np.testing.assert_allclose([row["ate_m"], row["rpe_m"], row["final_pos_err_m"]],
                                   np.array([row["ate"], row["rpe"], row["final_pos_err"]]) * 0.25, rtol=1e-6)
    assert saved["spacing"] == 0.25 and "spacing of 0.25 m per unit" in (out / "plan_metrics.md").read_text()
    cem = saved["per_problem"]["CEM + world model"]
    np.testing.assert_allclose(cem["ate_m"], np.asarray(cem["ate"]) * 0.25, rtol=1e-6)
    assert saved["sampler_shift"] is None  # the token shape's default grid
    with pytest.raises(SystemExit) as bad:  # a time-grid shift must be > 0: the user's mistake, exit 2
        main(["plan", "--checkpoint", str(tmp_path / "wm"), "--cache", str(tmp_path / "cache"), "--data", str(data),
              "--dataset", "recon", "--out", str(out), "--sampler-shift", "0"])
    assert bad.value.code == 2 and "--sampler-shift" in capsys.readouterr().err

    # The same weights as a training workdir whose newest step (2) is truncated.
    import dataclasses
    import os

    import grain
    import optax

    from rae_nwm_jax.train.checkpoint import Checkpointer
    from rae_nwm_jax.train.state import create_train_state

    state = create_train_state(variables, optax.adamw(1e-4))
    ckpt = Checkpointer(str(tmp_path / "work" / "checkpoints"), async_save=False)
    for step in (1, 2):
        ckpt.save(step, state.replace(step=state.step + step), iter(grain.MapDataset.range(4).to_iter_dataset()),
                  {"model": dataclasses.asdict(wm)})
    ckpt.close()
    for d, _, files in os.walk(tmp_path / "work" / "checkpoints" / "2" / "state"):
        for f in files if os.path.basename(d) == "d" else ():
            with open(os.path.join(d, f), "r+b") as fh:
                fh.truncate(3)
    # What `plan --checkpoint <workdir>` loads (the runner calls load_world_model): step 1's weights,
    # said so, which are the folder's, so the table is the one above.
    from rae_nwm_jax.api import load_world_model

    with pytest.warns(RuntimeWarning, match=r"checkpoints/2 is unreadable.*using checkpoint .*checkpoints/1"):
        loaded = load_world_model(tmp_path / "work")
    assert loaded.cfg == wm
    jax.tree.map(np.testing.assert_array_equal, loaded.variables, variables)


def test_plan_refuses_a_cache_from_another_encoder_than_the_models_training_tokens(tmp_path, capsys):
    """A checkpoint records the encoder its training tokens came from; a cache of another encoder of
    the same width (which would plan on meaningless tokens, silently) is refused naming what differs,
    the same encoder copied elsewhere is accepted, and --ignore-encoder is the explicit opt-out."""
    import jax

    from rae_nwm_jax.cli import main
    from rae_nwm_jax.configs import load_config
    from rae_nwm_jax.data import nwm_format, token_cache
    from rae_nwm_jax.model.store import save_world_model
    from rae_nwm_jax.model.world_model import abstract_variables, config_from_dict

    wm = config_from_dict(load_config("tiny_cpu"), "tiny_cpu")
    rng = np.random.default_rng(0)
    variables = jax.tree.map(lambda s: 0.1 * rng.normal(size=s.shape).astype(np.float32), abstract_variables(wm))
    trained_on = {"path": "/enc/a", "config_sha256": "c", "weights_sha256": "w-a", "stats_sha256": None}
    save_world_model(tmp_path / "wm", wm, variables, tokens={"normalized": False, "encoder": trained_on})
    data = tmp_path / "data"
    nwm_format.write_synthetic_dataset(data, "recon", 2, 10, image_hw=(12, 16), num_test=1)
    args = ["--data", str(data), "--dataset", "recon", "--trajectory", "line", "--samples", "4", "--elites", "2",
            "--horizon", "2", "--sampler-steps", "1", "--every", "2", "--batch", "2", "--max-problems", "1"]
    for name, ident in (("other", {**trained_on, "weights_sha256": "w-b"}), ("copy", {**trained_on, "path": "/b"})):
        token_cache.cache_tokens(data, tmp_path / name, lambda x: np.ones((len(x), 16, 32), np.float32),
                                 encoder_id=ident, image_size=8, batch_size=5, progress=False)
    plan = ["plan", "--checkpoint", str(tmp_path / "wm"), *args]
    assert main([*plan, "--cache", str(tmp_path / "other"), "--out", str(tmp_path / "p1")]) == 2
    err = capsys.readouterr().err
    assert "weights_sha256 differs" in err and "/enc/a" in err and "--ignore-encoder" in err, err
    assert not (tmp_path / "p1").exists()
    assert main([*plan, "--cache", str(tmp_path / "copy"), "--out", str(tmp_path / "p2")]) == 0
    assert main([*plan, "--cache", str(tmp_path / "other"), "--out", str(tmp_path / "p3"), "--ignore-encoder"]) == 0
