#!/usr/bin/env bash
# The one prepared GPU check for issue 9 (not run in CI): bfloat16 throughput at batch 120, model
# FLOPs utilisation against the measured matmul peak, compile time and memory, on the lent device.
#
#   bash bench/run_gpu.sh [OUT_DIR]          # from the repository root; OUT_DIR defaults to $OUT or bench/gpu_out
#   PYTHON=/path/to/python bash bench/run_gpu.sh
#
# Needs a Python with jax[cuda] and this package's dependencies (flax, einops, numpy; fastapi, uvicorn,
# httpx for the serve stage), and this package installed (`pip install -e . --no-deps`: the scripts do
# not put the checkout on sys.path); torch is not
# needed (every script runs with --no-torch: random JAX weights, JAX timings only). Each stage has
# its own timeout so a slow stage cannot eat the device budget; the whole script is sized for
# ~8 minutes on one H100. Afterwards record OUT_DIR/summary.md's figures in docs/results.md (device
# named); bench/README.md lists what each stage measures.
set -uo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-python3}
OUT_DIR=${1:-${OUT:-bench/gpu_out}}
mkdir -p "$OUT_DIR"

$PY - <<'EOF' | tee "$OUT_DIR/device.txt" || { echo "no JAX GPU backend: install jax[cuda] first" >&2; exit 2; }
import jax
d = jax.devices()[0]
assert d.platform == "gpu", f"JAX sees {d.platform}, not a GPU"
print(d.device_kind, "| jax", jax.__version__)
EOF
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader | tee -a "$OUT_DIR/device.txt"
# The benchmarks import the installed package (-P: not the checkout from the current folder).
$PY -P -c "import rae_nwm_jax" || { echo "rae_nwm_jax is not installed for $PY: pip install -e . --no-deps" >&2; exit 2; }

run() {  # run NAME TIMEOUT_S ARGS...
  local name=$1 limit=$2; shift 2
  echo "== $name: $*" | tee -a "$OUT_DIR/summary.md"
  timeout "$limit" $PY "$@" 2>&1 | tee "$OUT_DIR/$name.txt" | grep -v '^  done' >> "$OUT_DIR/summary.md"
  echo "(exit ${PIPESTATUS[0]})" >> "$OUT_DIR/summary.md"
}

run forward 180 bench/bench_forward.py --no-torch --batches 1 8 120 --dtypes bfloat16 --repeats 5
run forward_kernels 180 bench/bench_forward.py --no-torch --batches 120 --dtypes bfloat16 float32 --kernels xla cudnn --repeats 3
run cudnn_check 120 bench/check_cudnn_attention.py
run sampling 120 bench/bench_sampling.py --no-torch --size paper --batch 8 --dtypes bfloat16 --full --repeats 2
run cem 180 bench/bench_cem.py --no-torch --sizes tiny paper --full --dtype bfloat16 --evals 49 --repeats 1
# The planning server at the paper size: 4 evaluations per prediction with 1 and 4 concurrent
# sessions; 49 (the reference; one decision is ~8.4 PFLOP) with one session only.
run serve 240 bench/bench_serve.py --size paper --evals 4 --sessions 1 4 --requests 2 --max-batch 4
run serve49 240 bench/bench_serve.py --size paper --evals 49 --sessions 1 --requests 2 --max-batch 1
echo "device: $(head -1 "$OUT_DIR/device.txt")" >> "$OUT_DIR/summary.md"
cat "$OUT_DIR/summary.md"
