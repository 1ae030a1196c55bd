"""The converted-model folder: one layout for the encoder, the RAE decoder and the world model.

    DIR/rae_nwm_jax.json  {"kind": "encoder" | "rae_decoder" | "world_model", "version": 1}
    DIR/config.json       the model's config (the encoder's: the Hugging Face config, unchanged)
    DIR/<arrays>/         an orbax checkpoint of numpy arrays: params/ (encoder), variables/ (others)
    DIR/...               what a kind adds beside them (the encoder's stats.npz)
    DIR/README.md         converted folders: a Hugging Face model card (``model_card``), so the
                          folder can be pushed to the Hub as it is

A converted folder's marker also records its :class:`Provenance`: the source (file or repo,
revision and commit), each source file's SHA-256, the license and what the conversion checked.

Folders written before the marker existed still read: an encoder marked ``rae_nwm_encoder.json``,
and ``config.json`` + ``variables/`` (a world model when the config has a ``"model"`` section, else
an RAE decoder). Reading a folder of another kind fails naming what it is and how to make the
right one.
"""

from __future__ import annotations

import dataclasses
import hashlib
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
    "sd_vae": ("variables", "converted SD VAE", "rae-nwm convert sd-vae SRC OUT"),
}
_LEGACY_ENCODER_MARKER = "rae_nwm_encoder.json"


def folder_kind(path) -> str | None:
    """The kind of model folder at ``path``, or None (not a folder, a Hugging Face folder, ...)."""
    d = Path(path)
    if (d / MARKER).is_file():
        kind = read_marker(d).get("kind")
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


def save_folder(out, kind: str, config_json: str, arrays, provenance: Provenance | None = None) -> Path:
    """Write a ``kind`` folder: the marker, ``config.json`` (text as given) and the arrays' checkpoint;
    with a ``provenance`` also the model card ``README.md`` and the provenance in the marker."""
    import jax
    import numpy as np
    import orbax.checkpoint as ocp

    sub = KINDS[kind][0]
    out = Path(out).absolute()
    out.mkdir(parents=True, exist_ok=True)
    (out / "config.json").write_text(config_json)
    with ocp.StandardCheckpointer() as ckptr:
        ckptr.save(out / sub, jax.tree.map(np.asarray, arrays), force=True)
    marker = {"kind": kind, "version": VERSION}
    if provenance is not None:
        marker.update(provenance.to_json())
        (out / "README.md").write_text(model_card(kind, config_json, provenance))
    (out / MARKER).write_text(json.dumps(marker, indent=2) + "\n")
    return out


def read_marker(folder) -> dict:
    """The folder's marker: ``kind``, ``version`` and, for converted folders, the provenance fields
    (``source``, ``license``, ``checks``, ``parity``); ``{}`` for folders from before the marker."""
    path = Path(folder) / MARKER
    if not path.is_file():
        return {}
    try:
        marker = json.loads(path.read_text())
    except ValueError:
        marker = None
    if not isinstance(marker, dict):
        raise InvalidInputError(f"{path} is not valid JSON; re-create the folder")
    return marker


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

    from rae_nwm_jax.orbax_io import orbax_read

    sub, name, command = Path(folder) / KINDS[kind][0], KINDS[kind][1], KINDS[kind][2]
    try:
        with orbax_read(), ocp.StandardCheckpointer() as ckptr:
            return ckptr.restore(sub, target) if target is not None else ckptr.restore(sub)
    except (ValueError, OSError, KeyError) as e:  # what orbax / TensorStore raise for damaged files
        first = str(e).strip().splitlines()[0][:300] if str(e).strip() else type(e).__name__
        raise InvalidInputError(f"{name} folder {Path(folder)}: its {KINDS[kind][0]}/ checkpoint is unreadable "
                                f"(truncated, damaged or not matching config.json: {first}); create it again with `{command}`") from e


def read_folder(path, kind: str) -> tuple[dict, dict]:
    """``(config.json, arrays as saved)`` of a ``kind`` folder."""
    d = check_folder(path, kind)
    return read_config(d), restore_arrays(d, kind)


# ---------------------------------------------------------------------------------------------
# Provenance and the model card of converted folders.


def sha256_of(path) -> str:
    """The file's SHA-256 (hex digest), read in 1 MiB blocks (a progress bar for large files)."""
    from tqdm import tqdm

    path = Path(path)
    digest = hashlib.sha256()
    size = path.stat().st_size
    with open(path, "rb") as f, tqdm(total=size, unit="B", unit_scale=True, desc=f"sha256 {path.name}",
                                     disable=size < 2**28, leave=False) as bar:
        while block := f.read(2**20):
            digest.update(block)
            bar.update(len(block))
    return digest.hexdigest()


@dataclasses.dataclass(frozen=True)
class Provenance:
    """Where a converted folder came from and what its conversion checked.

    ``source``: ``{"path"}`` or ``{"repo", "revision", "commit", "path_in_repo"}`` (``hub.Located.describe``);
    ``files``: each source file (name relative to the source) -> its SHA-256; ``license``: a Hugging Face
    license identifier and ``license_from`` where it was taken from; ``checks``: what the converter
    verified, with its measured figures; ``parity``: the max-abs difference against the PyTorch
    source if the conversion measured one, else what was and was not compared."""

    command: str
    source: dict
    files: dict
    license: str
    license_from: str
    checks: tuple = ()
    parity: str = ""
    tags: tuple = ()

    def to_json(self) -> dict:
        return {"source": {**self.source, "files": {n: {"sha256": h} for n, h in self.files.items()},
                           "command": self.command},
                "license": self.license, "license_from": self.license_from,
                "checks": list(self.checks), "parity": self.parity}


UNKNOWN_LICENSE = "other"
_LOADERS = {
    "encoder": "from rae_nwm_jax import load_encoder\nencoder = load_encoder({ref!r})",
    "rae_decoder": ("from rae_nwm_jax.encoders.rae_decoder import load_rae_decoder\n"
                    "cfg, variables = load_rae_decoder({ref!r})"),
    "world_model": "from rae_nwm_jax import load_world_model\nwm = load_world_model({ref!r})",
    "sd_vae": "from rae_nwm_jax.encoders.sd_vae import SDVAE\nvae = SDVAE.load({ref!r})",
}
_TITLES = {"encoder": "DINOv2 encoder", "rae_decoder": "RAE pixel decoder", "world_model": "RAE-NWM world model (CDiT-DH)",
           "sd_vae": "Stable Diffusion VAE (AutoencoderKL)"}


def card_license(*cards) -> tuple[str, str] | None:
    """``(license, where from)`` out of the first of ``cards`` (model-card ``README.md`` paths) whose
    YAML front matter has a ``license`` field, or None."""
    from huggingface_hub import metadata_load

    for card in cards:
        if card is None or not Path(card).is_file():
            continue
        try:
            meta = metadata_load(card) or {}
        except Exception:  # noqa: BLE001 -- a malformed card only means no license is known from it
            continue
        if meta.get("license"):
            return str(meta["license"]), f"the source's model card ({card})"
    return None


def model_card(kind: str, config_json: str, prov: Provenance) -> str:
    """A Hugging Face model card: YAML front matter (license, library_name, tags, base_model), then
    the source with its files' SHA-256, the config, the checks and parity, and the license."""
    name = KINDS[kind][1]
    tags = ["rae-nwm-jax", "jax", "flax", *prov.tags]
    front = [f"license: {json.dumps(prov.license)}", 'library_name: "rae-nwm-jax"', "tags:",
             *(f"- {json.dumps(t)}" for t in dict.fromkeys(tags))]
    src = prov.source
    if "repo" in src:
        front.append(f"base_model: {json.dumps(src['repo'])}")
        inside = f", path `{src['path_in_repo']}`" if src.get("path_in_repo") else ""
        where = (f"Hugging Face repo [`{src['repo']}`](https://huggingface.co/{src['repo']}), revision "
                 f"`{src['revision']}` (commit `{src['commit']}`){inside}")
    else:
        where = f"local path `{src['path']}`"
    files = "\n".join(f"| `{n}` | `{h}` |" for n, h in prov.files.items())
    checks = "\n".join(f"- {c}" for c in prov.checks) or "- none recorded"
    if prov.license == UNKNOWN_LICENSE:
        lic = (f"`{prov.license}`: {prov.license_from}. The license of the source weights is not known here; "
               "check the source's terms and set it (`--license`) before publishing.")
    else:
        lic = f"`{prov.license}`, {prov.license_from}. The terms of the source weights apply to this conversion."
    return "\n".join([
        "---", *front, "---", "",
        f"# {_TITLES[kind]} for rae-nwm-jax", "",
        f"A {name} folder written by `{prov.command}`, in rae-nwm-jax's folder format (`{MARKER}`, "
        f"`config.json`, the orbax checkpoint `{KINDS[kind][0]}/`). Load it from its Hub repo or a local copy:", "",
        "```python", _LOADERS[kind].format(ref="hf://<org>/<name>"), "```", "",
        "## Source", "", f"Converted from the {where}.", "", "| file | SHA-256 |", "|---|---|", files, "",
        "## Config", "", "```json", config_json.strip(), "```", "",
        "## Checks", "", checks, "", f"Parity: {prov.parity or 'not measured by this conversion.'}", "",
        "## License", "", lic, "",
    ])
