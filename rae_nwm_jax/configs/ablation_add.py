"""Table 4 ablation: the paper model with `conditioning="add"` instead of the learned gate."""

from rae_nwm_jax.configs import load_config


def get_config():
    config = load_config("rae_nwm_b")
    config["model"]["conditioning"] = "add"
    return config
