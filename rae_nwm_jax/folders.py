"""The converted-model folder: one layout for the encoder, the RAE decoder and the world model.

    DIR/rae_nwm_jax.json  {"kind": "encoder" | "rae_decoder" | "world_model", "version": 1}
    DIR/config.json       the model's config (the encoder's: the Hugging Face config, unchanged)
    DIR/<arrays>/         an orbax checkpoint of numpy arrays: params/ (encoder), variables/ (others)
    DIR/...               what a kind adds beside them (the encoder's stats.npz)

Folders written before the marker existed still read: an encoder marked ``rae_nwm_encoder.json``,
and ``config.json`` + ``variables/`` (a world model when the config has a ``"model"`` section, else
an RAE decoder). Reading a folder of another kind fails naming what it is and how to make the
right one.
"""

from __future__ import annotations

import json
from pathlib import Path

from rae_nwm_jax.errors import InputFileNotFoundError, InvalidInputError

MARKER = "rae_nwm_jax.json"
VERSION = 1
# kind -> (arrays folder, what the folder is called in messages, the command that writes one)
KINDS = {
    "encoder": ("params", "converted DINOv2 encoder", "rae-nwm convert dinov2 SRC OUT"),
    "rae_decoder": ("variables", "converted RAE decoder", "rae-nwm convert rae-decoder model.pt OUT"),
    "world_model": ("variables", "world-model", "rae-nwm convert raenwm SRC.pth.tar OUT"),
}
_LEGACY_ENCODER_MARKER = "rae_nwm_encoder.json"


def folder_kind(path) -> str | None:
    """The kind of model folder at ``path``, or None (not a folder, a Hugging Face folder, ...)."""
    d = Path(path)
    if (d / MARKER).is_file():
        try:
            kind = json.loads((d / MARKER).read_text()).get("kind")
        except (ValueError, AttributeError):
            raise InvalidInputError(f"{d / MARKER} is not valid JSON; re-create the folder") from None
        if kind not in KINDS:
            raise InvalidInputError(f"{d / MARKER}: unknown folder kind {kind!r}; known: {sorted(KINDS)}")
        return kind
    if (d / _LEGACY_ENCODER_MARKER).is_file():
        return "encoder"
    if (d / "config.json").is_file() and (d / "variables").is_dir():
        try:
            config = json.loads((d / "config.json").read_text())
        except ValueError:
            return None
        return "world_model" if isinstance(config, dict) and "model" in config else "rae_decoder"
    return None


def save_folder(out, kind: str, config_json: str, arrays) -> Path:
    """Write a ``kind`` folder: the marker, ``config.json`` (text as given) and the arrays' checkpoint."""
    import jax
    import numpy as np
    import orbax.checkpoint as ocp

    sub = KINDS[kind][0]
    out = Path(out).absolute()
    out.mkdir(parents=True, exist_ok=True)
    (out / "config.json").write_text(config_json)
    with ocp.StandardCheckpointer() as ckptr:
        ckptr.save(out / sub, jax.tree.map(np.asarray, arrays), force=True)
    (out / MARKER).write_text(json.dumps({"kind": kind, "version": VERSION}) + "\n")
    return out


def check_folder(path, kind: str) -> Path:
    """``path`` as an absolute folder of ``kind``; else an error naming what it is and what to run."""
    d = Path(path).absolute()
    sub, name, command = KINDS[kind]
    if not d.is_dir():
        raise InputFileNotFoundError(f"{name} folder {d} does not exist; create one with `{command}`")
    found = folder_kind(d)
    if found != kind:
        what = f"a {KINDS[found][1]} folder" if found else "not a model folder"
        raise InvalidInputError(f"{d} is {what}, not a {name} folder (config.json, {sub}/ and {MARKER}); "
                                f"create one with `{command}`")
    if not (d / sub).is_dir():
        raise InputFileNotFoundError(f"{name} folder {d} has no {sub}/ checkpoint; create it again with `{command}`")
    return d


def read_config(folder) -> dict:
    """The folder's ``config.json``; unreadable JSON is an error naming the file."""
    path = Path(folder) / "config.json"
    try:
        return json.loads(path.read_text())
    except ValueError as e:
        raise InvalidInputError(f"{path} is not valid JSON ({e})") from None


def restore_arrays(folder, kind: str, target=None):
    """The arrays of a checked ``kind`` folder; ``target``: a pytree of arrays whose structure, shapes
    and dtypes the restore follows (None: as saved)."""
    import orbax.checkpoint as ocp

    sub = Path(folder) / KINDS[kind][0]
    with ocp.StandardCheckpointer() as ckptr:
        return ckptr.restore(sub, target) if target is not None else ckptr.restore(sub)


def read_folder(path, kind: str) -> tuple[dict, dict]:
    """``(config.json, arrays as saved)`` of a ``kind`` folder."""
    d = check_folder(path, kind)
    return read_config(d), restore_arrays(d, kind)
