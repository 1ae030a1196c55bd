"""A small CDiT-DH that trains on a CPU on your own token cache (docs/training.md#presets).

The demo's model and recipe (configs/demo.py: width 64, two blocks, one context frame, the DDT head)
with a complete ``data`` section for NWM-format data: set ``data.root``, ``data.token_cache``,
``data.datasets`` and, for a dataset of your own, ``data.spacings`` (docs/data.md#own-robot).
``model.in_dim``, ``model.grid`` and ``data.image_size`` are None: training takes them from the
token cache (its token shape and frame size, i.e. the encoder's) before the model is built, and
its checkpoints record the values, so eval, plan and serve load the run as any model.
"""

from rae_nwm_jax.configs import load_config


def get_config():
    config = load_config("demo")
    del config["demo"]  # the demo's own stages; the model, train and mesh sections stay the demo's
    config["model"].update(in_dim=None, grid=None)  # None: from the token cache
    config["data"] = {
        "source": "nwm",
        "root": None,  # NWM-format data root: <root>/<dataset>/<traj>/ (docs/data.md#nwm-format)
        "datasets": (),
        "split": "train",
        "eval_split": "test",
        "split_root": None,  # None: <root>/data_splits, else <root>/../data_splits
        "token_cache": None,  # `rae-nwm cache-tokens --out` (docs/data.md#token-caches)
        "spacings": {},  # metres per frame of each dataset of your own, e.g. {"mybot": 0.31}
        "goals_per_obs": 4,
        # Goals up to 4 s ahead (the demo's): pieces of 17 frames train; 64 for the paper's 16 s.
        "max_horizon": 16,
        "image_size": None,  # None: the cache's frame size (cache-tokens --image-size)
        "seed": 0,
        # Real logs hold pieces shorter than context + max_horizon: skipped and counted, not an error.
        "policy": "skip",
        "num_threads": 0,
        "prefetch": 0,
        "num_workers": 0,
    }
    return config
