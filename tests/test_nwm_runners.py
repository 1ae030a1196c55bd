"""NWM (docs/protocol.md#nwm-baseline) through the same runners as RAE-NWM, end to end on a tiny model:
an SD-VAE folder as the encoder of ``cache-tokens``, ``train`` with ``configs/nwm_cdit_xl.py`` shrunk by
``--set`` on that cache (the diffusion objective, the same loop), then ``eval`` (with the VAE as decoder)
and ``plan`` on the trained workdir, ``convert nwm`` of a checkpoint in NWM's layout, and the exported
planner. The numbers are random-weight ones; what is checked is that each runner takes the NWM model
and its latents, uses NWM's sampler, and agrees with the library calls it stands for."""

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from rae_nwm_jax.cli import main

# One worker runs the module, so its fixtures (a cache, a training run, an eval) are built once.
pytestmark = pytest.mark.xdist_group("nwm_runners")

IMAGE = 32  # frames are cached at 32 px: 4 x 4 latents of the 8x-downsampling tiny VAE, nwm_tiny_cpu's grid
QUICK = ["--set", "train.num_steps=3", "--set", "train.checkpoint_every=3", "--set", "train.progress=False",
         "--set", "train.tensorboard=False", "--set", "train.async_checkpointing=False"]


@pytest.fixture(scope="module")
def nwm_setup(tmp_path_factory):
    """Data (3 recon trajectories of 20 frames), a tiny random SD-VAE folder, its latent cache made by
    ``cache-tokens`` and an NWM workdir (``configs/nwm_tiny_cpu.py``) trained 3 steps on it by ``train``."""
    from rae_nwm_jax.data import nwm_format
    from rae_nwm_jax.encoders.sd_vae import SDVAEConfig, init_sd_vae, save_sd_vae

    root = tmp_path_factory.mktemp("nwm")
    nwm_format.write_synthetic_dataset(root / "data", "recon", 3, 20, image_hw=(24, 32), num_test=2)
    vae_cfg = SDVAEConfig(block_out_channels=(8, 8, 8, 8), layers_per_block=1, norm_num_groups=4, sample_size=IMAGE)
    save_sd_vae(root / "vae", vae_cfg, init_sd_vae(vae_cfg, jax.random.key(0)))
    assert main(["cache-tokens", "--data", str(root / "data"), "--encoder", str(root / "vae"), "--out",
                 str(root / "cache"), "--image-size", str(IMAGE), "--batch", "8"]) == 0
    # nwm_tiny_cpu on the latent cache, with the own-robot --set lines (the two test trajectories train).
    own = ["--set", "data.source=nwm", "--set", f"data.root={root / 'data'}", "--set", f"data.token_cache={root / 'cache'}",
           "--set", "data.datasets=('recon',)", "--set", "data.split=test"]
    assert main(["train", "--config", "nwm_tiny_cpu", "--workdir", str(root / "wd"), *QUICK, *own]) == 0
    return root


def test_the_vae_cache_holds_latent_tokens_and_the_trained_model_is_nwm(nwm_setup):
    from rae_nwm_jax.api import load_world_model, vae_encoder
    from rae_nwm_jax.data.token_cache import TokenCache
    from rae_nwm_jax.diffusion import DiffusionConfig
    from rae_nwm_jax.eval.trajectories import load_trajectories

    cache = TokenCache(nwm_setup / "cache")
    assert cache.token_shape == (16, 4)  # 4 x 4 latents of 4 channels at 32 px
    assert not cache.normalized  # no RAE statistics: the VAE's scaling factor is its normalization
    # The cached tokens are the VAE's posterior mean of the cache's prepared frames (scaled by 0.18215).
    trajs = load_trajectories(nwm_setup / "data", "recon", cache=nwm_setup / "cache")
    again = load_trajectories(nwm_setup / "data", "recon", encode_fn=vae_encoder(nwm_setup / "vae", IMAGE).encode,
                              image_size=IMAGE)
    # Other batch sizes, so other XLA programs: 1.1e-5 seen with XLA:CPU capped at SSE4.2, 1e-4 allowed
    # (latents are ~N(0, 0.2^2) here; a wrong scaling or layout moves them by their whole size).
    np.testing.assert_allclose(trajs[0].tokens, again[0].tokens, atol=1e-4)
    wm = load_world_model(nwm_setup / "wd")
    assert wm.family == "nwm" and (wm.cfg.grid, wm.cfg.in_dim, wm.cfg.context) == (4, 4, 4)
    assert wm.sampler_for() == DiffusionConfig(num_steps=250)  # what NWM evaluates and plans with
    assert wm.sampler_for(steps=3, method="ddim") == DiffusionConfig(num_steps=3, method="ddim")
    lines = [json.loads(line) for line in (nwm_setup / "wd" / "metrics.jsonl").read_text().splitlines()]
    losses = [m["loss"] for m in lines if "loss" in m]
    assert len(losses) == 3 and all(np.isfinite(losses))
    with pytest.raises(Exception, match="diffusion model"):
        wm.sampler_for("euler")


EVAL = ["--horizons", "4", "--rollouts", "4", "--sampler-steps", "3", "--window-frames", "4", "--batch", "4"]


@pytest.fixture(scope="module")
def nwm_eval(nwm_setup):
    """``eval`` of the NWM workdir on the latent cache, with the SD-VAE as encoder and decoder."""
    out, vae = nwm_setup / "ev", str(nwm_setup / "vae")
    assert main(["eval", "--checkpoint", str(nwm_setup / "wd"), "--data", str(nwm_setup / "data"), "--dataset", "recon",
                 "--cache", str(nwm_setup / "cache"), "--out", str(out), *EVAL, "--stride", "5",
                 "--encoder", vae, "--decoder", vae]) == 0
    return out


def test_eval_scores_nwm_with_its_diffusion_sampler_and_the_vae_as_decoder(nwm_setup, nwm_eval, capsys):
    res = json.loads((nwm_eval / "open_loop.json").read_text())
    m = res["direct"]["4"]
    assert {"dino", "dino_decoded"} <= set(m) and m["dino"]["n"] > 0 and np.isfinite(m["dino_decoded"]["mean"])
    assert len(res["rollout_4fps"]["per_step_dino_mean"]) == 4
    # A flow sampler is refused for the diffusion model, with what to choose instead (a user's mistake: 2).
    assert main(["eval", "--checkpoint", str(nwm_setup / "wd"), "--data", str(nwm_setup / "data"), "--dataset",
                 "recon", "--cache", str(nwm_setup / "cache"), "--out", str(nwm_setup / "ev2"), "--sampler", "euler",
                 "--horizons", "4", "--rollouts", "4", "--window-frames", "4"]) == 2
    assert "choose one of ('ddpm', 'ddim')" in capsys.readouterr().err


@pytest.mark.cross_program
def test_predict_is_the_diffusion_sampler_on_the_conditioned_network():
    """``WorldModel.predict`` with a ``DiffusionConfig`` = ``diffusion.sample`` from ``normal(key)`` with
    per-step noise from ``fold_in(key, 1)``, on ``apply(x, t)`` with the context, action and horizon fixed
    (two jitted programs: 1e-5, float32 rounding, far below a wrong key or argument)."""
    from rae_nwm_jax import api, diffusion
    from rae_nwm_jax.model.nwm_cdit import NWMConfig

    from helpers import random_variables

    cfg = NWMConfig(grid=4, hidden=48, depth=1, heads=2, context=2)
    wm = api.WorldModel(cfg, random_variables(cfg, scale=0.05))
    key = jax.random.key(3)
    ctx = jax.random.normal(jax.random.key(1), (2, wm.cfg.context, wm.cfg.tokens, wm.cfg.in_dim))
    action, rel_t = jnp.asarray([[0.5, 0.1, 0.2], [1.0, -0.3, 0.0]]), jnp.full((2,), 4 / 128)
    cfg = diffusion.DiffusionConfig(num_steps=4)
    got = wm.predict(ctx, action, rel_t, key, cfg)

    def model(x, t):
        return wm.apply_fn(wm.variables, x, t, action, ctx, rel_t)

    want = diffusion.sample(model, jax.random.normal(key, got.shape), jax.random.fold_in(key, 1), cfg)
    np.testing.assert_allclose(got, want, atol=1e-5)


def test_convert_nwm_writes_a_world_model_folder_of_the_checkpoint(tmp_path, capsys):
    """``convert nwm`` of a checkpoint in NWM's layout (the reference re-statement's state dict under
    ``ema``) -> a folder whose model is NWM's family and whose output equals the reference forward."""
    torch = pytest.importorskip("torch")
    from rae_nwm_reference.nwm_cdit import TorchNWMCDiT, randomize_

    from rae_nwm_jax.api import load_world_model

    ref = randomize_(TorchNWMCDiT(input_size=4, context_size=2, patch_size=2, in_channels=4, hidden_size=48,
                                  depth=1, num_heads=2))
    torch.save({"model": ref.state_dict(), "ema": ref.state_dict(), "opt": {}}, tmp_path / "nwm.pth.tar")
    # Width 48 is none of NWM's sizes and the file records no args: the heads are asked for (exit 2).
    assert main(["convert", "nwm", str(tmp_path / "nwm.pth.tar"), str(tmp_path / "wm")]) == 2
    assert "--heads N" in capsys.readouterr().err and not (tmp_path / "wm").exists()
    assert main(["convert", "nwm", str(tmp_path / "nwm.pth.tar"), str(tmp_path / "wm"), "--heads", "2"]) == 0
    assert "NWM CDiT hidden 48" in capsys.readouterr().out
    wm = load_world_model(tmp_path / "wm")
    assert wm.family == "nwm" and wm.cfg.hidden == 48 and wm.cfg.context == 2
    rng = np.random.default_rng(0)
    x = rng.normal(size=(2, 4, 4, 4)).astype(np.float32)  # NCHW latents
    cond = rng.normal(size=(2, 2, 4, 4, 4)).astype(np.float32)
    t, y, rel_t = np.asarray([10.0, 700.0], np.float32), rng.normal(size=(2, 3)).astype(np.float32), np.full(2, 0.125, np.float32)
    with torch.no_grad():
        want = ref(torch.from_numpy(x), torch.from_numpy(t), torch.from_numpy(y), torch.from_numpy(cond),
                   torch.from_numpy(rel_t)).numpy()

    def tokens(a):  # NCHW -> [N, H*W, C], the token layout
        return np.moveaxis(a, -3, -1).reshape(*a.shape[:-3], -1, a.shape[-3])

    with jax.default_matmul_precision("highest"):
        got = wm.velocity(tokens(x), t, tokens(cond), y, rel_t)
    np.testing.assert_allclose(np.asarray(got), tokens(want), atol=1e-4)


def test_exported_planner_of_an_nwm_model_matches_the_live_planner(nwm_setup, tmp_path):
    """The planner (SD-VAE encoding, CEM on the NWM model with DDPM) exported with ``jax.export`` and
    loaded back plans what the live :class:`Planner` plans for the same frames and keys."""
    import importlib.util

    from rae_nwm_jax.api import encoder_for, load_world_model
    from rae_nwm_jax.planning import get_prior
    from rae_nwm_jax.planning.cem import CEMConfig
    from rae_nwm_jax.serve.export import export_planner
    from rae_nwm_jax.serve.planner import PlanSettings, Planner, step_key

    wm = load_world_model(nwm_setup / "wd")
    enc = encoder_for(wm, nwm_setup / "vae")
    cem = CEMConfig(num_samples=4, num_elites=2, opt_steps=1, horizon=4)
    planner = Planner(wm, enc, cem, get_prior("default"), 0.25, PlanSettings(4, 1, 2), max_batch=1, sampler="ddpm",
                      frame_size=IMAGE)
    out = export_planner(planner, tmp_path / "exported")
    assert json.loads((out / "planner.json").read_text())["sampler"] == "ddpm"
    spec = importlib.util.spec_from_file_location("load_planner", out / "load_planner.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    plan = module.load_planner(out)
    rng = np.random.default_rng(0)
    ctx = rng.integers(0, 256, (1, wm.cfg.context, IMAGE, IMAGE, 3), dtype=np.uint8)
    goal = rng.integers(0, 256, (1, IMAGE, IMAGE, 3), dtype=np.uint8)
    keys = step_key(0, 0)[None]
    actions, _, score = plan(ctx, goal, keys)
    live = planner.plan_images(ctx, goal, keys)
    np.testing.assert_allclose(actions, live.actions, atol=1e-4)
    np.testing.assert_allclose(score, live.score, atol=1e-4)


def test_the_tiny_nwm_preset_trains_with_the_diffusion_objective(tmp_path):
    """``configs/nwm_tiny_cpu.py`` as it stands (synthetic latents) runs the same loop; a diffusion config
    with a flow objective, or the other way round, is refused before any work."""
    from rae_nwm_jax.api import load_world_model

    quick = QUICK  # the fixture's training step on synthetic latents of the same shapes: compiled once
    assert main(["train", "--config", "nwm_tiny_cpu", "--workdir", str(tmp_path / "w"), *quick]) == 0
    wm = load_world_model(tmp_path / "w")
    assert wm.family == "nwm" and wm.sampler_for().method == "ddpm"
    assert main(["train", "--config", "nwm_tiny_cpu", "--workdir", str(tmp_path / "w2"), *quick,
                 "--set", "train.objective=flow"]) == 2
    assert main(["train", "--config", "tiny_cpu", "--workdir", str(tmp_path / "w3"), *quick,
                 "--set", "train.objective=diffusion"]) == 2


@pytest.mark.sim
def test_navigate_closes_the_loop_with_the_nwm_model(nwm_setup, tmp_path, capsys):
    """``navigate`` with the NWM model and its SD-VAE as the encoder: CEM (DDPM inside) drives a MiniWorld
    episode; the report records it."""
    from helpers import miniworld_env_or_skip

    miniworld_env_or_skip(32, 24).close()
    out = tmp_path / "nav"
    rc = main(["navigate", "--checkpoint", str(nwm_setup / "wd"), "--encoder", str(nwm_setup / "vae"), "--out", str(out),
               "--episodes", "1", "--max-steps", "1", "--width", "32", "--height", "24", "--image-size", str(IMAGE),
               "--stop-distance", "-1", "--samples", "4", "--elites", "2", "--horizon", "4", "--sampler-steps", "2",
               "--policies", "cem"])
    assert rc == 0, capsys.readouterr().err
    saved = json.loads((out / "navigation.json").read_text())
    assert set(saved["summary"]) == {"CEM + world model"}
    assert [r["steps"] for r in saved["results"]["CEM + world model"]] == [1]


def test_serve_answers_a_session_with_the_nwm_planner(nwm_setup):
    """``serve``'s planner built from the NWM workdir and the SD-VAE (``build_planner``): a session's
    step over HTTP answers what the planner plans for the same frames and key."""
    import base64
    import io

    pytest.importorskip("fastapi")
    httpx = pytest.importorskip("httpx")
    from PIL import Image

    from rae_nwm_jax.diffusion import DiffusionConfig
    from rae_nwm_jax.planning.cem import CEMConfig
    from rae_nwm_jax.runners.serve import ServeJob, build_planner
    from rae_nwm_jax.serve.app import BackgroundServer, ServerLimits, create_app
    from rae_nwm_jax.serve.planner import step_key

    job = ServeJob(checkpoint=str(nwm_setup / "wd"), encoder=str(nwm_setup / "vae"), spacing=0.25,
                   cem=CEMConfig(num_samples=4, num_elites=2, horizon=4), sampler_steps=2, max_batch=1)
    planner = build_planner(job)
    assert planner.rollout_fn(2).sampler == DiffusionConfig(num_steps=2)  # NWM's DDPM, the session's steps
    rng = np.random.default_rng(0)
    frames = [rng.integers(0, 256, (IMAGE, IMAGE, 3), dtype=np.uint8) for _ in range(2)]

    def png(a):
        buf = io.BytesIO()
        Image.fromarray(a).save(buf, "PNG")
        return buf.getvalue()

    with BackgroundServer(create_app(planner, ServerLimits())) as url, httpx.Client(timeout=120) as client:
        r = client.post(f"{url}/sessions", json={"goal": base64.b64encode(png(frames[0])).decode(), "seed": 5})
        assert r.status_code == 200, r.text
        sid = r.json()["session"]
        r = client.post(f"{url}/sessions/{sid}/step", content=png(frames[1]), headers={"content-type": "image/png"})
        assert r.status_code == 200, r.text
    want = planner.plan_images(np.repeat(frames[1][None, None], planner.context, axis=1), frames[0][None],
                               step_key(5, 0)[None])
    np.testing.assert_allclose(np.asarray(r.json()["actions"]), want.actions[0], atol=1e-5)


def test_compare_puts_two_models_side_by_side_only_on_the_same_windows(nwm_setup, nwm_eval, tmp_path, capsys):
    """``compare``: NWM's eval beside a flow model's (a tiny CDiT-DH on the same latents) as Table 1's rows;
    an eval on other windows (another --stride) is refused, naming the mode and both window counts."""
    from rae_nwm_jax.model.store import save_world_model
    from rae_nwm_jax.model.world_model import WorldModelConfig

    from helpers import random_variables

    cfg = WorldModelConfig(in_dim=4, grid=4, hidden=32, depth=1, heads=2, context=4, head_hidden=32, head_depth=1,
                           head_heads=2, fourier_dim=8)
    save_world_model(tmp_path / "flow", cfg, random_variables(cfg))
    common = ["--data", str(nwm_setup / "data"), "--dataset", "recon", "--cache", str(nwm_setup / "cache"), *EVAL]
    ev = {"nwm": nwm_eval}
    for name, stride in (("flow", "5"), ("other", "3")):
        ev[name] = tmp_path / f"ev_{name}"
        assert main(["eval", "--checkpoint", str(tmp_path / "flow"), *common, "--stride", stride, "--out",
                     str(ev[name])]) == 0
    capsys.readouterr()
    assert main(["compare", str(ev["flow"]), str(ev["nwm"]), "--names", "RAE-NWM", "NWM", "--out",
                 str(tmp_path / "cmp")]) == 0
    table = json.loads((tmp_path / "cmp" / "compare.json").read_text())["table"]
    for name in ("flow", "nwm"):
        want = json.loads((ev[name] / "open_loop.json").read_text())["direct"]["4"]["dino"]["mean"]
        assert table["RAE-NWM" if name == "flow" else "NWM"]["dino 1s"] == want
    assert "| NWM |" in (tmp_path / "cmp" / "compare.md").read_text()
    capsys.readouterr()
    assert main(["compare", str(ev["flow"]), str(ev["other"]), "--out", str(tmp_path / "cmp2")]) == 2
    err = capsys.readouterr().err
    assert "the runs scored different windows" in err and "direct 4" in err


def test_load_world_model_tells_an_nwm_checkpoint_file_by_its_keys(tmp_path):
    """A ``.pth.tar`` of NWM's CDiT (CDiT-S/2 width, so its heads come from NWM's sizes) loads as the NWM
    family with its diffusion sampler, straight from the file (converted in memory)."""
    torch = pytest.importorskip("torch")
    from rae_nwm_reference.nwm_cdit import TorchNWMCDiT, randomize_

    from rae_nwm_jax.api import load_world_model
    from rae_nwm_jax.convert.torch_nwm import is_nwm_checkpoint

    ref = randomize_(TorchNWMCDiT(input_size=4, context_size=1, hidden_size=384, depth=1, num_heads=6))
    torch.save({"model": ref.state_dict(), "ema": ref.state_dict()}, tmp_path / "nwm.pth.tar")
    torch.save({"weights": torch.zeros(3)}, tmp_path / "other.pt")
    assert is_nwm_checkpoint(tmp_path / "nwm.pth.tar") and not is_nwm_checkpoint(tmp_path / "other.pt")
    # The RAE-NWM authors' CDiT-DH has the same embedder names but SwiGLU blocks: not NWM's.
    raenwm_keys = {"y_embedder.x_emb.mlp.0.weight": torch.zeros(2, 2), "blocks.0.mlp.w12.weight": torch.zeros(2, 2)}
    torch.save({"ema": raenwm_keys}, tmp_path / "raenwm.pth.tar")
    assert not is_nwm_checkpoint(tmp_path / "raenwm.pth.tar")
    wm = load_world_model(tmp_path / "nwm.pth.tar")
    assert wm.family == "nwm" and (wm.cfg.hidden, wm.cfg.heads, wm.cfg.context) == (384, 6, 1)
    assert wm.sampler_for().method == "ddpm" and "NWM PyTorch checkpoint" in wm.source


def test_the_notebook_evaluates_an_nwm_checkpoint(nwm_setup, tmp_path, monkeypatch):
    """notebooks/evaluate_checkpoint.ipynb on the NWM workdir with its SD-VAE as encoder and decoder: every
    cell runs (``eval`` and ``plan`` through their runners, the rollout strip decoded with the VAE, the
    gate section saying NWM has no gate)."""
    nbformat = pytest.importorskip("nbformat")
    nbclient = pytest.importorskip("nbclient")
    pytest.importorskip("ipykernel")
    from pathlib import Path

    root = Path(__file__).parents[1]
    env = {"RAE_NWM_CHECKPOINT": nwm_setup / "wd", "RAE_NWM_DATA": nwm_setup / "data", "RAE_NWM_CACHE": nwm_setup / "cache",
           "RAE_NWM_ENCODER": nwm_setup / "vae", "RAE_NWM_DECODER": nwm_setup / "vae", "RAE_NWM_OUT": tmp_path / "nb",
           "RAE_NWM_HORIZONS": "4", "RAE_NWM_ROLLOUT": "4", "RAE_NWM_WINDOW_FRAMES": "4", "RAE_NWM_SAMPLER_STEPS": "3",
           "RAE_NWM_CEM_SAMPLES": "8",
           "RAE_NWM_PLAN_HORIZON": "4", "RAE_NWM_PLAN_PROBLEMS": "2"}
    for k, v in env.items():
        monkeypatch.setenv(k, str(v))
    nb = nbformat.read(root / "notebooks" / "evaluate_checkpoint.ipynb", as_version=4)
    nbclient.NotebookClient(nb, timeout=600, kernel_name="python3", resources={"metadata": {"path": str(root)}}).execute()
    errors = [o for c in nb.cells for o in c.get("outputs", []) if o.get("output_type") == "error"]
    assert not errors, errors
    text = "".join(o.get("text", "") for c in nb.cells for o in c.get("outputs", []))
    assert "no learned gate" in text and "nwm" in text
    saved = json.loads((tmp_path / "nb" / "notebook_results.json").read_text())
    assert saved["gate"] is None and saved["open_loop"]["direct"]["4"]["dino"]["n"] > 0
    # Its planning is `rae-nwm plan`'s (run_plan): CEM with NWM's DDPM on the latent cache.
    plan = json.loads((tmp_path / "nb" / "planning" / "plan_metrics.json").read_text())
    assert plan["sampler"] == "ddpm" and plan["sampler_steps"] == 3 and plan["problems"] == 2
