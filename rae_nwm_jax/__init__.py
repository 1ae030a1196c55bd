"""rae-nwm-jax: the RAE-NWM navigation world model in JAX/Flax.

Tokens are channels-last everywhere: a frame is ``[L, D]`` with ``L = h*w`` row-major, a batch
``[N, L, D]``, a context ``[N, C, L, D]``.
"""

__version__ = "0.1.0"
