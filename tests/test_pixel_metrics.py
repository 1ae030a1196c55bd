"""Pixel metrics: every weight file and package is user-supplied, so each missing piece must give
an error naming the file or package to supply; the authors' DreamSim preprocessing; the FID
reduction. The JAX networks' parity tests are in test_metric_nets.py."""

import importlib.util

import numpy as np
import pytest

from rae_nwm_jax.api import load_encoder
from rae_nwm_jax.eval import pixel_metrics as pm


def _hub(tmp_path, filename):
    d = tmp_path / "hub" / "checkpoints"
    d.mkdir(parents=True, exist_ok=True)
    (d / filename).write_bytes(b"not real weights")
    return tmp_path


@pytest.mark.parametrize("loader, filename", [(lambda home: pm.lpips_metric(home, None), pm.ALEXNET_FILE),
                                              (pm.fid_features, pm.INCEPTION_FILE),
                                              (pm.pytorch_fid_features, pm.PYTORCH_FID_FILE)])
def test_missing_weight_file_is_named(tmp_path, loader, filename):
    with pytest.raises(pm.MissingWeightsError, match=filename) as e:
        loader(tmp_path)
    assert str(tmp_path / "hub" / "checkpoints" / filename) in str(e.value)
    with pytest.raises(pm.MissingWeightsError, match="TORCH_HOME"):
        loader(None)


def test_fid_defaults_to_torchvision_weights_not_pytorch_fid():
    # docs/protocol.md#fid: the authors' FID is torcheval's, on torchvision's Inception weights.
    assert pm.INCEPTION_FILE == "inception_v3_google-0cc3c7bd.pth"
    assert pm.PYTORCH_FID_FILE.startswith("pt_inception-2015-12-05")
    assert "fid" in pm.METRICS and "fid_pytorch_fid" in pm.METRICS


def test_missing_lpips_heads_are_named(tmp_path):
    home = _hub(tmp_path / "torch", pm.ALEXNET_FILE)
    with pytest.raises(pm.MissingWeightsError, match="lpips/weights/v0.1/alex.pth") as e:
        pm.load_metrics(tmp_path, names=("lpips",))
    assert str(tmp_path / pm.LPIPS_LIN_PATH) in str(e.value)
    assert home.is_dir()


def test_missing_package_is_named(tmp_path):
    if importlib.util.find_spec("pytorch_fid") is not None:
        pytest.skip("pytorch_fid is installed here")
    with pytest.raises(ImportError, match="pip install pytorch-fid"):
        pm.pytorch_fid_features(_hub(tmp_path, pm.PYTORCH_FID_FILE))


def test_load_metrics_rejects_unknown_names_and_reports_the_first_missing_file(tmp_path):
    with pytest.raises(ValueError, match="ssim"):
        pm.load_metrics(tmp_path, names=("ssim",))
    with pytest.raises(pm.MissingWeightsError, match=pm.ALEXNET_FILE):
        pm.load_metrics(tmp_path)


def test_channels_last_images_become_nchw():
    img = np.random.default_rng(0).uniform(size=(2, 5, 7, 3)).astype(np.float32)
    t = pm._to_torch(img, True, "cpu").numpy()
    assert t.shape == (2, 3, 5, 7)
    np.testing.assert_allclose(t[1, 2, 4, 6], img[1, 4, 6, 2] * 2 - 1)
    with pytest.raises(ValueError, match=r"\[B, H, W, 3\]"):
        pm._to_torch(img[..., :2], False, "cpu")


def test_dreamsim_preprocess_is_the_authors_pil_path():
    # The authors' evaluate.py: preprocess(to_pil(x)) per image, written out with the real ops:
    # ToPILImage = x.mul(255).byte() (torch), dreamsim's preprocess = PIL convert("RGB") ->
    # resize((224, 224), BICUBIC) -> ToTensor (uint8 / 255). Exact equality.
    import torch
    from PIL import Image

    rng = np.random.default_rng(4)
    for shape in ((2, 256, 256, 3), (1, 48, 64, 3)):
        x = ((rng.integers(0, 255, size=shape) + 0.7) / 255).astype(np.float32)  # truncation != rounding
        want = []
        for im in torch.from_numpy(x.transpose(0, 3, 1, 2).copy()):
            u8 = im.mul(255).byte().numpy().transpose(1, 2, 0)
            pil = Image.fromarray(u8).convert("RGB").resize((224, 224), Image.BICUBIC)
            want.append(torch.from_numpy(np.array(pil)).permute(2, 0, 1).float().div(255).numpy())
        got = pm.dreamsim_preprocess(x)
        assert got.shape == (shape[0], 3, 224, 224) and got.dtype == np.float32
        np.testing.assert_array_equal(got, np.stack(want))
    rounded = pm.dreamsim_preprocess(np.round(x * 255) / 255)
    assert np.abs(rounded - got).max() > 0.5 / 255  # the test images do tell truncation from rounding


def test_fid_of_shifted_features_is_the_squared_shift():
    # Same covariance, means differ by c: the Frechet distance is |c|^2 (rtol 1e-9, float64; the
    # trace terms cancel up to round-off in torcheval's eigenvalue form too).
    x = np.random.default_rng(0).normal(size=(500, 4))
    c = np.array([1.0, -2.0, 0.5, 0.0])
    assert pm.fid(x, x + c) == pytest.approx(np.sum(c ** 2), rel=1e-9)
    assert pm.fid(x, x) == pytest.approx(0.0, abs=1e-9)


def _dinov2_folder(path, registers=0):
    import transformers

    # A 518 px position table (37x37), as facebook/dinov2-base's: scoring at 224 px resamples it.
    kw = dict(hidden_size=32, num_hidden_layers=1, num_attention_heads=2, intermediate_size=64, patch_size=14,
              image_size=518)
    if registers:
        model = transformers.Dinov2WithRegistersModel(
            transformers.Dinov2WithRegistersConfig(num_register_tokens=registers, **kw))
    else:
        model = transformers.Dinov2Model(transformers.Dinov2Config(**kw))
    model.save_pretrained(path)
    return model.eval()


def test_image_dino_metric_is_the_authors(tmp_path):
    # Against the authors' evaluate.py DINOMetric written out in torch on the same random-weight
    # DINOv2 without registers: antialiased bicubic to 224, ImageNet mean/std, patch tokens after the
    # final LayerNorm with affine, mean over tokens of 1 - cos. Their network is torch.hub's
    # dinov2_vitb14, whose 37x37 position table is resampled to 16x16 by facebookresearch/dinov2's
    # interpolate_pos_encoding (rae_nwm_reference.dinov2_hub), not by transformers' own: the reference
    # runs the transformers model with that table. Tolerance 1e-4 (float32, two frameworks).
    import torch
    import torch.nn.functional as F

    from rae_nwm_reference.dinov2_hub import interpolate_pos_encoding

    model = _dinov2_folder(tmp_path / "dino")
    table = model.embeddings.position_embeddings.detach()
    model.embeddings.interpolate_pos_encoding = lambda emb, h, w: interpolate_pos_encoding(table, h // 14)
    fn = pm.dino_image_metric(tmp_path / "dino", load_encoder)
    rng = np.random.default_rng(0)
    pred, gt = rng.uniform(size=(2, 2, 256, 256, 3)).astype(np.float32)
    gt[1] = pred[1]
    mean = torch.tensor([0.485, 0.456, 0.406]).view(1, 3, 1, 1)
    std = torch.tensor([0.229, 0.224, 0.225]).view(1, 3, 1, 1)

    def feats(x):
        x = F.interpolate(torch.from_numpy(x.transpose(0, 3, 1, 2)), size=(224, 224), mode="bicubic",
                          align_corners=False, antialias=True)
        with torch.no_grad():
            out = model(pixel_values=(x - mean) / std).last_hidden_state[:, 1:]
        return F.normalize(out, dim=-1)

    want = (1 - (feats(pred) * feats(gt)).sum(-1)).mean(-1).numpy()
    got = fn(pred, gt)
    np.testing.assert_allclose(got, want, atol=1e-4)
    assert got[0] > 1e-3 and abs(got[1]) < 1e-5
    _dinov2_folder(tmp_path / "reg", registers=4)
    with pytest.raises(ValueError, match="without registers"):
        pm.dino_image_metric(tmp_path / "reg", load_encoder)
    with pytest.raises(pm.MissingWeightsError, match="facebook/dinov2-base"):
        pm.dino_image_metric(tmp_path / "nothing", load_encoder)


def test_images_are_compared_after_the_authors_png_round_trip():
    # Authors' infer.py: predictions resized to 224 with torch bicubic (no antialias), clamped,
    # `(x * 255).astype(uint8)`; truth: ToTensor -> Normalize(0.5, 0.5) -> x * 0.5 + 0.5 -> same save.
    import torch
    import torch.nn.functional as F

    from rae_nwm_jax.eval.open_loop import saved_prediction, saved_truth

    rng = np.random.default_rng(1)
    pred = rng.uniform(-0.1, 1.1, size=(2, 256, 256, 3)).astype(np.float32)
    t = F.interpolate(torch.from_numpy(pred.transpose(0, 3, 1, 2)), size=(224, 224), mode="bicubic",
                      align_corners=False).clamp(0, 1)
    want = (t.numpy().transpose(0, 2, 3, 1) * 255).astype(np.uint8).astype(np.float32) / 255
    got = saved_prediction(pred, 224)
    assert np.mean(got != want) < 1e-3 and np.abs(got - want).max() <= 1 / 255 + 1e-7  # float ties at a level
    frames = np.arange(256, dtype=np.uint8).reshape(1, 16, 16, 1).repeat(3, -1)
    x = torch.from_numpy(frames.transpose(0, 3, 1, 2).astype(np.float32) / 255)
    x = ((x - 0.5) / 0.5) * 0.5 + 0.5
    want = (x.clamp(0, 1).numpy().transpose(0, 2, 3, 1) * 255).astype(np.uint8).astype(np.float32) / 255
    np.testing.assert_array_equal(saved_truth(frames), want)


def test_rollout_predictions_are_scored_as_the_authors_save_and_resize_them():
    # Authors' infer.py generate_rollout saves each decoded step at its own size (256 px) as a PNG
    # (`(x * 255).astype(uint8)` after clamping); evaluate.py resizes a prediction of another size
    # than the logged frame with torch bicubic WITH antialias to 224, in float. Tolerance: float32
    # resize arithmetic (torch's kernel against the matrices), 5e-6; the direct mode's path differs.
    import torch
    import torch.nn.functional as F

    from rae_nwm_jax.eval.open_loop import saved_prediction

    rng = np.random.default_rng(2)
    pred = rng.uniform(-0.1, 1.1, size=(2, 256, 256, 3)).astype(np.float32)
    png = torch.from_numpy((np.clip(pred, 0, 1) * 255).astype(np.uint8).astype(np.float32).transpose(0, 3, 1, 2) / 255)
    want = F.interpolate(png, size=(224, 224), mode="bicubic", align_corners=False, antialias=True)
    got = saved_prediction(pred, 224, mode="rollout")
    np.testing.assert_allclose(got, want.numpy().transpose(0, 2, 3, 1), atol=5e-6, rtol=0)
    assert np.abs(got - saved_prediction(pred, 224)).max() > 0.05  # not the direct-prediction path
    with pytest.raises(ValueError, match="'time' or 'rollout'"):
        saved_prediction(pred, 224, mode="other")
