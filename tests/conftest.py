"""Test-wide setup: 8 fake CPU devices, float32 matmuls, shared tiny configs.

Tiny-config convention: every test builds its model from a config small enough to compile and run
in seconds on two CPU cores (widths 32-64, 1-2 layers, a few heads). Full-size parity or compile
checks carry ``@pytest.mark.slow``; they run by default and ``-m "not slow"`` skips them.
"""

import os

os.environ.setdefault("XLA_FLAGS", "--xla_force_host_platform_device_count=8")
os.environ.setdefault("TOKENIZERS_PARALLELISM", "false")
os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("TRANSFORMERS_OFFLINE", "1")

import jax  # noqa: E402

jax.config.update("jax_num_cpu_devices", 8)
jax.config.update("jax_default_matmul_precision", "highest")
