"""The ``rae-nwm`` command line: flags in, one runner call, its text out.

Every command is a job dataclass and a runner in ``rae_nwm_jax.runners`` (the demo's in
``rae_nwm_jax.demo.command``, beside the demo that composes the runners); its flags, defaults and
help come from the dataclass fields (``rae_nwm_jax.options``), so nothing here restates a default.
Only the chosen command's module is imported, so ``rae-nwm --help`` stays fast. Exit code 2 is for
what the user must change: the project's own input errors (``rae_nwm_jax.errors.InputError``,
argparse's usage errors), a folder another job holds, a full disk; anything else is a bug and shows
its traceback.
"""

from __future__ import annotations

import argparse
import importlib
import os
import sys

from rae_nwm_jax.errors import InputError
from rae_nwm_jax.kernels import KERNELS  # imports no jax
from rae_nwm_jax.precision import PRECISIONS  # imports no jax

# name -> (runner module, job class, runner function, help); "group sub" names a sub-subcommand. A module
# is one of rae_nwm_jax.runners unless its name is a full dotted path.
COMMANDS = {
    "demo": ("rae_nwm_jax.demo.command", "DemoJob", "run_demo_job",
             "the whole system end to end on the embedded MiniWorld default (CPU, no downloads)"),
    "params": ("convert", "ParamsJob", "run_params", "print the parameter count of a world-model config"),
    "plan-memory": ("memory", "PlanMemoryJob", "run_plan_memory",
                    "memory per chip of a config's train step on a data / FSDP mesh (XLA's analysis, no allocation)"),
    "convert dinov2": ("convert", "ConvertDinov2Job", "run_convert_dinov2",
                       "Hugging Face DINOv2 folder -> Flax encoder folder (orbax + config.json)"),
    "convert rae-decoder": ("convert", "ConvertDecoderJob", "run_convert_decoder",
                            "RAE decoder model.pt (PyTorch state_dict) -> Flax decoder folder"),
    "convert raenwm": ("convert", "ConvertRaenwmJob", "run_convert_raenwm",
                       "the authors' PyTorch CDiT-DH checkpoint -> world-model folder"),
    "convert nwm": ("convert", "ConvertNwmJob", "run_convert_nwm",
                    "NWM's PyTorch CDiT checkpoint (the paper's baseline) -> world-model folder"),
    "convert sd-vae": ("convert", "ConvertSdVaeJob", "run_convert_sd_vae",
                       "diffusers AutoencoderKL folder (NWM's SD-VAE) -> Flax folder (cache-tokens --encoder, eval --decoder)"),
    "encode": ("data", "EncodeJob", "run_encode", "encode images into DINOv2 tokens and save them as .npy"),
    "decode": ("data", "DecodeJob", "run_decode",
               "decode (normalised) DINOv2 tokens .npy into PNG images with the RAE decoder"),
    "export raenwm": ("convert", "ExportRaenwmJob", "run_export_raenwm",
                      "world-model folder -> PyTorch state_dict in the reference layout"),
    "collect miniworld": ("data", "CollectMiniworldJob", "run_collect_miniworld",
                          "drive an exploring agent in MiniWorld and write NWM-format trajectories"),
    "prepare recon": ("prepare", "PrepareReconJob", "run_prepare_recon",
                      "RECON HDF5 files -> NWM-format trajectories (as NoMaD's process_recon.py; resumable)"),
    "prepare rosbag": ("prepare", "PrepareRosbagJob", "run_prepare_rosbag",
                       "ROS1 / ROS2 bags -> NWM-format trajectories at 4 Hz, cut at stops (as NoMaD's process_bags.py)"),
    "split": ("prepare", "SplitJob", "run_split",
              "seeded trajectory-level train/test split files of a dataset (as NoMaD's data_split.py)"),
    "cache-tokens": ("data", "CacheTokensJob", "run_cache_tokens",
                     "encode every frame of an NWM-format data root once into a token cache"),
    "stats": ("data", "StatsJob", "run_stats",
              "RAE latent statistics (per-position, per-channel mean and variance) of an encoder on a data root's frames"),
    "fit-prior": ("prior", "FitPriorJob", "run_fit_prior",
                  "fit the CEM prior to a split's logged poses and write the prior .json that --prior takes"),
    "plan": ("evaluate", "PlanJob", "run_plan", "CEM planning evaluation on a split of cached tokens: ATE / RPE table"),
    "compare": ("evaluate", "CompareJob", "run_compare",
                "eval outputs side by side (Table 1's rows, e.g. RAE-NWM and NWM), refused unless on the same windows"),
    "serve": ("serve", "ServeJob", "run_serve",
              "HTTP planning server: sessions send views and get CEM actions; concurrent steps share one call"),
    "export planner": ("serve", "ExportPlannerJob", "run_export_planner",
                       "encoder + CEM planner -> a jax.export program runnable with only jax and numpy"),
    "train": ("train", "TrainJob", "run_train", "train or resume a world model from a config (sharded, multi-host)"),
    "distill": ("train", "DistillJob", "run_distill",
                "a few-step student of a world model (reflow) through the training loop; resumable"),
    "eval": ("evaluate", "EvalJob", "run_eval",
             "open-loop prediction: DINO distance per horizon (direct and rollout) vs copy-last-frame"),
    "navigate": ("navigate", "NavigateJob", "run_navigate",
                 "closed-loop image-goal navigation in MiniWorld: SR / SPL of CEM vs baselines"),
    "probe": ("probe", "ProbeJob", "run_probe",
              "linear dynamics probe (the authors' recipe): R^2 at k, test-time controls; tokens, DINOv2 CLS or pixels"),
}
GROUPS = {
    "convert": "convert outside checkpoints into this package's folders",
    "export": "export this package's checkpoints to outside formats",
    "collect": "collect navigation trajectories in the NWM format from a simulator",
    "prepare": "raw robot logs (RECON HDF5, ROS bags) -> NWM-format trajectories",
}


def _chosen(argv: list[str]) -> str | None:
    """The command named in ``argv`` ("plan", "convert raenwm", ...), skipping the global options."""
    words, skip = [], False
    for a in argv:
        if skip:
            skip = False
        elif a in ("--kernels", "--precision"):
            skip = True
        elif not a.startswith("-"):
            words.append(a)
    for n in (2, 1):
        if " ".join(words[:n]) in COMMANDS:
            return " ".join(words[:n])
    return None


def _module(name: str):
    return importlib.import_module(name if "." in name else f"rae_nwm_jax.runners.{name}")


def _job_class(name: str):
    module, job, _, _ = COMMANDS[name]
    return getattr(_module(module), job)


def build_parser(argv: list[str] | None = None) -> argparse.ArgumentParser:
    """The parser; only the command chosen in ``argv`` gets its flags (and imports its runner)."""
    from rae_nwm_jax import options

    chosen = _chosen(argv or [])
    parser = argparse.ArgumentParser(prog="rae-nwm", description=__doc__.splitlines()[0])
    parser.add_argument("--kernels", choices=KERNELS, default=None,
                        help="attention kernels (default $RAE_NWM_JAX_KERNELS, else xla): cudnn = cuDNN's fused "
                             "attention on a GPU for bf16")  # fmt: skip
    parser.add_argument("--precision", choices=PRECISIONS, default=None,
                        help="encoder and world-model precision (default $RAE_NWM_JAX_PRECISION, else float32): "
                             "bf16_autocast = torch's bf16 autocast on CUDA, as the authors ran; bf16_autocast_cpu = "
                             "torch's CPU autocast")  # fmt: skip
    sub = parser.add_subparsers(dest="command", required=True)
    groups = {}
    for name, (_, _, _, help_) in COMMANDS.items():
        head, _, tail = name.partition(" ")
        if tail:
            if head not in groups:
                g = sub.add_parser(head, help=GROUPS[head])
                groups[head] = g.add_subparsers(dest="what", required=True)
            p = groups[head].add_parser(tail, help=help_)
        else:
            p = sub.add_parser(name, help=help_)
        p.set_defaults(chosen=name)
        if name == chosen:
            options.add_arguments(p, _job_class(name))
    return parser


def main(argv: list[str] | None = None) -> int:
    from rae_nwm_jax import kernels, options, precision

    # transformers serves only configuration classes here; its "PyTorch was not found" advice is noise.
    os.environ.setdefault("TRANSFORMERS_NO_ADVISORY_WARNINGS", "1")
    argv = sys.argv[1:] if argv is None else list(argv)
    args = build_parser(argv).parse_args(argv)
    module, _, runner, _ = COMMANDS[args.chosen]
    try:
        job = options.from_args(_job_class(args.chosen), args)
        run = getattr(_module(module), runner)
        with kernels.use(args.kernels or kernels.current()), precision.use(args.precision or precision.current()):
            result = run(job)
    except InputError as e:
        print(f"rae-nwm {args.chosen}: error: {e}", file=sys.stderr)
        return 2
    except OSError as e:
        from rae_nwm_jax.orbax_io import is_disk_full

        if not is_disk_full(e):
            raise
        where = f" writing {e.filename}" if getattr(e, "filename", None) else ""
        print(f"rae-nwm {args.chosen}: error: the disk is full{where} ({e.strerror or e}); free space (or choose "
              "another output folder) and run the same command again: what was finished is kept", file=sys.stderr)
        return 2
    if result.text:
        print(result.text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
