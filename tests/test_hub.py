"""Hub references (rae_nwm_jax.hub) and converted folders' model cards: loading by repo id and
hf:// path from a Hugging Face cache built here (no network), failing at once without it, a local
path winning over a repo id, and the card's license, config, checks and SHA-256."""

import hashlib
import json
import shutil

import huggingface_hub
import jax
import numpy as np
import pytest
import torch
from huggingface_hub import metadata_load

from rae_nwm_jax import folders, hub
from rae_nwm_jax.api import load_encoder, load_world_model
from rae_nwm_jax.cli import main
from rae_nwm_jax.convert.torch_raenwm import convert_raenwm_to_dir
from rae_nwm_jax.encoders.encoder import Encoder
from rae_nwm_jax.encoders.rae_decoder import load_rae_decoder
from rae_nwm_jax.errors import InputError
from fixtures_torch import cdit_state_dict, make_hf_model, save_torch_decoder
from helpers import COMMIT, cache_hub_repo

def _sha256(path):
    return hashlib.sha256(path.read_bytes()).hexdigest()


def _same(a, b):
    jax.tree.map(np.testing.assert_array_equal, a, b)  # also fails on a differing structure


@pytest.fixture(scope="module")
def built(tmp_path_factory):
    """Local folders (a converted world model, a HF DINOv2 folder with a licensed card, a converted
    RAE decoder) and a cache holding them as org/wm (root) and org/bundle (sub-folders, the raw
    checkpoint); then folders converted from the cache through hf:// sources."""
    root = tmp_path_factory.mktemp("hub")
    (root / "src").mkdir()
    torch.save(cdit_state_dict(4), root / "src" / "ckpt.pt")
    convert_raenwm_to_dir(root / "src" / "ckpt.pt", root / "wm")
    make_hf_model(root / "hf", True, layers=1, image_size=28)
    (root / "hf" / "README.md").write_text("---\nlicense: apache-2.0\ntags:\n- vision\n---\n# tiny DINOv2\n")
    (root / "dec_src").mkdir()
    save_torch_decoder(root / "dec_src")
    assert main(["convert", "rae-decoder", str(root / "dec_src" / "model.pt"), str(root / "dec"), "--config",
                 str(root / "dec_src" / "decoder_config.json"), "--license", "mit"]) == 0
    cache = root / "cache"
    cache_hub_repo(cache, "org/wm", {"": root / "wm"})
    cache_hub_repo(cache, "org/bundle", {"dinov2": root / "hf", "decoder": root / "dec",
                                      "raw/ckpt.pt": root / "src" / "ckpt.pt"})
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("HF_HUB_CACHE", str(cache))
        mp.setenv("HF_HUB_OFFLINE", "1")
        assert main(["convert", "raenwm", "hf://org/bundle/raw/ckpt.pt", str(root / "wm_from_hub")]) == 0
        assert main(["convert", "dinov2", "hf://org/bundle/dinov2", str(root / "enc")]) == 0
    cache_hub_repo(cache, "org/enc", {"": root / "enc"})
    return root


@pytest.fixture
def offline(built, monkeypatch):
    monkeypatch.setenv("HF_HUB_CACHE", str(built / "cache"))
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    return built


def test_repo_id_and_hf_paths_load_offline_as_the_local_folders(offline):
    local = load_world_model(offline / "wm")
    for ref in ("org/wm", f"hf://org/wm@{COMMIT}"):
        wm = load_world_model(ref)
        assert wm.cfg == local.cfg and wm.normalized_tokens is True, ref
        _same(wm.variables, local.variables)
    assert str(hub.resolve("hf://org/wm")).endswith(f"models--org--wm/snapshots/{COMMIT}")
    _same(load_encoder("hf://org/bundle/dinov2").params, load_encoder(offline / "hf").params)  # HF folder in memory
    _same(Encoder.load("org/enc").params, load_encoder(offline / "hf").params)  # converted from hf://, loaded by id
    dec_cfg, dec_vars = load_rae_decoder("hf://org/bundle@main/decoder")
    want_cfg, want_vars = load_rae_decoder(offline / "dec")
    assert dec_cfg == want_cfg
    _same(dec_vars, want_vars)
    # A folder written before provenance (the bare marker, no card) still loads.
    old = offline / "old_wm"
    shutil.copytree(offline / "wm", old)
    (old / "README.md").unlink()
    (old / folders.MARKER).write_text(json.dumps({"kind": "world_model", "version": 1}))
    assert folders.read_marker(old) == {"kind": "world_model", "version": 1}
    _same(load_world_model(old).variables, local.variables)


def test_a_local_path_wins_over_the_repo_id_of_its_spelling(offline, monkeypatch):
    monkeypatch.chdir(offline)
    shutil.copytree(offline / "wm", offline / "org" / "wm")
    assert hub.parse("org/wm") is None and hub.parse("org/other") == hub.HubRef("org/other")
    assert load_world_model("org/wm").source == "world-model folder org/wm"
    assert "snapshots" in load_world_model("hf://org/wm").source  # hf:// always means the Hub


@pytest.mark.parametrize("online", [False, True], ids=["HF_HUB_OFFLINE", "no_network"])
def test_without_the_cache_it_fails_at_once_naming_repo_and_command(offline, monkeypatch, online, capsys):
    monkeypatch.setenv("HF_HUB_CACHE", str(offline / "empty_cache"))
    if online:  # a refused connection stands for no network; nothing leaves this machine
        monkeypatch.setenv("HF_HUB_OFFLINE", "0")
        monkeypatch.setattr(huggingface_hub.constants, "HF_HUB_OFFLINE", False)
        monkeypatch.setenv("HF_ENDPOINT", "http://127.0.0.1:9")
    import socket

    attempts, connect = [], socket.socket.connect

    def counted(sock, address):
        attempts.append(address)
        return connect(sock, address)

    monkeypatch.setattr(socket.socket, "connect", counted)
    with pytest.raises(InputError) as e:
        load_world_model("org/absent@v2")
    msg = str(e.value)
    assert "org/absent" in msg and "revision v2" in msg and "hf download org/absent --revision v2" in msg
    assert ("HF_HUB_OFFLINE" in msg) != online and ("downloading it failed" in msg) == online
    assert main(["convert", "raenwm", "hf://org/absent/raw/ckpt.pt", str(offline / "nothing")]) == 2
    assert "hf download org/absent --include 'raw/ckpt.pt*'" in capsys.readouterr().err
    # "At once": one connection attempt per lookup (two lookups above), no retry loop or backoff
    # against an unreachable Hub; none at all offline. Counted, not timed.
    assert len(attempts) <= (2 if online else 0), attempts
    monkeypatch.setenv("HF_HUB_CACHE", str(offline / "cache"))  # the repo is cached, the path inside it is not
    with pytest.raises(InputError, match="no 'missing/sub'") as e:
        load_world_model("hf://org/wm/missing/sub")
    assert ("HF_HUB_OFFLINE" in str(e.value)) != online


def test_model_cards_and_source_hashes(offline):
    wm_card, marker = offline / "wm" / "README.md", folders.read_marker(offline / "wm")
    meta = metadata_load(wm_card)
    assert meta["license"] == "other" and meta["library_name"] == "rae-nwm-jax" and "world-model" in meta["tags"]
    src = offline / "src" / "ckpt.pt"
    assert marker["source"]["path"] == str(src) and marker["source"]["files"] == {"ckpt.pt": {"sha256": _sha256(src)}}
    text = wm_card.read_text()
    assert _sha256(src) in text and '"hidden": 48' in text and "license of the source weights is not known" in text
    assert "max-abs difference 0 over the" in text and "RoPE buffers feat_rope.freqs_cos" in text

    hub_marker = folders.read_marker(offline / "wm_from_hub")
    assert hub_marker["source"] == {"repo": "org/bundle", "revision": "main", "commit": COMMIT, "path_in_repo": "raw/ckpt.pt",
                                    "files": {"raw/ckpt.pt": {"sha256": _sha256(src)}}, "command": "rae-nwm convert raenwm"}
    assert metadata_load(offline / "wm_from_hub" / "README.md")["base_model"] == "org/bundle"
    assert json.loads((offline / "wm_from_hub" / "config.json").read_text())["source"] == "hf://org/bundle/raw/ckpt.pt"

    enc = folders.read_marker(offline / "enc")
    assert enc["license"] == "apache-2.0" and "model card" in enc["license_from"]  # taken from the source's card
    assert enc["source"]["files"]["dinov2/model.safetensors"]["sha256"] == _sha256(offline / "hf" / "model.safetensors")
    assert metadata_load(offline / "dec" / "README.md")["license"] == "mit"  # --license
    dec_files = folders.read_marker(offline / "dec")["source"]["files"]
    assert dec_files["model.pt"]["sha256"] == _sha256(offline / "dec_src" / "model.pt") and len(dec_files) == 2
