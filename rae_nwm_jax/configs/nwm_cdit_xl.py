"""NWM, the paper's baseline (facebookresearch/nwm ``config/nwm_cdit_xl.yaml``): CDiT-XL/2 over SD-VAE
latents (4 x 28 x 28 at 224 px), Gaussian diffusion with learned variance (docs/protocol.md#nwm-baseline).

Its recipe, not RAE-NWM's: AdamW at a constant lr 8e-5 with default betas and no weight decay, gradient
clip 10, EMA 0.9999, context 4, 16 observations of 4 goals per GPU (``global_batch`` is for one GPU:
multiply by the device count), bf16 autocast (``--precision bf16_autocast``), and the four datasets of
its config. Tokens come from ``rae-nwm cache-tokens --encoder <sd-vae folder>``.
"""


def get_config():
    return {
        "model": {
            "family": "nwm",
            "in_dim": 4,  # SD-VAE latent channels
            "grid": 28,  # 224 px / 8
            "patch": 2,
            "hidden": 1152,
            "depth": 28,
            "heads": 16,
            "mlp_ratio": 4.0,
            "context": 4,
            "learn_sigma": True,
            "dtype": "float32",
        },
        "train": {
            "objective": "diffusion",
            # NWM trains on the 1000-step linear schedule and samples on its 250-step respacing.
            "diffusion": {"train_steps": 1000, "schedule": "linear", "learn_sigma": True},
            "time_sampling": "uniform",  # flow settings: unused by the diffusion objective
            "time_shift": None,
            "lr": 8e-5,
            "end_lr": 8e-5,  # constant
            "warmup_steps": 0,
            "decay_steps": None,
            "b1": 0.9,
            "b2": 0.999,
            "eps": 1e-8,
            "weight_decay": 0.0,
            "grad_clip": 10.0,
            "ema_decay": 0.9999,
            "global_batch": 16,  # per GPU in NWM's script
            "epochs": 50,
            "num_steps": 500_000,
            "seed": 0,
            "log_every": 50,
            "checkpoint_every": 5_000,
            "keep_checkpoints": 3,
            "async_checkpointing": True,
            "eval_every": 10_000,
            "eval_batches": 8,
            "progress": True,
            "tensorboard": True,
            "grad_accum": 1,
            "on_nonfinite": "skip",
            "wandb": None,
        },
        "mesh": {
            "data": -1,
            "fsdp": 1,
            "rules": [(r".*kernel", "fsdp"), (r".*", "replicate")],
            "fsdp_min_size": 1 << 16,
        },
        "data": {
            "source": "nwm",
            "root": "data",
            "datasets": ["recon", "tartan_drive", "sacson", "scand"],
            "split": "train",
            "eval_split": "test",
            "split_root": None,
            "token_cache": None,
            "spacings": None,
            "goals_per_obs": 4,
            "max_horizon": 64,
            "image_size": 224,
            "seed": 0,
            "policy": "skip",
            "num_threads": 4,
            "prefetch": 8,
            "num_workers": 0,
        },
    }
