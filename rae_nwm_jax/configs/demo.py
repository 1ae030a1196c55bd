"""The embedded default: `rae-nwm demo` end to end on MiniWorld, sized for a 2-core CPU.

Everything the demo does is read from here: the collection, the (random or given) encoder, the
world model (a small CDiT-DH with the learned gate and the DDT head), its training run through the
real loop, and the evaluation sizes. The `demo` section is the demo's own; `model`, `train`,
`mesh` and `data` are the training loop's (see configs/tiny_cpu.py for their meaning).
"""

from rae_nwm_jax.configs import load_config

IMAGE_SIZE = 56  # 4x4 patches of 14 px: 16 tokens per frame


def get_config():
    config = load_config("tiny_cpu")
    config["demo"] = {
        "env": "OneRoom",
        "nav_env": "OneRoom",
        "trajectories": 28,  # the last 3 are the test split
        "steps": 96,  # frames per trajectory (4 Hz equivalent)
        "render": (160, 120),  # MiniWorld render size (4:3), then crop+resize to IMAGE_SIZE
        "seed": 0,
        # Used when no --encoder is given: a randomly initialised small DINOv2 with registers.
        "random_encoder": {
            "hidden_size": 64,
            "num_hidden_layers": 2,
            "num_attention_heads": 2,
            "intermediate_size": 256,
            "patch_size": 14,
            "image_size": IMAGE_SIZE,
            "num_register_tokens": 4,
        },
        "image_size": IMAGE_SIZE,
        "dino_reg_steps": 1500,
        "eval_horizons": (4, 8, 16),  # frames ahead at 4 fps: 1, 2, 4 s (the paper's shortest horizons)
        "rollout_steps": 8,  # one frame per step: a 2 s sequential rollout
        # None: every held-out window under the rule (a start every 4 frames with 16 future frames; 60 on
        # the 3 test trajectories). Why all of them: docs/results.md#training-length.
        "eval_windows": None,
        "sampler_steps": 12,  # Euler steps per prediction (the reference's 49 costs 4x more)
        # Seed s trains both models (train.seed = data.seed = s) and evaluates them with seed s; every
        # claim in the report is a paired difference with a 95 % interval over windows / problems,
        # seeds averaged per unit.
        "seeds": (0, 1, 2),
        # XLA's CPU kernels single-threaded for the demo's process, set when the demo starts JAX
        # (demo/training.py; the step's timing: docs/results.md#demo-training-step).
        "single_thread_kernels": True,
        "plan_problems": None,  # every held-out problem: a start every `plan_every` frames (the authors' 8)
        "plan_every": 8,
        "plan_horizon": 8,
        "plan_stride": 4,  # frames per world-model step inside CEM (2 predictions per candidate)
        "plan_samples": 48,
        "plan_iterations": 2,
        # Elites per CEM iteration, of plan_samples (the authors keep 3; the budget study behind 12:
        # docs/results.md#cem-prior).
        "plan_elites": 12,
        "diagnosis_samples": 32,  # prior samples per problem scored for the planning-score diagnosis
        # ... the same samples also scored by MiniWorld itself as a perfect world model (eval.oracle):
        # the score's informativeness apart from the model's (docs/results.md#oracle-world-models)
        "diagnosis_oracle": True,
        # Navigation episodes any policy that drives straight at the goal solves: goals 1.5-3 m away
        # and 16 steps of at most 0.25 m; the goal view faces along the start-to-goal line (as a logged
        # future frame faces the direction of travel) and, like the start view, sees 3 m of floor (a
        # view into a nearby wall is a grey patch that matches every wall; the collection never records
        # one). The rules' study: docs/results.md#navigation-episodes.
        "nav_episodes": 12,
        "nav_max_steps": 16,
        "nav_min_goal_dist": 1.5,
        "nav_max_goal_dist": 3.0,
        "nav_goal_heading": "bearing",
        "nav_clearance": 3.0,
        "nav_stop_distance": 0.02,
        "nav_greedy_turn": 0.25,  # goal-greedy's turn per step, rad (docs/results.md#navigation-episodes)
        "nav_samples": 32,
        "nav_elites": 12,  # of nav_samples, as planning (docs/results.md#navigation-episodes)
        "nav_iterations": 1,
        # Euler steps per prediction inside the navigation CEM, which predicts for every decision (16 x 12
        # episodes x 3 seeds); 4 against the reference's 49: docs/results.md#few-step-samplers.
        "nav_sampler_steps": 4,
    }
    config["model"].update(
        in_dim=64, grid=IMAGE_SIZE // 14, hidden=64, depth=2, heads=4,
        head_hidden=96, head_depth=1, head_heads=4, fourier_dim=32,
        # One context frame; the paper's four are configs/rae_nwm_b.py (context frames share one
        # position table, with no temporal embedding: docs/protocol.md#transition-model).
        context=1,
    )
    config["train"].update(
        lr=2e-3, end_lr=2e-4, ema_decay=0.995, global_batch=8, num_steps=5000,
        # A checkpoint every 1000 steps: an interrupted demo redoes at most 1000 steps, in 5 saves per
        # run (how often is not part of a stage's key).
        log_every=25, checkpoint_every=1000, eval_every=0, progress=True,
    )
    config["data"].update(
        source="nwm", root=None, datasets=("miniworld",), split="train", eval_split="test",
        split_root=None, token_cache=None, spacings={}, policy="skip", goals_per_obs=4,
        max_horizon=16, image_size=IMAGE_SIZE, num_threads=0, prefetch=0, num_workers=0,
    )
    return config
