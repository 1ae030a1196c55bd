"""Linear dynamics probe: analytic R^2 on synthetic linear systems, controls, pairs, the authors'
recipe (docs/protocol.md#linear-probe) end to end through ``rae-nwm probe``, report."""

import dataclasses
import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from rae_nwm_jax.eval import probe as probe_mod
from rae_nwm_jax.eval.probe import (
    LinearDynamicsProbe,
    ProbeConfig,
    ProbePairs,
    evaluate_probe,
    fit_probe,
    global_r2,
    probe_pairs,
)
from rae_nwm_jax.eval.probe_run import probe_r2_curve, write_probe_report
from rae_nwm_jax.eval.trajectories import Trajectory

L, D = 4, 8


def linear_system(n, a_true, b_true, noise, seed):
    """Pairs of ``y = z + z A + a B + noise * eps`` with ``z, a, eps ~ N(0, I)``, one "trajectory"."""
    rng = np.random.default_rng(seed)
    z = rng.normal(size=(n, L, D))
    a = rng.normal(size=(n, 3))
    y = z + z @ a_true + (a @ b_true)[:, None, :] + noise * rng.normal(size=(n, L, D))
    idx = np.arange(n)
    return ProbePairs([np.concatenate([z, y]).astype(np.float32)], np.zeros(n, int), idx, idx + n,
                      a.astype(np.float32))


@pytest.fixture(scope="module")
def system():
    rng = np.random.default_rng(0)
    a_true = 0.3 * rng.normal(size=(D, D)) / np.sqrt(D)
    b_true = 0.5 * rng.normal(size=(3, D))
    return a_true, b_true, 0.5


# Weight decay 0 so the fitted optimum is the true map; lr large enough to converge in 320 steps.
FAST = ProbeConfig(epochs=20, batch_size=256, lr=2e-2, schedule="warmup_cosine", weight_decay=0.0, grad_clip=0.0)


def test_global_r2_by_hand():
    # y = [1, 2, 3, 4]: mean 2.5, SST = 5; one error of 1 -> R^2 = 1 - 1/5.
    assert global_r2(np.array([1.0, 2, 3, 5]), np.array([1.0, 2, 3, 4])) == pytest.approx(0.8)
    assert global_r2(np.ones((2, 3)) * 2.5, np.array([[1.0, 2, 3], [4, 2.5, 2.5]])) == pytest.approx(0.0)


def test_zero_init_predicts_no_change():
    z = np.random.default_rng(0).normal(size=(2, L, D)).astype(np.float32)
    a = np.ones((2, 3), np.float32)
    for bias in (True, False):
        model = LinearDynamicsProbe(D, bias)
        params = model.init(jax.random.key(0), z, a)
        np.testing.assert_array_equal(model.apply(params, z, a), z)
        assert ("bias" in params["params"]["A"]) == bias and "bias" not in params["params"]["B"]


def test_fitted_r2_equals_analytic_value(system):
    # Population values with z, a ~ N(0, I): per-element Var(y) = (|I + A|_F^2 + |B|_F^2) / D + s^2;
    # the true map leaves SSE/n = s^2, and with shuffled actions the best B is 0, leaving |B|_F^2 / D.
    # Tolerance 0.01: finite-sample spread of SSE/SST over 65k test elements is ~0.002.
    a_true, b_true, s = system
    var_y = (np.sum((np.eye(D) + a_true) ** 2) + np.sum(b_true ** 2)) / D + s ** 2
    r2_true = 1 - s ** 2 / var_y
    r2_shuffled = 1 - (s ** 2 + np.sum(b_true ** 2) / D) / var_y
    train = linear_system(4096, a_true, b_true, s, seed=1)
    test = linear_system(2048, a_true, b_true, s, seed=2)

    params = fit_probe(train, FAST, jax.random.key(0), progress=False).params
    assert evaluate_probe(params, test, jax.random.key(1)) == pytest.approx(r2_true, abs=0.01)
    np.testing.assert_allclose(params["A"]["kernel"], a_true, atol=0.05)
    np.testing.assert_allclose(params["B"]["kernel"], b_true, atol=0.05)

    rng = np.random.default_rng(3)
    params = fit_probe(train.with_shuffled_actions(rng), FAST, jax.random.key(0), progress=False).params
    r2 = evaluate_probe(params, test.with_shuffled_actions(rng), jax.random.key(1))
    assert r2 == pytest.approx(r2_shuffled, abs=0.01)


def test_spatial_shuffle_destroys_spatially_structured_dynamics():
    # Tokens that differ per position: y_l = z_l + c_l. Shuffling the input positions breaks the
    # residual z_l term, so the R^2 collapses while the unshuffled probe is near perfect.
    rng = np.random.default_rng(4)
    n = 1024
    offsets = rng.normal(size=(L, D))
    z = rng.normal(size=(n, L, D)) + 3 * offsets
    y = z + 0.05 * rng.normal(size=(n, L, D))
    idx = np.arange(n)
    pairs = ProbePairs([np.concatenate([z, y]).astype(np.float32)], np.zeros(n, int), idx, idx + n,
                       np.zeros((n, 3), np.float32))
    cfg = ProbeConfig(epochs=5, batch_size=128, lr=1e-2, weight_decay=0.0)
    plain = evaluate_probe(fit_probe(pairs, cfg, jax.random.key(0), progress=False).params, pairs, jax.random.key(1))
    shuf_params = fit_probe(pairs, cfg, jax.random.key(0), spatial_shuffle=True, progress=False).params
    shuffled = evaluate_probe(shuf_params, pairs, jax.random.key(1), spatial_shuffle=True)
    assert plain > 0.99 and shuffled < 0.6 * plain


def test_probe_pairs_action_by_hand():
    # Moving along +y in the world while facing +y (yaw pi/2): forward is +x in the robot frame.
    pos = np.array([[0.0, 0.0], [0.0, 0.5], [0.0, 1.0], [-0.5, 1.0]])
    yaw = np.array([np.pi / 2, np.pi / 2, np.pi / 2, np.pi])
    tokens = np.arange(4 * L * D, dtype=np.float32).reshape(4, L, D)
    traj = [Trajectory("hand", tokens, pos, yaw, spacing=0.25)]
    pairs = probe_pairs(traj, k=2, len_traj_pred=0)
    assert len(pairs) == 2
    # Pair 0: 1 m forward = 4 spacings -> 4/64; no turn. Pair 1: (0, 0.5) -> (-0.5, 1.0) is
    # 0.5 m forward and 0.5 m to the left (+y) -> (2, 2)/64, turn +pi/2.
    np.testing.assert_allclose(pairs.actions, [[4 / 64, 0, 0], [2 / 64, 2 / 64, np.pi / 2]], atol=1e-6)
    z, a, zn = pairs.batch(np.array([1]))
    np.testing.assert_array_equal(z[0], tokens[1])
    np.testing.assert_array_equal(zn[0], tokens[3])
    with pytest.raises(ValueError, match="longer than 4"):
        probe_pairs(traj, k=4, len_traj_pred=0)


def test_pair_starts_are_the_authors_context_1_len_traj_pred_10():
    # The authors' EvalDataset (datasets.py, BaseDataset._build_index) with context_size 1 and
    # len_traj_pred 10 (config/probe.yaml): starts range(0, T - 10), i.e. i <= T - 11, the same
    # starts for every k <= 10; the target is frame i + k (pred_times[k - 1]).
    t = 14
    walk = _walk(0, t)
    for k in (2, 10):
        pairs = probe_pairs([walk], k)
        np.testing.assert_array_equal(pairs.src, np.arange(t - 10))
        np.testing.assert_array_equal(pairs.dst, pairs.src + k)
    assert len(probe_pairs([walk], 2, len_traj_pred=0)) == t - 2  # this project's every-pair option
    with pytest.raises(ValueError, match="exceeds len_traj_pred 10"):
        probe_pairs([walk], 11)


@pytest.mark.parametrize("field,value,source", [
    ("lr", 1e-4, "config/probe.yaml pose_probe.lr 1e-4 = min_lr 1e-4"),
    ("schedule", "constant", "config/probe.yaml warmup_steps 0, min_lr = lr: the cosine is flat"),
    ("weight_decay", 0.01, "config/probe.yaml pose_probe.weight_decay 0.01"),
    ("grad_clip", 1.0, "config/probe.yaml pose_probe.grad_clip_val 1.0"),
    ("batch_size", 256, "config/probe.yaml batch_size 256"),
    ("epochs", 5, "README's train_probe.py --epochs 5 (max_steps = epochs x len(loader))"),
    ("len_traj_pred", 10, "config/probe.yaml len_traj_pred 10, context_size 1"),
    ("eval_every", 1000, "README's train_probe.py --eval-every 1000"),
    ("eval_batches", 30, "config/probe.yaml eval_num_batches 30"),
    ("selection", "best", "train_probe.py reloads best_forward_dynamics.pth (best eval/r2_z) for the test"),
    ("controls_training", "test_time", "train_probe.py --only-spatial-random-test / --test-action-modes shuffle"),
    ("huber_delta", 1.0, "config/probe.yaml forward_loss huber: F.smooth_l1_loss, beta 1"),
    ("a_bias", True, "probe.py: A = nn.Conv2d(C, C, 1, bias=True)"),
])
def test_default_recipe_is_the_authors(field, value, source):
    assert getattr(ProbeConfig(), field) == value, source


def test_job_defaults_are_the_authors():
    from rae_nwm_jax.runners.probe import ProbeJob

    job = ProbeJob(data="d", out="o")
    assert job.datasets == ("recon", "sacson", "scand")  # config/probe.yaml datasets (tartan_drive, go_stanford not)
    assert job.ks == (2,)  # config/probe.yaml pose_probe.forward_step 2
    assert job.encoder == "tokens"  # config/probe.yaml encoder.type rae


def _torch_probe_steps(params, batches, *, lr, weight_decay, clip):
    """The authors' training step (train_probe.py + probe.py) in torch: a 1x1 Conv2d A with bias on
    the [B, D, h, w] token map, a bias-free Linear B, F.smooth_l1_loss, clip_grad_norm_, AdamW."""
    import torch
    import torch.nn.functional as F

    A = torch.nn.Conv2d(D, D, 1, bias=True)
    B = torch.nn.Linear(3, D, bias=False)
    with torch.no_grad():
        A.weight.copy_(torch.tensor(np.asarray(params["A"]["kernel"]).T[:, :, None, None]))
        A.bias.copy_(torch.tensor(np.asarray(params["A"]["bias"])))
        B.weight.copy_(torch.tensor(np.asarray(params["B"]["kernel"]).T))
    opt = torch.optim.AdamW([*A.parameters(), *B.parameters()], lr=lr, weight_decay=weight_decay)
    for z, a, zn in batches:
        zt = torch.tensor(z).transpose(1, 2).reshape(len(z), D, 2, 2)
        pred = zt + A(zt) + B(torch.tensor(a)).view(len(z), D, 1, 1)
        loss = F.smooth_l1_loss(pred.flatten(2).transpose(1, 2), torch.tensor(zn))
        opt.zero_grad()
        loss.backward()
        if clip:
            torch.nn.utils.clip_grad_norm_([*A.parameters(), *B.parameters()], clip)
        opt.step()
    return {"A": {"kernel": A.weight.detach().numpy()[:, :, 0, 0].T, "bias": A.bias.detach().numpy()},
            "B": {"kernel": B.weight.detach().numpy().T}}


def test_train_step_matches_the_authors_torch_step():
    # 6 steps from a random (non-zero, so weight decay acts) probe against torch's AdamW with
    # clip_grad_norm_ and smooth_l1 (beta 1) on the 2x2 token map. The token scale alternates between
    # 100 and 1 (Huber's gradient grows with |z|), so the gradient norm is clipped on some steps only
    # and Adam's moments see it.
    # lr 0.1 (not the recipe's 1e-4) so weight decay and clipping move the parameters far beyond the
    # tolerance; the update rule does not depend on the lr. Tolerance 1e-5 absolute (float32 sums);
    # the torch run without clipping differs by > 1e-3. Shapes and statics as the CLI test's.
    rng = np.random.default_rng(0)
    model = probe_mod._probe_model(D, True)
    batches = []
    for i in range(6):
        z = (100.0 if i % 2 == 0 else 1.0) * rng.normal(size=(8, L, D)).astype(np.float32)
        a = rng.normal(size=(8, 3)).astype(np.float32)
        batches.append((z, a, z + rng.normal(size=z.shape).astype(np.float32)))
    cfg = ProbeConfig()  # weight decay 0.01, clip 1.0, Huber delta 1
    _, opt_state = probe_mod._zero_state(model, cfg, batches[0][0], batches[0][1])
    params = {"A": {"kernel": rng.normal(size=(D, D)), "bias": rng.normal(size=D)},
              "B": {"kernel": rng.normal(size=(3, D))}}
    params = jax.tree.map(lambda x: x.astype(np.float32), params)
    want = _torch_probe_steps(params, batches, lr=0.1, weight_decay=cfg.weight_decay, clip=cfg.grad_clip)
    unclipped = _torch_probe_steps(params, batches, lr=0.1, weight_decay=cfg.weight_decay, clip=0.0)
    for z, a, zn in batches:
        params, opt_state, _ = probe_mod._train_step(params, opt_state, z, a, zn, np.float32(0.1), None, model=model,
                                                     weight_decay=cfg.weight_decay, grad_clip=cfg.grad_clip,
                                                     delta=cfg.huber_delta)
    got, ref, off = (jax.tree.leaves(t) for t in (params, want, unclipped))
    for g, w, u in zip(got, ref, off):
        np.testing.assert_allclose(np.asarray(g), w, atol=1e-5)
    assert max(np.abs(w - u).max() for w, u in zip(ref, off)) > 1e-3


def test_action_shuffle_control_permutes_within_each_test_batch(system):
    # The authors' test-time control (eval_forward_dynamics_probe, action_override "shuffle"):
    # torch.randperm over each test batch. With batches of one pair nothing can move, so the score
    # equals the plain one; with whole-set batches it drops to the shuffled-action value.
    a_true, b_true, s = system
    pairs = linear_system(512, a_true, b_true, s, seed=5)  # batches of 256: programs shared with the fit test
    params = {"A": {"kernel": jnp.asarray(a_true, jnp.float32), "bias": jnp.zeros(D)},
              "B": {"kernel": jnp.asarray(b_true, jnp.float32)}}
    plain = evaluate_probe(params, pairs, jax.random.key(0))
    singles = evaluate_probe(params, pairs, jax.random.key(0), batch_size=1, action_shuffle=True)
    whole = evaluate_probe(params, pairs, jax.random.key(0), action_shuffle=True)
    assert singles == pytest.approx(plain, abs=1e-9)
    assert whole < plain - 0.2


def _walk(seed, t=40):
    """A random planar walk whose tokens are a fixed linear function of its pose plus noise."""
    rng = np.random.default_rng(seed)
    yaw = np.cumsum(rng.normal(scale=0.2, size=t))
    pos = np.cumsum(0.25 * np.stack([np.cos(yaw), np.sin(yaw)], -1), axis=0)
    w = np.random.default_rng(99).normal(size=(4, L, D))
    feats = np.concatenate([pos, np.cos(yaw)[:, None], np.sin(yaw)[:, None]], -1)
    tokens = np.einsum("tf,fld->tld", feats, w) + 0.1 * rng.normal(size=(t, L, D))
    return Trajectory(f"walk{seed}", tokens.astype(np.float32), pos, yaw, spacing=0.25)


def test_per_control_curve_and_report(tmp_path):
    # This project's earlier recipe as options: every pair, warmup + cosine, a probe per control.
    train = [_walk(i) for i in range(4)]
    test = [_walk(10 + i) for i in range(2)]
    cfg = ProbeConfig(epochs=2, batch_size=32, lr=1e-2, schedule="warmup_cosine", len_traj_pred=0,
                      controls_training="per_control", selection="final")
    res, fits = probe_r2_curve(train, test, ks=[1, 2], cfg=cfg, key=jax.random.key(0), progress=False)
    assert set(res) == {1, 2} and set(res[1]) == {"plain", "spatial_shuffle", "action_shuffle"}
    assert set(fits[1]) == {"plain", "spatial_shuffle", "action_shuffle"}  # one probe trained per control
    assert all(np.isfinite(v) and v <= 1 for r in res.values() for v in r.values())
    lrs = fits[2]["plain"].lrs
    assert lrs[0] < lrs.max() == pytest.approx(1e-2, rel=0.05) and lrs[-1] < 0.1 * lrs.max()  # warmup, decay
    paths = write_probe_report(res, tmp_path / "probe", title="synthetic", fits=fits,
                               recipe={**dataclasses.asdict(cfg), "encoder": "tokens",
                                       "datasets": ["walks"]})
    saved = json.loads(open(paths["json"]).read())
    assert saved["r2"]["2"]["plain"] == pytest.approx(res[2]["plain"])
    md = open(paths["md"]).read()
    assert "| k (frames) | plain | spatial_shuffle | action_shuffle |" in md and "| 2 (0.5 s) |" in md
    assert "a probe per control" in md and "warmup" in md
    assert open(paths["png"], "rb").read(8) == b"\x89PNG\r\n\x1a\n"
    with pytest.raises(ValueError, match="controls"):
        probe_r2_curve(train, test, ks=[1], controls=["pixels"])


def _patch_tokens(images):
    """A stand-in encoder: 2x2 patches of an 8x8 image, first D channels -> [B, 4, D]."""
    b = images.shape[0]
    patches = images.reshape(b, 2, 4, 2, 4, 3).transpose(0, 1, 3, 2, 4, 5).reshape(b, 4, 48)
    return patches[..., :D]


def _three_datasets(root, t=16):
    """recon, sacson and scand, 2 train + 1 test trajectories each of uniform grey frames: train frames
    brighten by 6 levels a frame, test frames darken, so what a probe learns on train hurts it on test
    (later evaluations score worse: the best is an early step, not the last)."""
    from rae_nwm_jax.data import nwm_format

    rng = np.random.default_rng(0)
    for ds in ("recon", "sacson", "scand"):
        names = []
        for j, (base, slope) in enumerate(((30, 6), (40, 6), (220, -6))):
            yaw = np.cumsum(rng.normal(0, 0.3, t))
            pos = np.cumsum(0.3 * np.stack([np.cos(yaw), np.sin(yaw)], 1), axis=0)
            frames = np.stack([np.full((12, 16, 3), base + slope * i, np.uint8) for i in range(t)])
            nwm_format.write_trajectory(root / ds / f"t{j}", frames, pos, np.angle(np.exp(1j * yaw)))
            names.append(f"t{j}")
        nwm_format.write_splits(root / "data_splits", ds, {"train": names[:2], "test": names[2:]})


def _random_cls_encoder(folder):
    """A random 1-layer DINOv2 (no registers, as the paper's ViT-B/14) with 14-pixel patches."""
    from rae_nwm_jax.encoders import dinov2
    from rae_nwm_jax.encoders.encoder import save_converted

    hf = {"model_type": "dinov2", "hidden_size": 16, "num_hidden_layers": 1, "num_attention_heads": 2,
          "mlp_ratio": 2, "patch_size": 14, "image_size": 28, "layer_norm_eps": 1e-6, "hidden_act": "gelu",
          "layerscale_value": 1.0}
    rng = np.random.default_rng(0)
    params = jax.tree.map(lambda s: (0.3 * rng.normal(size=s.shape)).astype(np.float32),
                          dinov2.param_shapes(dinov2.DinoV2Config.from_hf(hf)))
    save_converted(folder, json.dumps(hf), params)


def test_cli_probe_defaults_follow_the_authors_recipe(tmp_path, capsys, monkeypatch):
    # `rae-nwm probe` with defaults except sizes (batch 8, an evaluation every 4 steps) against the
    # authors' train_probe.py (docs/protocol.md#linear-probe): the lr passed to every optimizer step is the
    # constant 1e-4; 5 epochs of full batches over the pooled recon + sacson + scand pairs
    # (3 x 2 train trajectories x 6 starts = 36 pairs, 4 steps an epoch); r2_z every 4 steps, the
    # best step's parameters tested (the test set is < 30 batches, so the final plain R^2 is that
    # evaluation's exactly); the controls score that probe and run no training step.
    from rae_nwm_jax.cli import main
    from rae_nwm_jax.data import nwm_format, token_cache
    from rae_nwm_jax.eval.probe_features import FramePixels

    data = tmp_path / "data"
    _three_datasets(data)
    token_cache.cache_tokens(data, tmp_path / "cache", _patch_tokens, encoder_id={"name": "patches"},
                             image_size=8, dtype="float32", batch_size=16, progress=False)
    steps = []
    real_step = probe_mod._train_step

    def counting_step(*args, **kw):
        steps.append(float(args[5]))  # the lr argument
        return real_step(*args, **kw)

    monkeypatch.setattr(probe_mod, "_train_step", counting_step)
    out = tmp_path / "probe"
    base = ["probe", "--data", str(data), "--out", str(out), "--batch", "8"]
    assert main([*base, "--cache", str(tmp_path / "cache"), "--eval-every", "4"]) == 0
    assert "| 2 (0.5 s) |" in capsys.readouterr().out
    saved = json.loads((out / "probe_r2.json").read_text())
    assert len(steps) == 20 and steps == pytest.approx([1e-4] * 20, rel=1e-6)
    recipe = saved["recipe"]
    assert (recipe["schedule"], recipe["encoder"], recipe["datasets"]) == ("constant", "tokens",
                                                                            ["recon", "sacson", "scand"])
    assert list(saved["training"]["2"]) == ["plain"]  # one probe; the controls trained nothing
    fit = saved["training"]["2"]["plain"]
    assert fit["steps"] == 20 and fit["lr"] == {"min": pytest.approx(1e-4), "max": pytest.approx(1e-4)}
    evals = {e["step"]: e["r2_z"] for e in fit["evaluations"]}
    assert list(evals) == [4, 8, 12, 16, 20]
    assert fit["best_step"] == max(evals, key=evals.get) < 20  # an early step wins on this data
    r2 = saved["r2"]["2"]
    assert r2["plain"] == evals[fit["best_step"]] != evals[20]  # the best parameters were reloaded
    assert set(r2) == {"plain", "spatial_shuffle", "action_shuffle"} and all(np.isfinite(list(r2.values())))
    md = (out / "probe_r2.md").read_text()
    assert "Controls are test-time" in md and f"step {fit['best_step']} of 20" in md

    # --encoder pixels: the authors' pixel features, the 224x224 frame in [-1, 1] as [224 * 224, 3].
    frame = FramePixels(nwm_format.load_split(data, "recon", "test")[0])[1]
    assert frame.shape == (224 * 224, 3) and np.allclose(frame, (220 - 6) / 255 * 2 - 1, atol=2 / 255)
    steps.clear()
    one = ["--datasets", "recon", "--epochs", "1", "--controls", "plain"]  # pooling is checked above
    assert main([*base, "--encoder", "pixels", *one]) == 0
    assert json.loads((out / "probe_r2.json").read_text())["recipe"]["encoder"] == "pixels" and len(steps) == 1
    # --encoder cls with a random encoder folder: one [1, D] CLS token a frame.
    _random_cls_encoder(tmp_path / "enc")
    assert main([*base, "--encoder", "cls", "--encoder-dir", str(tmp_path / "enc"), *one, "--encode-batch", "16"]) == 0
    saved = json.loads((out / "probe_r2.json").read_text())
    assert saved["recipe"]["encoder"] == "cls" and np.isfinite(saved["r2"]["2"]["plain"])
    capsys.readouterr()

    # Clear errors, exit code 2: a data root without the authors' three datasets names what is
    # missing and the flag to use; a missing frame is named before any training; so is a cache
    # that lacks a trajectory.
    (data / "scand").rename(tmp_path / "scand_away")
    assert main([*base, "--cache", str(tmp_path / "cache")]) == 2
    err = capsys.readouterr().err
    assert "'scand'" in err and "--datasets" in err
    (data / "recon" / "t0" / "3.jpg").unlink()
    steps.clear()
    assert main([*base, "--encoder", "pixels", "--datasets", "recon", "sacson"]) == 2
    assert str(data / "recon" / "t0" / "3.jpg") in capsys.readouterr().err and not steps
    assert main([*base, "--cache", str(tmp_path / "nocache"), "--datasets", "recon"]) == 2
    assert "cache-tokens" in capsys.readouterr().err
    assert main([*base, "--datasets", "recon"]) == 2  # --encoder tokens without --cache
    assert "pass --cache" in capsys.readouterr().err
