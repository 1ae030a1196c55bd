"""``rae-nwm encode``: batching, one compilation per image size, outputs and clear errors."""

import numpy as np
import pytest
from PIL import Image

from rae_nwm_jax import cli
from rae_nwm_jax.encoders import latent_stats
from rae_nwm_jax.api import load_encoder
from rae_nwm_jax.encoders.encoder import encode_image_files

from helpers import count_compilations
from fixtures_torch import make_hf_model


@pytest.fixture(scope="module")
def model_dir(tmp_path_factory):
    folder = tmp_path_factory.mktemp("hf")
    make_hf_model(folder, True, image_size=56)
    return folder


def write_images(folder, sizes, seed=0):
    rng = np.random.default_rng(seed)
    paths = []
    for i, (h, w) in enumerate(sizes):
        paths.append(folder / f"{i}.png")
        Image.fromarray(rng.integers(0, 256, (h, w, 3), dtype=np.uint8)).save(paths[-1])
    return paths


def test_encode_cli_matches_encoder_in_order(tmp_path, model_dir):
    paths = write_images(tmp_path, [(150, 200), (224, 224), (150, 200)])
    out = tmp_path / "tokens.npy"
    assert cli.main(["encode", str(model_dir), *map(str, paths), "--out", str(out), "--batch-size", "2",
                     "--unnormalized"]) == 0
    tokens = np.load(out)
    assert tokens.shape == (3, 256, 32)
    enc = load_encoder(model_dir)
    load = lambda p: np.asarray(Image.open(p), np.float32) / 255.0
    # The CLI groups by size and pads the last batch: the same programs give identical tokens.
    pair = np.asarray(enc.encode(np.stack([load(paths[0]), load(paths[2])])))
    padded = np.asarray(enc.encode(np.stack([load(paths[1]), np.zeros((224, 224, 3), np.float32)])))
    np.testing.assert_array_equal(tokens, np.stack([pair[0], padded[0], pair[1]]))


def test_each_image_size_compiles_once(tmp_path, model_dir):
    enc = load_encoder(model_dir)
    paths = write_images(tmp_path, [(70, 98)] * 5)
    with count_compilations() as first:
        a = encode_image_files(enc, paths, batch_size=2)  # batches of 2, 2, 1 (padded)
    assert len(first) >= 1
    with count_compilations() as again:
        b = encode_image_files(enc, paths[:3], batch_size=2)
        enc.encode(np.zeros((2, 70, 98, 3), np.float32))
    assert len(again) == 0, "same image size and batch size must reuse the compiled encoder"
    np.testing.assert_array_equal(a[:3], b)
    with count_compilations() as other:
        enc.encode(np.zeros((2, 84, 84, 3), np.float32))
    assert len(other) >= 1  # a new input shape does compile: the counter sees compilations


def test_modes_stats_and_no_resize(tmp_path, model_dir):
    paths = write_images(tmp_path, [(112, 84), (112, 84)])
    var = np.full((32, 8, 6), 4.0, np.float32)
    mean = np.ones((32, 8, 6), np.float32)
    latent_stats.save_stats(tmp_path / "stats.npz", mean, var)
    runs = {
        "rae": ["--unnormalized"],
        "hf": ["--mode", "hf"],
        "cls": ["--mode", "cls"],
        "norm": ["--stats", str(tmp_path / "stats.npz")],
    }
    got = {}
    for name, flags in runs.items():
        out = tmp_path / f"{name}.npy"
        assert cli.main(["encode", str(model_dir), *map(str, paths), "--out", str(out), "--no-resize", *flags]) == 0
        got[name] = np.load(out)
    assert got["rae"].shape == (2, 48, 32)
    # The path printed is the path written, whatever its suffix (np.save(path) would add ".npy").
    assert cli.main(["encode", str(model_dir), *map(str, paths), "--out", str(tmp_path / "e.txt"), "--no-resize",
                     "--unnormalized"]) == 0
    assert (tmp_path / "e.txt").is_file() and not (tmp_path / "e.txt.npy").exists()
    np.testing.assert_array_equal(np.load(tmp_path / "e.txt"), got["rae"])
    assert got["hf"].shape == (2, 1 + 4 + 48, 32)
    assert got["cls"].shape == (2, 32)
    np.testing.assert_array_equal(got["cls"], got["hf"][:, 0])
    np.testing.assert_allclose(got["norm"], (got["rae"] - 1.0) / np.sqrt(4.0 + 1e-5), atol=1e-5)


def _run_expecting_error(capsys, argv, message):
    assert cli.main(argv) == 2
    err = capsys.readouterr().err
    assert message in err, err
    assert "Traceback" not in err


def test_bad_input_gives_clear_errors(tmp_path, model_dir, capsys):
    out = str(tmp_path / "t.npy")
    good = write_images(tmp_path, [(56, 56)])[0]
    gray = tmp_path / "gray.png"
    Image.fromarray(np.zeros((56, 56), np.uint8)).save(gray)
    rgba = tmp_path / "rgba.png"
    Image.fromarray(np.zeros((56, 56, 4), np.uint8)).save(rgba)
    corrupt = tmp_path / "corrupt.jpg"
    corrupt.write_bytes(b"not a jpeg at all")
    (tmp_path / "odd").mkdir()
    odd = write_images(tmp_path / "odd", [(100, 100)])[0]
    no_weights = tmp_path / "no_weights"
    no_weights.mkdir()
    (no_weights / "config.json").write_text((model_dir / "config.json").read_text())
    enc = str(model_dir)
    # Authors: the model always sees RAE-normalized tokens, so rae tokens without statistics are
    # refused unless asked for, and asking for raw tokens while giving statistics is a contradiction.
    _run_expecting_error(capsys, ["encode", enc, str(good), "--out", out], "no RAE latent statistics: pass --stats")
    stats = tmp_path / "stats.npz"
    latent_stats.save_stats(stats, np.zeros((32, 4, 4), np.float32), np.ones((32, 4, 4), np.float32))
    _run_expecting_error(capsys, ["encode", enc, str(good), "--out", out, "--unnormalized", "--stats", str(stats)],
                         "--unnormalized asks for raw tokens")
    _run_expecting_error(capsys, ["encode", enc, str(gray), "--out", out, "--unnormalized"], "has mode 'L', not RGB")
    _run_expecting_error(capsys, ["encode", enc, str(rgba), "--out", out, "--unnormalized"], "has mode 'RGBA', not RGB")
    _run_expecting_error(capsys, ["encode", enc, str(corrupt), "--out", out, "--unnormalized"], "could not be read")
    _run_expecting_error(capsys, ["encode", enc, str(tmp_path / "nope.png"), "--out", out, "--unnormalized"], "does not exist")
    _run_expecting_error(capsys, ["encode", enc, str(odd), "--out", out, "--unnormalized", "--no-resize"],
                         "image size 100x100 is not a multiple of the patch size 14")
    _run_expecting_error(capsys, ["encode", str(no_weights), str(good), "--out", out, "--unnormalized"], "has no weights")
    _run_expecting_error(capsys, ["encode", enc, str(good), "--out", out, "--mode", "hf", "--stats", out],
                         "--stats normalizes rae tokens")
    (tmp_path / "mixed").mkdir()
    mixed = write_images(tmp_path / "mixed", [(56, 56), (84, 84)])
    _run_expecting_error(capsys, ["encode", enc, *map(str, mixed), "--out", out, "--unnormalized", "--no-resize"],
                         "tokens of different shapes")


def test_stats_pickle_needing_the_full_unpickler_gets_the_projects_message(tmp_path, model_dir, capsys):
    # numpy arrays inside torch.save: torch's weights-only loader refuses them and advises weights_only=False.
    torch = pytest.importorskip("torch")
    stats = tmp_path / "stat.pt"
    torch.save({"mean": np.zeros((32, 4, 4)), "var": np.ones((32, 4, 4))}, stats)
    good = write_images(tmp_path, [(56, 56)])[0]
    assert cli.main(["encode", str(model_dir), str(good), "--out", str(tmp_path / "t.npy"), "--stats", str(stats)]) == 2
    err = capsys.readouterr().err
    assert str(stats) in err and "beyond tensors and plain containers" in err and ".npz" in err, err
    assert "weights_only" not in err and "Traceback" not in err
