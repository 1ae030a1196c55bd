"""DINO-Reg baseline (supplement C): the paper network trained by plain MSE regression to the future tokens."""

from rae_nwm_jax.configs import load_config


def get_config():
    config = load_config("rae_nwm_b")
    config["train"]["objective"] = "dino_reg"
    return config
