"""The ``rae-nwm`` command line. Thin: each subcommand parses its flags and calls one function.

Heavy imports happen inside the handlers so ``rae-nwm --help`` stays fast.
"""

from __future__ import annotations

import argparse
import sys


from rae_nwm_jax.errors import InputError

TRUST_HELP = ("open a PyTorch checkpoint with the full unpickler, which runs any code the file carries; "
              "by default only tensors and plain containers are read")


def _add_trust(p):
    p.add_argument("--trust-checkpoint", action="store_true", help=TRUST_HELP)


def _count(text: str) -> int:
    """argparse type for sizes and counts: an integer >= 1 (argparse reports anything else, exit 2)."""
    value = int(text)
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be >= 1, got {value}")
    return value


def _out_dir(text: str) -> str:
    """argparse type for an output folder: refused up front if a file is in the way."""
    from pathlib import Path

    if Path(text).exists() and not Path(text).is_dir():
        raise argparse.ArgumentTypeError(f"{text} exists and is not a folder")
    return text


def _out_file(text: str) -> str:
    """argparse type for an output file: refused up front if it is a folder or its folder is missing."""
    from pathlib import Path

    path = Path(text)
    if path.is_dir():
        raise argparse.ArgumentTypeError(f"{text} is a folder; name the output file")
    if not path.absolute().parent.is_dir():
        raise argparse.ArgumentTypeError(f"the folder {path.absolute().parent} does not exist")
    return text


def _add_params(sub):
    p = sub.add_parser("params", help="print the parameter count of a world-model config")
    p.add_argument("--config", default="rae_nwm_b", help="config name in configs/ or a path")

    def run(a):
        from rae_nwm_jax.model.world_model import print_param_count

        print_param_count(a.config)

    p.set_defaults(func=run)


def _add_convert_dinov2(conv):
    p = conv.add_parser("dinov2", help="Hugging Face DINOv2 folder -> Flax encoder folder (orbax + config.json)")
    p.add_argument("src", help="local HF folder (config.json + model.safetensors or pytorch_model.bin)")
    p.add_argument("out", type=_out_dir, help="output folder")
    p.add_argument("--stats", default=None, help="RAE latent statistics (stat.pt or .npz with mean, var) to bundle")

    def run(a):
        from rae_nwm_jax.convert.hf_dinov2 import convert_dinov2

        print(convert_dinov2(a.src, a.out, stats=a.stats))

    p.set_defaults(func=run)


def _add_convert_rae_decoder(conv):
    p = conv.add_parser("rae-decoder", help="RAE decoder model.pt (PyTorch state_dict) -> Flax decoder folder")
    p.add_argument("src", help="decoder state_dict (model.pt)")
    p.add_argument("out", type=_out_dir, help="output folder (config.json + orbax variables/)")
    p.add_argument("--config", default=None, help="decoder_config.json (HF ViTMAEConfig); default: released ViT-XL")
    p.add_argument("--stats", default=None, help="RAE latent statistics stat.pt {mean, var} used to un-normalise")
    _add_trust(p)

    def run(a):
        from rae_nwm_jax.convert.torch_rae_decoder import convert_rae_decoder_to_dir

        conv_ = convert_rae_decoder_to_dir(a.src, a.out, config_json=a.config, stats=a.stats,
                                           trust=a.trust_checkpoint)
        print(f"{a.out}: {conv_.cfg}")
        for note in conv_.notes:
            print(f"note: {note}")

    p.set_defaults(func=run)


def _add_convert_raenwm(conv):
    p = conv.add_parser("raenwm", help="the authors' PyTorch CDiT-DH checkpoint -> world-model folder")
    p.add_argument("src", help="training checkpoint (*.pth.tar: model, ema, args, ...) or a bare state_dict")
    p.add_argument("out", type=_out_dir, help="output folder (config.json + orbax variables/)")
    p.add_argument("--weights", choices=("ema", "model"), default=None, help="which weights (default: ema if present)")
    p.add_argument("--heads", type=_count, default=None, help="backbone heads when the file does not record them")
    _add_trust(p)
    p.add_argument("--head-heads", type=_count, default=None, help="DDT-head heads when the file does not record them")

    def run(a):
        from rae_nwm_jax.convert.torch_raenwm import convert_raenwm_to_dir

        conv_ = convert_raenwm_to_dir(a.src, a.out, weights=a.weights, heads=a.heads, head_heads=a.head_heads,
                                      trust=a.trust_checkpoint)
        print(f"{a.out}: converted {a.src}")
        for note in conv_.notes:
            print(f"note: {note}")

    p.set_defaults(func=run)


# Each entry adds one `rae-nwm convert <what>` sub-subcommand.
_CONVERT_BUILDERS = [
    _add_convert_dinov2,
    _add_convert_rae_decoder,
    _add_convert_raenwm,
]


def _command_group(name: str, help: str, dest: str, builders: list):
    """A builder for ``rae-nwm <name> <sub>``: each of ``builders`` adds one ``<sub>``."""

    def add_group(sub):
        group = sub.add_parser(name, help=help).add_subparsers(dest=dest, required=True)
        for add in builders:
            add(group)

    return add_group


_add_convert = _command_group("convert", "convert outside checkpoints into this package's format", "what",
                              _CONVERT_BUILDERS)


def _add_encode(sub):
    p = sub.add_parser("encode", help="encode images into DINOv2 tokens and save them as .npy")
    p.add_argument("encoder_dir", help="converted encoder folder or Hugging Face DINOv2 folder")
    p.add_argument("images", nargs="+", help="RGB image files")
    p.add_argument("--out", required=True, type=_out_file, help="output .npy: [N, L, D] (rae), [N, 1+R+L, D] (hf) or [N, D] (cls)")
    p.add_argument("--mode", choices=("rae", "hf", "cls"), default="rae")
    p.add_argument("--stats", default=None, help="RAE latent statistics (stat.pt or .npz); rae mode only")
    p.add_argument("--no-resize", action="store_true", help="keep each image's size (must be a multiple of 14)")
    p.add_argument("--batch-size", type=_count, default=16)

    def run(a):
        import numpy as np

        from rae_nwm_jax.encoders.dinov2 import Encoder, encode_image_files

        if a.stats and a.mode != "rae":
            raise InputError(f"--stats normalizes rae tokens; it cannot be used with --mode {a.mode}")
        encoder = Encoder.load(a.encoder_dir, stats=a.stats, image_size=None if a.no_resize else 224)
        tokens = encode_image_files(encoder, a.images, mode=a.mode, batch_size=a.batch_size)
        with open(a.out, "wb") as f:  # np.save(path) would append ".npy" to another suffix
            np.save(f, tokens)
        print(f"{a.out}: {tokens.shape} {tokens.dtype}")

    p.set_defaults(func=run)


def _add_decode(sub):
    p = sub.add_parser("decode", help="decode (normalised) DINOv2 tokens .npy into PNG images with the RAE decoder")
    p.add_argument("decoder_dir", help="folder written by `rae-nwm convert rae-decoder`")
    p.add_argument("tokens", help=".npy of tokens [N, L, D] (or [L, D])")
    p.add_argument("--out", required=True, type=_out_dir, help="output folder for 00000.png, 00001.png, ...")
    p.add_argument("--batch-size", type=_count, default=8)

    def run(a):
        from rae_nwm_jax.encoders.rae_decoder import decode_token_file

        paths = decode_token_file(a.decoder_dir, a.tokens, a.out, batch_size=a.batch_size)
        print(f"{a.out}: wrote {len(paths)} images")

    p.set_defaults(func=run)


def _add_collect_miniworld(col):
    p = col.add_parser("miniworld", help="drive an exploring agent in MiniWorld and write NWM-format trajectories")
    p.add_argument("--out", required=True, type=_out_dir, help="data root: writes <out>/miniworld/<traj>/ and <out>/data_splits/")
    p.add_argument("--env", default="OneRoom", help="MiniWorld environment, e.g. OneRoom, FourRooms, Maze")
    p.add_argument("--trajectories", type=_count, default=10)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--steps", type=_count, default=200, help="frames per trajectory (4 Hz equivalent)")
    p.add_argument("--width", type=_count, default=320)
    p.add_argument("--height", type=_count, default=240)

    def run(a):
        from rae_nwm_jax.data.miniworld import collect

        names = collect(a.out, a.env, a.trajectories, a.seed, a.steps, a.width, a.height)
        print(f"{a.out}/miniworld: wrote {len(names)} trajectories of {a.steps} frames")

    p.set_defaults(func=run)


# Each entry adds one `rae-nwm collect <source>` sub-subcommand.
_COLLECT_BUILDERS = [
    _add_collect_miniworld,
]


_add_collect = _command_group("collect", "collect navigation trajectories in the NWM format from a simulator",
                              "source", _COLLECT_BUILDERS)


def _add_cache_tokens(sub):
    p = sub.add_parser("cache-tokens", help="encode every frame of an NWM-format data root once into a token cache")
    p.add_argument("--data", required=True, help="data root holding <dataset>/<traj>/{t}.jpg")
    p.add_argument("--encoder", required=True, help="converted encoder folder or Hugging Face DINOv2 folder")
    p.add_argument("--out", required=True, type=_out_dir, help="cache directory (resumes if it already holds a partial cache)")
    p.add_argument("--stats", default=None, help="RAE latent statistics (stat.pt or .npz) to normalize tokens")
    p.add_argument("--datasets", nargs="+", default=None, help="dataset folders (default: all under --data)")
    p.add_argument("--dtype", choices=("bfloat16", "float16", "float32"), default="bfloat16")
    p.add_argument("--batch", type=_count, default=32, help="frames per encoder call")
    p.add_argument("--image-size", type=_count, default=224)
    p.add_argument("--on-bad-input", choices=("error", "skip"), default="error",
                   help="stop at the first defective trajectory, or skip it and report the count at the end")

    def run(a):
        from rae_nwm_jax.data import token_cache
        from rae_nwm_jax.encoders.dinov2 import Encoder

        encoder = Encoder.load(a.encoder, stats=a.stats, image_size=a.image_size)
        log = token_cache.cache_tokens(
            a.data, a.out, encoder.encode, encoder_id=token_cache.encoder_identity(a.encoder, a.stats),
            datasets=a.datasets, image_size=a.image_size, dtype=a.dtype, batch_size=a.batch,
            policy=a.on_bad_input,
        )
        if log.total:
            print(log.report())
        print(f"{a.out}: token cache complete ({log.total} trajectories skipped)")

    p.set_defaults(func=run)


def _add_export_raenwm(exp):
    q = exp.add_parser("raenwm", help="world-model folder -> PyTorch state_dict in the reference layout")
    q.add_argument("ckpt_dir", help="`convert raenwm` folder, or a training workdir / checkpoints/<step> (newest step)")
    q.add_argument("out", type=_out_file, help="output .pt (torch.save of the state_dict)")
    q.add_argument("--weights", choices=("ema", "model"), default="ema", help="training checkpoints: EMA or raw params")
    _add_trust(q)

    def run(a):
        from rae_nwm_jax.api import load_world_model
        from rae_nwm_jax.convert.torch_raenwm import export_raenwm

        wm = load_world_model(a.ckpt_dir, weights=a.weights, trust_checkpoint=a.trust_checkpoint)
        print(f"wrote {export_raenwm(wm.cfg, wm.variables, a.out)}")

    q.set_defaults(func=run)


_add_export = _command_group("export", "export this package's checkpoints to outside formats", "what",
                             [_add_export_raenwm])


def _add_probe(sub):
    p = sub.add_parser("probe", help="linear dynamics probe on cached tokens: R^2 vs horizon k, with controls")
    p.add_argument("--cache", required=True, help="token cache written by `rae-nwm cache-tokens`")
    p.add_argument("--data", required=True, help="NWM-format data root (for the poses and splits)")
    p.add_argument("--dataset", required=True, help="dataset folder, e.g. recon")
    p.add_argument("--out", required=True, type=_out_dir, help="output directory for probe_r2.{json,md,png}")
    p.add_argument("--ks", type=_count, nargs="+", default=[1, 2, 4, 8, 16], help="horizons k in frames")
    p.add_argument("--controls", nargs="+", default=["tokens", "spatial_shuffle", "action_shuffle"],
                   choices=("tokens", "spatial_shuffle", "action_shuffle"))
    p.add_argument("--split-root", default=None, help="data_splits folder (default: found beside --data)")
    p.add_argument("--spacing", type=float, default=None, help="metric_waypoint_spacing (m) override")
    p.add_argument("--epochs", type=_count, default=5)
    p.add_argument("--batch", type=_count, default=256)
    p.add_argument("--lr", type=float, default=1e-3)
    p.add_argument("--weight-decay", type=float, default=1e-4)
    p.add_argument("--no-a-bias", action="store_true", help="bias-free A (the paper's text) instead of the reference's")
    p.add_argument("--seed", type=int, default=0)

    def run(a):
        from rae_nwm_jax.eval.probe import ProbeConfig, run_probe

        cfg = ProbeConfig(epochs=a.epochs, batch_size=a.batch, lr=a.lr, weight_decay=a.weight_decay,
                          a_bias=not a.no_a_bias)
        paths = run_probe(a.cache, a.data, a.dataset, a.ks, a.out, cfg=cfg, controls=a.controls,
                          split_root=a.split_root, spacing=a.spacing, seed=a.seed)
        print(open(paths["md"]).read())
        print("wrote " + ", ".join(paths.values()))

    p.set_defaults(func=run)


def _add_plan(sub):
    p = sub.add_parser("plan", help="CEM planning evaluation on a split of cached tokens: ATE / RPE table")
    p.add_argument("--checkpoint", required=True,
                   help="converted world-model folder, training workdir, or the authors' .pth.tar")
    _add_trust(p)
    p.add_argument("--weights", default="ema", help="ema | params (workdir) | model (PyTorch checkpoint)")
    p.add_argument("--cache", required=True, help="token cache written by `rae-nwm cache-tokens`")
    p.add_argument("--data", required=True, help="NWM-format data root (for the poses and splits)")
    p.add_argument("--dataset", required=True, help="dataset folder, e.g. recon")
    p.add_argument("--out", required=True, type=_out_dir, help="output directory for plan_metrics.{json,md}")
    p.add_argument("--split", default="test")
    p.add_argument("--split-root", default=None, help="data_splits folder (default: found beside --data)")
    p.add_argument("--spacing", type=float, default=None, help="metric_waypoint_spacing (m) override")
    p.add_argument("--prior", default=None, help="CEM prior name (default: the dataset's, else 'default')")
    p.add_argument("--traj-sampler", choices=("curve", "line"), default="curve")
    p.add_argument("--samples", type=_count, default=120)
    p.add_argument("--elites", type=_count, default=3)
    p.add_argument("--opt-steps", type=_count, default=1)
    p.add_argument("--horizon", type=_count, default=8, help="frames to the goal")
    p.add_argument("--stride", type=_count, default=1, help="frames per world-model step")
    p.add_argument("--repeats", type=_count, default=1, help="rollouts averaged per candidate")
    p.add_argument("--sampler-steps", type=_count, default=49, help="Euler steps per prediction (49 = reference)")
    p.add_argument("--every", type=_count, default=8, help="frames between planning starts")
    p.add_argument("--batch", type=_count, default=8, help="planning problems per compiled call")
    p.add_argument("--max-problems", type=_count, default=None)
    p.add_argument("--seed", type=int, default=0)

    def run(a):
        import dataclasses

        import jax

        from rae_nwm_jax.api import load_world_model
        from rae_nwm_jax.data.nwm_format import spacing_for
        from rae_nwm_jax.eval.open_loop import planning_baselines
        from rae_nwm_jax.eval.probe import load_token_split
        from rae_nwm_jax.eval.trajectory_metrics import evaluate_planning, summarize, write_planning_report
        from rae_nwm_jax.flow.samplers import SamplerConfig
        from rae_nwm_jax.planning import CEMConfig, PRIORS, WorldModelRollout, get_prior

        wm = load_world_model(a.checkpoint, weights=a.weights, trust_checkpoint=a.trust_checkpoint)
        cfg = CEMConfig(num_samples=a.samples, horizon=a.horizon, num_elites=a.elites, opt_steps=a.opt_steps,
                        sampler=a.traj_sampler, rollout_stride=a.stride, num_repeat_eval=a.repeats)
        prior = get_prior(a.prior or (a.dataset if a.dataset in PRIORS else "default"))
        trajs = load_token_split(a.cache, a.data, a.dataset, a.split, split_root=a.split_root)
        spacing = spacing_for(a.dataset, a.spacing)
        per = evaluate_planning(
            wm.variables, trajs, spacing,
            rollout_fn=WorldModelRollout(wm.apply_fn, SamplerConfig(num_steps=a.sampler_steps)),
            cfg=cfg, prior=prior.arrays(cfg.num_control_points), key=jax.random.key(a.seed),
            context=wm.cfg.context, every=a.every, batch_size=a.batch, max_problems=a.max_problems)
        rows = {a.dataset: summarize(per)}
        base = planning_baselines(trajs, spacing, cfg, prior, jax.random.key(a.seed + 1),
                                  context=wm.cfg.context, every=a.every, max_problems=a.max_problems)
        rows.update({f"{a.dataset} {name}": {**summarize(v), "score": float("nan")} for name, v in base.items()})
        paths = write_planning_report(rows, a.out, meta={"problems": len(per["ate"]), "cem": dataclasses.asdict(cfg)})
        print(open(paths["md"]).read())
        print("wrote " + ", ".join(paths.values()))

    p.set_defaults(func=run)


def _add_train(sub):
    p = sub.add_parser("train", help="train (or resume) a world model from a config; multi-host aware")
    p.add_argument("--config", required=True, help="config name in configs/ (e.g. rae_nwm_b, tiny_cpu) or a path")
    p.add_argument("--workdir", default=None, type=_out_dir, help="checkpoints + metrics (default: runs/<config>); resumes if present")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="override a config entry, e.g. --set train.lr=2e-4 --set mesh.fsdp=2 (repeatable)")

    def run(a):
        import logging
        import os

        from rae_nwm_jax.train.distributed import maybe_initialize_distributed

        dist = maybe_initialize_distributed()  # before anything touches the devices
        from pathlib import Path

        from rae_nwm_jax.configs import load_config
        from rae_nwm_jax.train.loop import apply_overrides, train

        logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
        config = apply_overrides(load_config(a.config), a.overrides)
        workdir = a.workdir or os.path.join("runs", os.path.splitext(os.path.basename(a.config))[0])
        logging.getLogger("rae_nwm_jax").info("distributed: %s; workdir %s", dist, workdir)
        out = train(config, workdir)
        if out["status"] == "nonfinite":
            good = sorted(int(p.name) for p in Path(workdir, "checkpoints").glob("*") if p.name.isdigit())
            where = (f"{workdir}/checkpoints/{good[-1]} is the last good state" if good
                     else "no checkpoint was written before it")  # fmt: skip
            raise InputError(f"stopped at step {out['step'] + 1}: non-finite loss or gradient; {where} "
                             "(lower train.lr, or look for NaN/inf in the data)")
        print(f"{workdir}: {out['status']} at step {out['step']}")

    p.set_defaults(func=run)


def _add_eval(sub):
    p = sub.add_parser("eval", help="open-loop prediction: DINO distance per horizon (direct and rollout) vs copy-last-frame")
    p.add_argument("--checkpoint", required=True, help="world model: converted folder, training workdir or .pth.tar")
    _add_trust(p)
    p.add_argument("--data", required=True, help="NWM-format data root (poses, splits, frames)")
    p.add_argument("--dataset", required=True, help="dataset folder, e.g. recon")
    p.add_argument("--out", required=True, type=_out_dir, help="output directory: open_loop.{json,md} and PNG curves")
    p.add_argument("--cache", default=None, help="token cache (`rae-nwm cache-tokens`); else frames are encoded with --encoder")
    p.add_argument("--encoder", default=None, help="encoder folder: tokens without --cache, and re-encoding with --decoder")
    p.add_argument("--stats", default=None, help="RAE latent statistics for --encoder")
    p.add_argument("--decoder", default=None, help="RAE decoder folder: adds DINO distance of decoded, re-encoded frames")
    p.add_argument("--pixel-weights", default=None,
                   help="folder with torch/hub/checkpoints/*.pth and dreamsim/ (see eval.pixel_metrics); needs --decoder")
    p.add_argument("--pixel-metrics", nargs="+", default=["lpips", "dreamsim", "fid"])
    p.add_argument("--horizons", type=_count, nargs="+", default=[4, 8, 16, 32, 64], help="direct horizons, frames at 4 fps")
    p.add_argument("--rollouts", type=_count, nargs="+", default=[64, 128], help="sequential rollout lengths, frames")
    p.add_argument("--sampler", choices=("euler", "heun", "dino_reg"), default="euler")
    p.add_argument("--steps", type=_count, default=49, help="sampler steps per prediction (49 = reference)")
    p.add_argument("--stride", type=_count, default=16, help="frames between evaluation windows")
    p.add_argument("--max-windows", type=_count, default=256, help="windows per horizon")
    p.add_argument("--batch", type=_count, default=8)
    p.add_argument("--split", default="test")
    p.add_argument("--split-root", default=None)
    p.add_argument("--seed", type=int, default=0)

    def run(a):
        import jax

        from rae_nwm_jax.api import load_world_model
        from rae_nwm_jax.eval import open_loop as ol
        from rae_nwm_jax.flow.samplers import SamplerConfig

        if a.cache is None and a.encoder is None:
            raise InputError("pass --cache (a token cache) or --encoder (to encode the frames)")
        if a.decoder and not a.encoder:
            raise InputError("--decoder needs --encoder to re-encode the decoded frames")
        if a.pixel_weights and not a.decoder:
            raise InputError("--pixel-weights needs --decoder (pixel metrics compare decoded frames)")
        encoder = decode_fn = None
        if a.encoder:
            from rae_nwm_jax.encoders.dinov2 import Encoder

            encoder = Encoder.load(a.encoder, stats=a.stats)
        if a.decoder:
            from rae_nwm_jax.encoders.rae_decoder import decode, load_rae_decoder

            dec_cfg, dec_vars = load_rae_decoder(a.decoder)
            decode_fn = lambda z: decode(dec_cfg, dec_vars, z)  # noqa: E731
        image_metrics = feature_fns = None
        if a.pixel_weights:
            from rae_nwm_jax.eval.pixel_metrics import load_metrics

            image_metrics, feature_fns = load_metrics(a.pixel_weights, a.pixel_metrics)
        wm = load_world_model(a.checkpoint, trust_checkpoint=a.trust_checkpoint)
        trajs = ol.load_trajectories(a.data, a.dataset, a.split, cache=a.cache,
                                     encode_fn=encoder.encode if encoder else None, split_root=a.split_root)
        cfg = ol.PredictionConfig(horizons=tuple(a.horizons), rollout_lengths=tuple(a.rollouts),
                                  context=wm.cfg.context, stride=a.stride, max_windows=a.max_windows,
                                  batch_size=a.batch, sampler=SamplerConfig(a.sampler, a.steps))
        res = ol.evaluate_prediction(wm.apply_fn, wm.variables, trajs, jax.random.key(a.seed), cfg,
                                     decode_fn=decode_fn, encode_fn=encoder.encode if encoder else None,
                                     image_metrics=image_metrics, feature_fns=feature_fns)
        rows = ol.prediction_rows(res)
        if not rows:
            raise InputError("no horizon fits the test trajectories: " + "; ".join(res["skipped"]))
        js, md = ol.write_results(res, rows, a.out, "open_loop",
                                  f"Open-loop prediction, {a.dataset} {a.split} (DINO distance, token space)")
        pngs = ol.plot_prediction(res, a.out)
        print(md.read_text())
        for s in res["skipped"]:
            print(f"skipped: {s}")
        print(f"wrote {js}, {md} and {len(pngs)} plots")

    p.set_defaults(func=run)


def _add_navigate(sub):
    p = sub.add_parser("navigate", help="closed-loop image-goal navigation in MiniWorld: SR / SPL of CEM vs baselines")
    p.add_argument("--checkpoint", required=True, help="world model: converted folder, training workdir or .pth.tar")
    _add_trust(p)
    p.add_argument("--encoder", required=True, help="encoder folder (the one the world model's tokens came from)")
    p.add_argument("--stats", default=None, help="RAE latent statistics for --encoder")
    p.add_argument("--out", required=True, type=_out_dir, help="output directory: navigation.{json,md}")
    p.add_argument("--env", default="OneRoom", help="MiniWorld environment")
    p.add_argument("--episodes", type=_count, default=10)
    p.add_argument("--seed", type=int, default=10_000, help="first layout seed (keep clear of the collection's)")
    p.add_argument("--max-steps", type=_count, default=40)
    p.add_argument("--min-goal-dist", type=float, default=2.0)
    p.add_argument("--max-goal-dist", type=float, default=5.0)
    p.add_argument("--stop-distance", type=float, default=0.1, help="stop when DINO(view, goal image) <= this")
    p.add_argument("--policies", nargs="+", choices=("cem", "random", "greedy"), default=["cem", "random", "greedy"])
    p.add_argument("--prior", default="default", help="CEM prior name (planning.trajectory_samplers.PRIORS)")
    p.add_argument("--samples", type=_count, default=120)
    p.add_argument("--elites", type=_count, default=3)
    p.add_argument("--opt-steps", type=_count, default=1)
    p.add_argument("--horizon", type=_count, default=8)
    p.add_argument("--steps", type=_count, default=49, help="sampler steps per prediction (49 = reference)")
    p.add_argument("--image-size", type=_count, default=224)
    p.add_argument("--width", type=_count, default=320)
    p.add_argument("--height", type=_count, default=240)

    def run(a):
        import jax

        from rae_nwm_jax.api import load_world_model
        from rae_nwm_jax.encoders.dinov2 import Encoder
        from rae_nwm_jax.eval import navigation as nav
        from rae_nwm_jax.flow.samplers import SamplerConfig
        from rae_nwm_jax.planning.cem import CEMConfig, WorldModelRollout
        from rae_nwm_jax.planning.trajectory_samplers import get_prior

        cfg = nav.NavConfig(env=a.env, episodes=a.episodes, seed=a.seed, max_steps=a.max_steps,
                            min_goal_dist=a.min_goal_dist, max_goal_dist=a.max_goal_dist,
                            stop_distance=a.stop_distance, width=a.width, height=a.height, image_size=a.image_size)
        encoder = Encoder.load(a.encoder, stats=a.stats, image_size=a.image_size)
        cem = CEMConfig(num_samples=a.samples, horizon=a.horizon, num_elites=a.elites, opt_steps=a.opt_steps)
        prior = get_prior(a.prior)
        policies = {}
        if "cem" in a.policies:
            wm = load_world_model(a.checkpoint, trust_checkpoint=a.trust_checkpoint)
            cfg = nav.NavConfig(**{**cfg.__dict__, "context": wm.cfg.context})
            policies["cem"] = nav.cem_policy(WorldModelRollout(wm.apply_fn, SamplerConfig(num_steps=a.steps)),
                                             wm.variables, cem, prior, cfg.spacing)
        if "random" in a.policies:
            policies["random"] = nav.random_policy(prior, cem.horizon, cfg.spacing, cem.num_control_points)
        if "greedy" in a.policies:
            policies["greedy"] = nav.greedy_policy(cfg.greedy_step, cfg.greedy_turn)
        report = nav.navigate(encoder.encode, cfg, jax.random.key(a.seed), policies=policies)
        js, md = nav.write_report(report, a.out)
        print(md.read_text())
        print(f"wrote {js} and {md}")

    p.set_defaults(func=run)


def _add_demo(sub):
    p = sub.add_parser("demo", help="the whole system end to end on the embedded MiniWorld default (CPU, no downloads)")
    p.add_argument("--out", default="demo_out", type=_out_dir, help="output directory (re-running resumes here)")
    p.add_argument("--encoder", default=None,
                   help="converted or Hugging Face DINOv2 folder (default: a randomly initialised small DINOv2)")
    p.add_argument("--config", default="demo", help="config name in configs/ or a path (default: demo)")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="override a config entry, e.g. --set demo.trajectories=8 (repeatable)")

    def run(a):
        import logging

        from rae_nwm_jax.demo import run_demo

        logging.basicConfig(level=logging.WARNING)
        run_demo(a.out, encoder=a.encoder, config=a.config, overrides=a.overrides)

    p.set_defaults(func=run)


# Each entry adds one subcommand. Keep them in the order `rae-nwm --help` should list them.
_BUILDERS = [
    _add_demo,
    _add_params,
    _add_convert,
    _add_encode,
    _add_decode,
    _add_export,
    _add_collect,
    _add_cache_tokens,
    _add_plan,
    _add_eval,
    _add_navigate,
    _add_probe,
    _add_train,
]


def build_parser() -> argparse.ArgumentParser:
    from rae_nwm_jax import kernels

    parser = argparse.ArgumentParser(prog="rae-nwm", description=__doc__.splitlines()[0])
    parser.add_argument("--kernels", choices=kernels.KERNELS, default=None,
                        help=f"kernels for the model's layers (default ${kernels.ENV}, else xla): blas = "
                             "MKL/OpenBLAS on a CPU for float32, cudnn = fused attention on a GPU for bf16")  # fmt: skip
    sub = parser.add_subparsers(dest="command", required=True)
    for add in _BUILDERS:
        add(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    from rae_nwm_jax import kernels

    args = build_parser().parse_args(argv)
    try:
        with kernels.use(args.kernels or kernels.current()):
            args.func(args)
    except InputError as e:
        # The project's own input-error types (errors.py) name the file/key at fault; anything
        # else is a bug and shows its traceback.
        print(f"rae-nwm {args.command}: error: {e}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
