"""cuDNN fused attention vs the model's XLA attention on the same inputs (needs a GPU; not in CI).

Command (from the repository root, on a GPU machine)::

    python bench/check_cudnn_attention.py

For the three attention shapes of a CDiT-B/2 + DDT forward at batch 8, bfloat16 inputs, runs
``nn.attention.scaled_dot_product`` with kernels "cudnn" and "xla", checks that the cudnn program
really holds the cuDNN custom call, and prints the largest difference of the outputs and of the
gradients relative to the XLA output's scale (bf16 rounding is ~4e-3). Exits 1 if any relative
difference exceeds 2e-2 or the cuDNN call is missing. Prints a ``CHECK_CUDNN {json}`` line.
"""

from __future__ import annotations

import json
import sys

import jax
import jax.numpy as jnp

from rae_nwm_jax.nn.attention import scaled_dot_product

SHAPES = [("backbone self-attention", 8, 12, 256, 256, 64), ("cross-attention", 8, 12, 256, 1025, 64),
          ("head self-attention", 8, 16, 256, 256, 128)]  # fmt: skip
TOL = 2e-2


def main() -> int:
    if jax.default_backend() != "gpu":
        print(f"needs a GPU (JAX sees {jax.default_backend()})", file=sys.stderr)
        return 2
    rows, ok = [], True
    for name, n, h, lq, lk, hd in SHAPES:
        keys = jax.random.split(jax.random.key(0), 4)
        q = jax.random.normal(keys[0], (n, lq, h, hd), jnp.bfloat16)
        k = jax.random.normal(keys[1], (n, lk, h, hd), jnp.bfloat16)
        v = jax.random.normal(keys[2], (n, lk, h, hd), jnp.bfloat16)
        w = jax.random.normal(keys[3], (n, lq, h, hd), jnp.float32)
        out, grads, texts = {}, {}, {}
        for kern in ("cudnn", "xla"):
            fn = jax.jit(lambda q, k, v, kern=kern: scaled_dot_product(q, k, v, kern))
            texts[kern] = fn.lower(q, k, v).compile().as_text()
            out[kern] = fn(q, k, v).astype(jnp.float32)
            loss = lambda q, k, v, kern=kern: jnp.sum(w * scaled_dot_product(q, k, v, kern).astype(jnp.float32))  # noqa: E731
            grads[kern] = jax.jit(jax.grad(loss, argnums=(0, 1, 2)))(q, k, v)
        scale = float(jnp.abs(out["xla"]).max())
        row = {"name": name, "shape": [n, h, lq, lk, hd], "cudnn_call": "cudnn" in texts["cudnn"].lower(),
               "out_rel": float(jnp.abs(out["cudnn"] - out["xla"]).max()) / scale}
        for i, arg in enumerate("qkv"):
            g_ref = grads["xla"][i].astype(jnp.float32)
            row[f"d{arg}_rel"] = float(jnp.abs(grads["cudnn"][i].astype(jnp.float32) - g_ref).max()) / float(jnp.abs(g_ref).max())
        row["ok"] = row["cudnn_call"] and all(row[f] < TOL for f in ("out_rel", "dq_rel", "dk_rel", "dv_rel"))
        ok &= row["ok"]
        rows.append(row)
        print(f"{name:26s} cudnn call {row['cudnn_call']!s:5s} out {row['out_rel']:.2e} dq {row['dq_rel']:.2e} "
              f"dk {row['dk_rel']:.2e} dv {row['dv_rel']:.2e} {'ok' if row['ok'] else 'FAIL'}")
    print("CHECK_CUDNN " + json.dumps({"device": jax.devices()[0].device_kind, "tol": TOL, "rows": rows}))
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
