"""Ablation "without DDT head": the final layer acts directly on the CDiT-B/2 backbone output."""

from rae_nwm_jax.configs import load_config


def get_config():
    config = load_config("rae_nwm_b")
    config["model"]["use_ddt_head"] = False
    return config
