#!/usr/bin/env bash
# Train on a Cloud TPU VM pod slice: the same command on every worker, a workdir on a filesystem every worker mounts (NFS, Filestore, gcsfuse).
#   TPU=my-v5e-32 ZONE=us-west4-a launch/tpu_vm_pod.sh rae_nwm_b /mnt/shared/runs/rae_nwm_b --set mesh.fsdp=4
# Assumes the repository and its .venv exist at ~/rae-nwm-jax on every worker (e.g. copied with
# `gcloud compute tpus tpu-vm scp --worker=all`), and the token cache is readable from every worker.
set -euo pipefail
: "${TPU:?set TPU to the TPU VM name}" "${ZONE:?set ZONE}"
CONFIG="${1:?config name}"; WORKDIR="${2:?shared workdir, e.g. /mnt/shared/run}"; shift 2
REPO="${REPO:-~/rae-nwm-jax}"
ARGS="$(printf ' %q' "$@")"
# RAE_NWM_AUTO_DISTRIBUTED=1: jax.distributed.initialize() with JAX's TPU cluster detection.
gcloud compute tpus tpu-vm ssh "$TPU" --zone "$ZONE" --worker=all --command \
  "cd $REPO && RAE_NWM_AUTO_DISTRIBUTED=1 .venv/bin/python -m rae_nwm_jax.cli train --config $CONFIG --workdir $WORKDIR$ARGS"
