"""Pixel metrics: the packages and weights are user-supplied, so what is tested here is that each
missing piece gives an error naming the file or package to supply, and the FID reduction."""

import importlib.util

import numpy as np
import pytest

from rae_nwm_jax.eval import pixel_metrics as pm


def _hub(tmp_path, filename):
    d = tmp_path / "hub" / "checkpoints"
    d.mkdir(parents=True, exist_ok=True)
    (d / filename).write_bytes(b"not real weights")
    return tmp_path


@pytest.mark.parametrize("loader, filename", [(pm.lpips_metric, pm.ALEXNET_FILE),
                                              (pm.fid_features, pm.FID_INCEPTION_FILE)])
def test_missing_weight_file_is_named(tmp_path, loader, filename):
    with pytest.raises(pm.MissingWeightsError, match=filename) as e:
        loader(tmp_path)
    assert str(tmp_path / "hub" / "checkpoints" / filename) in str(e.value)
    with pytest.raises(pm.MissingWeightsError, match="TORCH_HOME"):
        loader(None)


def test_missing_dreamsim_cache_is_named(tmp_path):
    with pytest.raises(pm.MissingWeightsError, match="ensemble_lora"):
        pm.dreamsim_metric(tmp_path)


@pytest.mark.parametrize("loader, filename, module, pip_name", [
    (pm.lpips_metric, pm.ALEXNET_FILE, "lpips", "lpips"),
    (pm.fid_features, pm.FID_INCEPTION_FILE, "pytorch_fid", "pytorch-fid"),
])
def test_missing_package_is_named(tmp_path, loader, filename, module, pip_name):
    if importlib.util.find_spec(module) is not None:
        pytest.skip(f"{module} is installed here")
    with pytest.raises(ImportError, match=f"pip install {pip_name}"):
        loader(_hub(tmp_path, filename))


def test_missing_dreamsim_package_is_named(tmp_path):
    if importlib.util.find_spec("dreamsim") is not None:
        pytest.skip("dreamsim is installed here")
    (tmp_path / pm.DREAMSIM_DIR).mkdir()
    with pytest.raises(ImportError, match="pip install dreamsim"):
        pm.dreamsim_metric(tmp_path)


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


def test_fid_of_shifted_features_is_the_squared_shift():
    # Same covariance, means differ by c: the Frechet distance is |c|^2 exactly (rtol 1e-9, float64).
    x = np.random.default_rng(0).normal(size=(500, 4))
    c = np.array([1.0, -2.0, 0.5, 0.0])
    assert pm.fid(x, x + c) == pytest.approx(np.sum(c ** 2), rel=1e-9)
    assert pm.fid(x, x) == pytest.approx(0.0, abs=1e-9)
