"""RAE-NWM as in the paper: CDiT-B/2 + DDT head (docs/protocol.md#transition-model), learned dynamics gate."""


def get_config():
    return {
        "model": {
            "in_dim": 768,
            "grid": 16,
            "hidden": 768,
            "depth": 12,
            "heads": 12,
            "mlp_ratio": 4.0,
            "context": 4,
            "head_hidden": 2048,
            "head_depth": 2,
            "head_heads": 16,
            "head_mlp_ratio": 4.0,
            "use_ddt_head": True,
            "conditioning": "learned_gate",
            "fourier_dim": 256,
            "rope_theta": 1e4,
            "dtype": "bfloat16",
        },
        # Reference recipe (docs/protocol.md#training-recipe); `configs/paper_recipe.py` has the paper text's.
        "train": {
            "objective": "flow",  # "flow" (Eq. 5) or "dino_reg" (supplement C)
            "time_sampling": "uniform",  # or "logit_normal" (RAE)
            "time_shift": None,  # None: sqrt(L * D / 4096)
            "lr": 1e-4,
            "end_lr": 1e-6,
            "warmup_steps": 0,
            "decay_steps": None,  # None: num_steps
            "b1": 0.9,
            "b2": 0.95,
            "eps": 1e-8,
            "weight_decay": 0.0,
            "grad_clip": 1.0,
            "ema_decay": 0.9999,
            # Observations per global batch; each has data.goals_per_obs goals (reference: 4 x 4 per GPU).
            "global_batch": 8,
            # The authors define the run in epochs of the training mixture (50; the LR decays over
            # epochs x steps per epoch); num_steps is used only when epochs is None.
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
            # Micro-batches per step: the global batch is split into grad_accum parts inside the step
            # and their gradients averaged (the same update as one pass over the whole batch).
            "grad_accum": 1,
            # A step whose loss or gradient norm is not finite: "skip" (the authors': no update, the step,
            # LR schedule and EMA advance, training goes on) or "stop" (stop there, the last checkpoint
            # is the last good state).
            "on_nonfinite": "skip",
            # Weights & Biases beside TensorBoard, e.g. {"project": "rae-nwm", "mode": "offline"}
            # (pip install rae-nwm-jax[wandb]); None: off.
            "wandb": None,
        },
        # Devices: data x fsdp (-1 fills the rest). Rules: first (regex over param path, action) match.
        "mesh": {
            "data": -1,
            "fsdp": 1,
            "rules": [(r".*kernel", "fsdp"), (r".*", "replicate")],
            "fsdp_min_size": 1 << 16,
        },
        "data": {
            "source": "nwm",  # "nwm" (token cache of NWM-format data) or "synthetic"
            "root": "data",
            # The paper recipe's datasets (authors' config/raenwm.yaml); tartan_drive and go_stanford
            # are NWM-format too and can be added.
            "datasets": ["recon", "sacson", "scand"],
            "split": "train",
            "eval_split": "test",
            "split_root": None,
            "token_cache": None,
            "spacings": None,
            "goals_per_obs": 4,
            "max_horizon": 64,
            "image_size": 224,  # frames are center-cropped to 4:3 and resized to this before encoding
            "seed": 0,
            # The authors' splits hold trajectories shorter than context + max_horizon frames: their
            # dataset gives those no samples; "skip" does the same and counts them ("error" stops).
            "policy": "skip",
            "num_threads": 4,
            "prefetch": 8,
            "num_workers": 0,
        },
    }
