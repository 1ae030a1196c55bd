"""Navigation data in the NWM / NoMaD processed format (docs/data.md#nwm-format).

``nwm_format`` reads trajectories and preprocesses frames, ``actions`` turns poses into the model's
actions, ``pipeline`` samples training/evaluation batches with grain, ``token_cache`` stores encoder
tokens so training never decodes JPEGs, ``miniworld`` collects simulated trajectories, and
``bad_input`` holds the bad-input policy ("error" or counted "skip").

``spacing_for(name)`` gives a dataset's ``metric_waypoint_spacing`` (m), the unit of its actions.
"""

from rae_nwm_jax.data.nwm_format import DATASETS, spacing_for

__all__ = ["DATASETS", "spacing_for"]
