"""Table 4 ablation: the paper model with `conditioning="scheduled_gate"` instead of the learned gate."""

from rae_nwm_jax.configs import load_config


def get_config():
    config = load_config("rae_nwm_b")
    config["model"]["conditioning"] = "scheduled_gate"
    return config
