"""Multi-host start-up: one ``maybe_initialize_distributed()`` for every launcher.

Environments, checked in this order:
  1. explicit: ``RAE_NWM_COORDINATOR`` (host:port), ``RAE_NWM_NUM_PROCESSES``, ``RAE_NWM_PROCESS_ID``
     (``launch/local_multiprocess.sh``; any cluster without auto-detection);
  2. SLURM (``SLURM_JOB_ID`` with more than one task), TPU pods (``TPU_WORKER_HOSTNAMES`` lists more
     than one worker) or ``RAE_NWM_AUTO_DISTRIBUTED=1`` (any cluster JAX detects: Open MPI, ...):
     ``jax.distributed.initialize()`` without arguments, i.e. JAX's own cluster detection;
  3. otherwise a single process: nothing to do. (On Cloud TPU VMs JAX also finds the other hosts
     by itself; initializing explicitly is harmless.)
On CPU, cross-process collectives need gloo (``RAE_NWM_CPU_COLLECTIVES``, default ``gloo``).
"""

from __future__ import annotations

import os

import jax

from rae_nwm_jax.errors import InvalidInputError

_ENV_COORD = "RAE_NWM_COORDINATOR"
_ENV_NPROC = "RAE_NWM_NUM_PROCESSES"
_ENV_PID = "RAE_NWM_PROCESS_ID"


def _int_env(name: str) -> int:
    value = os.environ.get(name)
    if value is None:
        raise InvalidInputError(f"{_ENV_COORD} is set but {name} is not: set both {_ENV_NPROC} and {_ENV_PID}")
    try:
        return int(value)
    except ValueError:
        raise InvalidInputError(f"environment variable {name}={value!r} must be an integer") from None


def _is_multitask_slurm() -> bool:
    return "SLURM_JOB_ID" in os.environ and int(os.environ.get("SLURM_NTASKS", "1")) > 1


def _is_tpu_pod() -> bool:
    # TPU VM pods export the worker list; a single-host TPU VM lists one worker.
    hosts = os.environ.get("TPU_WORKER_HOSTNAMES", "")
    return len([h for h in hosts.split(",") if h]) > 1


def maybe_initialize_distributed() -> dict:
    """Initialize ``jax.distributed`` when the environment describes a multi-process job.

    Call once, before any other JAX call that touches devices. Returns a description
    ``{"mode", "process_index", "process_count"}`` for logging. Idempotent.
    """
    if jax.distributed.is_initialized():
        return _describe("already-initialized")
    if _ENV_COORD in os.environ:
        coord = os.environ[_ENV_COORD]
        if ":" not in coord:
            raise InvalidInputError(f"{_ENV_COORD}={coord!r} must be host:port, e.g. 127.0.0.1:12355")
        nproc, pid = _int_env(_ENV_NPROC), _int_env(_ENV_PID)
        if not 0 <= pid < nproc:
            raise InvalidInputError(f"{_ENV_PID}={pid} must be in [0, {_ENV_NPROC}={nproc})")
        _set_cpu_collectives()
        jax.distributed.initialize(coordinator_address=coord, num_processes=nproc, process_id=pid)
        return _describe("explicit")
    mode = ("slurm" if _is_multitask_slurm() else "tpu-pod" if _is_tpu_pod()
            else "auto" if os.environ.get("RAE_NWM_AUTO_DISTRIBUTED") == "1" else None)
    if mode is not None:
        _set_cpu_collectives()
        jax.distributed.initialize()
        return _describe(mode)
    return _describe("single-process")


def _set_cpu_collectives() -> None:
    # Only affects the CPU backend; without it CPU devices of different processes cannot all-reduce.
    jax.config.update("jax_cpu_collectives_implementation", os.environ.get("RAE_NWM_CPU_COLLECTIVES", "gloo"))


def _describe(mode: str) -> dict:
    return {"mode": mode, "process_index": jax.process_index(), "process_count": jax.process_count()}
