"""Orbax checkpoints: train state, per-host data-iterator state and the config, one step per directory.

Layout: ``<workdir>/checkpoints/<step>/{state, data, config}``. ``state`` is the whole TrainState
(params, constants, optimizer, EMA, step); ``data`` holds one JSON file per process (grain's handler);
``config`` is the experiment config as JSON. Saves are asynchronous (training continues while the
arrays are written) and only the last ``keep`` steps are kept.

Restoring takes a target with shardings, so a checkpoint written on one mesh loads onto another.
A checkpoint that cannot be read (a step directory left partial by a crash or a bad copy) is
reported, renamed to ``<step>.corrupt`` (nothing is deleted) and the previous step is tried.
Orbax writes into a temporary directory and renames it on commit, so an interrupted save is never
listed as a step in the first place.
"""

from __future__ import annotations

import contextlib
import json
import logging
import os
import warnings
from pathlib import Path
from typing import Any

import grain
import jax
import orbax.checkpoint as ocp
from jax.experimental import multihost_utils

from rae_nwm_jax import orbax_io
from rae_nwm_jax.errors import InputError, InputFileNotFoundError, InvalidInputError

log = logging.getLogger(__name__)

# Orbax splits each replicated array among its replicas to write in parallel, slicing it eagerly
# (one small XLA program per new slice shape). For shards under a few MiB that costs far more than
# it saves (11 s of a 12 s save of the tiny model on 8 CPU devices); bigger shards still split.
# Registered for jax.Array in orbax's process-wide registry when this module is imported.
MIN_REPLICA_SLICE_BYTES = 4 << 20


def _register_array_handler() -> None:
    absl_log = logging.getLogger("absl")
    level = absl_log.level
    absl_log.setLevel(logging.ERROR)  # orbax logs a warning for every override; this one is on purpose
    try:
        ocp.type_handlers.register_type_handler(
            jax.Array, ocp.type_handlers.ArrayHandler(min_slice_bytes_for_replica_parallel=MIN_REPLICA_SLICE_BYTES),
            override=True)
    finally:
        absl_log.setLevel(level)


_register_array_handler()


class CheckpointError(InputError, RuntimeError):
    """No readable checkpoint although step directories exist."""


class Checkpointer:
    """Thin wrapper over ``ocp.CheckpointManager`` with fallback-on-corruption restore."""

    def __init__(self, directory: str, keep: int = 3, async_save: bool = True):
        self.directory = os.path.abspath(directory)
        self._write_failed = False
        self._options = ocp.CheckpointManagerOptions(
            max_to_keep=keep, enable_async_checkpointing=async_save, create=True)
        self._open()

    def _open(self):
        self.manager = ocp.CheckpointManager(
            self.directory, options=self._options, item_names=("state", "data", "config"))

    def all_steps(self) -> list[int]:
        return sorted(self.manager.all_steps())

    def save(self, step: int, state, data_iterator, config: dict, force: bool = False) -> bool:
        """Start an async save of ``state`` (a TrainState), ``data_iterator`` (a grain iterator) and ``config``.

        A full disk (here, or from the previous async save) raises ``orbax_io.DiskFullError`` naming
        the folder and the checkpoints still intact; the loop stops there and a rerun resumes."""
        args = ocp.args.Composite(
            state=ocp.args.StandardSave(state),
            data=grain.checkpoint.CheckpointSave(data_iterator),
            config=ocp.args.JsonSave(config),
        )
        with self._writing(f"a checkpoint (noticed at the save of step {step})"):
            return self.manager.save(step, args=args, force=force)

    def wait(self):
        """Block until pending async saves are on disk (before exiting or inspecting files)."""
        with self._writing("a checkpoint"):
            self.manager.wait_until_finished()

    @contextlib.contextmanager
    def _writing(self, what: str):
        def kept():
            steps = self.all_steps()
            return (f"the checkpoints of steps {steps} are intact and a rerun resumes from step {steps[-1]}" if steps
                    else "no checkpoint was written yet")  # fmt: skip

        try:
            with orbax_io.orbax_write(self.directory, what, kept):
                yield
        except orbax_io.DiskFullError:
            self._write_failed = True
            raise

    def restore(self, abstract_state, data_iterator=None, step: int | None = None,
                config: dict | None = None) -> tuple[int, Any] | None:
        """Restore the newest readable checkpoint (or exactly ``step``) onto ``abstract_state``'s shardings.

        ``abstract_state``: TrainState of ``jax.ShapeDtypeStruct`` with ``sharding`` set (the target mesh).
        ``data_iterator`` (optional) is restored in place; it needs a checkpoint written by the same
        number of processes. ``config`` (optional): the run's config; a checkpoint saved with another
        ``model`` section raises ``CheckpointError`` naming the differences before anything is read
        or moved. Only an unreadable step is moved aside (``<step>.corrupt``) before trying the one
        before it. Returns ``(step, state)`` or ``None`` when there is no checkpoint. Raises
        ``CheckpointError`` when checkpoints exist but none is readable.
        """
        steps = self.all_steps()
        if step is not None:
            if step not in steps:
                raise CheckpointError(f"no checkpoint for step {step} in {self.directory}; available: {steps}")
            steps = [step]
        failures = []
        orbax_io.install()
        for s in reversed(steps):
            if data_iterator is not None:
                self._check_data_topology(s)
            saved = _saved_config(Path(self.directory) / str(s))
            if config is not None and saved is not None:
                diff = model_differences(saved, config)
                if diff:
                    raise CheckpointError(
                        f"checkpoint {self.directory}/{s} was trained with another model config ({'; '.join(diff)}). "
                        "Nothing was changed. To resume it, run with the model config it was saved with; to train "
                        "this config, pass a new --workdir"
                    )
            try:
                state = self.manager.restore(s, args=ocp.args.Composite(
                    state=ocp.args.StandardRestore(abstract_state)))["state"]
                if int(jax.device_get(state.step)) != s:
                    raise CheckpointError(f"state.step={int(state.step)} does not match the directory name")
                if data_iterator is not None:
                    self.manager.restore(s, args=ocp.args.Composite(
                        data=grain.checkpoint.CheckpointRestore(data_iterator)))
                return s, state
            except Exception as e:  # noqa: BLE001 - any read failure means this step is unusable
                orbax_io.failed()
                path = os.path.join(self.directory, str(s))
                msg = f"checkpoint {path} is unreadable ({type(e).__name__}: {str(e)[:300]})"
                log.warning("%s; moving it to %s.corrupt and trying the previous step", msg, path)
                failures.append(msg)
                self._quarantine(s)
        if failures:
            raise CheckpointError("no readable checkpoint in " + self.directory + ":\n  " + "\n  ".join(failures))
        return None

    def _check_data_topology(self, step: int):
        """grain keeps one iterator state per process: a different process count cannot resume the data."""
        data_dir = os.path.join(self.directory, str(step), "data")
        mine = f"process_{jax.process_index()}-of-{jax.process_count()}.json"
        found = sorted(f for f in os.listdir(data_dir) if f.startswith("process_")) if os.path.isdir(data_dir) else []
        if found and mine not in found:
            raise CheckpointError(
                f"checkpoint {os.path.dirname(data_dir)} holds data-iterator states {found}, written by a different "
                f"number of processes than the {jax.process_count()} running now; resume with the same process "
                "count, or restore the model state alone (Checkpointer.restore without a data iterator)")

    def _quarantine(self, step: int):
        path = os.path.join(self.directory, str(step))
        if jax.process_index() == 0 and os.path.exists(path):
            target, n = path + ".corrupt", 1
            while os.path.exists(target):
                target, n = f"{path}.corrupt{n}", n + 1
            os.replace(path, target)
        if jax.process_count() > 1:
            multihost_utils.sync_global_devices(f"rae_nwm_quarantine_{step}")
        self.manager.close()
        self._open()

    def close(self):
        """Wait for pending saves, then close. After a failed write (already raised) the pending
        save's same failure is not raised a second time."""
        failed_before = self._write_failed
        try:
            self.wait()
        except orbax_io.DiskFullError:
            if not failed_before:
                raise
        finally:
            self.manager.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def _saved_config(step_dir: Path) -> dict | None:
    """The config saved with a checkpoint step, or None when it cannot be read."""
    try:
        return json.loads((step_dir / "config" / "metadata").read_text())
    except (OSError, ValueError):
        return None


def model_differences(saved: dict, requested: dict) -> list[str]:
    """``"model.<key>: saved X, requested Y"`` for each model field that differs (the fields that
    decide the parameter shapes and the network); empty when the two agree."""
    from rae_nwm_jax.model.world_model import LEGACY_FIELDS

    a = {k: v for k, v in saved.get("model", {}).items() if k not in LEGACY_FIELDS}
    b = {k: v for k, v in requested.get("model", {}).items() if k not in LEGACY_FIELDS}
    norm = lambda v: list(v) if isinstance(v, tuple) else v  # noqa: E731 - JSON turns tuples into lists
    return [f"model.{k}: saved {a.get(k)!r}, requested {b.get(k)!r}"
            for k in sorted(set(a) | set(b)) if norm(a.get(k)) != norm(b.get(k))]  # fmt: skip


def _step_dirs(d: Path) -> list[Path]:
    """``[d]`` when ``d`` is one step, else the ``<step>`` folders under ``d/checkpoints`` or ``d``, newest first."""
    if (d / "state").is_dir() and (d / "config").is_dir():
        return [d]
    for root in (d / "checkpoints", d):
        steps = sorted(((int(p.name), p) for p in root.glob("*") if p.name.isdigit() and p.is_dir()), reverse=True)
        if steps:
            return [p for _, p in steps]
    return []


def trained_config(workdir) -> dict | None:
    """The full training config saved with the run's newest readable checkpoint; None without one."""
    for step in _step_dirs(Path(workdir).absolute()):
        saved = _saved_config(step)
        if saved is not None:
            return saved
    return None


def trained_token_normalization(workdir) -> bool | None:
    """Whether the run trained on RAE-normalized tokens (its config's ``data.normalized_tokens``,
    recorded from the token cache at the start of training); None when not recorded."""
    value = (trained_config(workdir) or {}).get("data", {}).get("normalized_tokens")
    return None if value is None else bool(value)


def trained_encoder(workdir) -> dict | None:
    """The identity of the encoder whose tokens the run trained on (its config's ``data.encoder``,
    the token cache's ``data.token_cache.encoder_identity``, recorded at the start of training);
    None when not recorded (synthetic data, or a run from before it was recorded)."""
    value = (trained_config(workdir) or {}).get("data", {}).get("encoder")
    return value if isinstance(value, dict) else None


def trained_sampler(workdir) -> dict | None:
    """The sampler a run recorded for its model (``config["sampler"]``, e.g. a distilled student's
    ``{"method": "euler", "num_steps": 4}``; a DINO-Reg run's one-evaluation ``dino_reg``); None when
    not recorded."""
    cfg = trained_config(workdir) or {}
    if "sampler" in cfg:
        return cfg["sampler"]
    if cfg.get("train", {}).get("objective") == "dino_reg":
        # DINO-Reg's network maps the context to the frame in one evaluation: an ODE sampler would
        # integrate a field it never learned.
        return {"method": "dino_reg", "num_steps": 1}
    if cfg.get("train", {}).get("objective") == "diffusion":
        # NWM's own sampling: DDPM on the 250-step respacing of the training schedule.
        return {"method": "ddpm", "num_steps": 250}
    return None


def load_trained_world_model(workdir, weights: str = "ema"):
    """The world model of a training run: ``<workdir>``, ``<workdir>/checkpoints`` or one ``<step>``
    (the newest step) -> ``(WorldModelConfig, {"params", "constants"}, step folder)``; ``weights`` is
    ``"ema"`` (EMA parameters, what inference uses) or ``"params"`` (the raw trained parameters)."""
    from rae_nwm_jax.model.family import config_from_dict

    if weights not in ("ema", "params"):
        raise InvalidInputError(f"weights must be 'ema' or 'params' for a training checkpoint, got {weights!r}")
    d = Path(workdir).absolute()
    steps = _step_dirs(d)
    if not steps:
        raise InputFileNotFoundError(f"{d} is neither a world-model folder (config.json + variables/) nor a training "
                                "workdir (checkpoints/<step>/state + config)")
    failures = []
    orbax_io.install()
    for step in steps:
        try:
            saved = _saved_config(step)
            if saved is None:
                raise InvalidInputError(f"{step / 'config' / 'metadata'} is missing or not JSON")
            cfg = config_from_dict(saved, str(step / "config"))
            with ocp.StandardCheckpointer() as ckptr:
                state = ckptr.restore(step / "state")
            # A distillation run also keeps its frozen teacher among the constants: not part of the model.
            constants = {k: v for k, v in state["constants"].items() if k != "teacher"}
            leaves = {"params": state["ema_params" if weights == "ema" else "params"], "constants": constants}
        except Exception as e:  # noqa: BLE001 - any read failure means this step is unusable; try the previous
            orbax_io.failed()
            failures.append(f"{step} is unreadable ({type(e).__name__}: {str(e).splitlines()[0][:200] if str(e) else ''})")
            continue
        if failures:
            warnings.warn("; ".join(failures) + f"; using checkpoint {step}", RuntimeWarning, stacklevel=2)
        return cfg, leaves, step
    raise CheckpointError(f"no readable checkpoint in {d}:\n  " + "\n  ".join(failures))
