"""The paper text's recipe (section 4 / supplement A) on the paper model: AdamW 2e-4 -> 2e-6, total batch 96.

96 samples = 24 observations x 4 goals (the reference counts 4 observations x 4 goals per GPU).
"""

from rae_nwm_jax.configs import load_config


def get_config():
    config = load_config("rae_nwm_b")
    config["train"].update(lr=2e-4, end_lr=2e-6, global_batch=24)
    return config
