#!/usr/bin/env bash
# N training processes on this machine, talking over loopback (gloo collectives on CPU).
# Each process gets DEVICES_PER_PROCESS fake CPU devices, so N=2, DEVICES_PER_PROCESS=2 exercises a
# 4-device, 2-host run on a laptop. Usage:
#   launch/local_multiprocess.sh [N] -- --config tiny_cpu --workdir runs/mp --set mesh.data=2 --set mesh.fsdp=2
set -euo pipefail
cd "$(dirname "$0")/.."
N="${1:-2}"; shift || true
[[ "${1:-}" == "--" ]] && shift
PORT="${PORT:-$(python3 -c 'import socket; s=socket.socket(); s.bind(("127.0.0.1", 0)); print(s.getsockname()[1])')}"
PY="${PYTHON:-.venv/bin/python}"
export JAX_PLATFORMS=cpu JAX_NUM_CPU_DEVICES="${DEVICES_PER_PROCESS:-2}"
export RAE_NWM_COORDINATOR="127.0.0.1:${PORT}" RAE_NWM_NUM_PROCESSES="$N"
pids=()
trap 'kill "${pids[@]}" 2>/dev/null || true' INT TERM
for ((i = 0; i < N; i++)); do
  RAE_NWM_PROCESS_ID="$i" "$PY" -m rae_nwm_jax.cli train "$@" > >(sed "s/^/[p$i] /") 2>&1 &
  pids+=("$!")
done
status=0
for pid in "${pids[@]}"; do wait "$pid" || status=$?; done
exit "$status"
