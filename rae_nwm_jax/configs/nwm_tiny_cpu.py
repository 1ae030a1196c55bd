"""A tiny NWM-style model (model.family "nwm", the diffusion objective) that trains in seconds on a CPU
(tests): NWM's recipe of ``configs/nwm_cdit_xl.py`` at a toy size, on synthetic 4-channel latents; the
data section is NWM's, so ``--set data.source=nwm`` with ``data.root``, ``data.token_cache`` and
``data.datasets`` trains it on a latent cache (4 x 4 latents: 32 px frames) instead."""

from rae_nwm_jax.configs import load_config


def get_config():
    config = load_config("nwm_cdit_xl")
    config["model"].update({"grid": 4, "hidden": 48, "depth": 1, "heads": 2})
    config["train"].update({"lr": 1e-3, "end_lr": 1e-3, "ema_decay": 0.99, "global_batch": 8, "epochs": None,
                            "num_steps": 20, "log_every": 1, "checkpoint_every": 10, "eval_every": 0,
                            "eval_batches": 1})
    config["mesh"]["fsdp_min_size"] = 256
    config["data"].update({"source": "synthetic", "goals_per_obs": 2, "max_horizon": 4, "image_size": 32,
                           "num_threads": 1, "prefetch": 2})
    return config
