"""Metric networks in JAX vs hand-written PyTorch references with torchvision's / lpips's names and
random weights (rae_nwm_reference/{inception_v3,lpips_alexnet}.py), saved as the real weight
files' state dicts and read back through the converters; torcheval's FID formula vs scipy."""

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from rae_nwm_jax.eval import pixel_metrics as pm
from rae_nwm_jax.eval.nets import inception
from rae_nwm_jax.eval.nets import torch_weights as tw
from rae_nwm_reference.inception_v3 import random_inception, torcheval_features
from rae_nwm_reference.lpips_alexnet import random_lpips


def _nchw(x):
    return torch.from_numpy(np.ascontiguousarray(x.transpose(0, 3, 1, 2)))


@pytest.fixture(scope="module", autouse=True)
def _torch_one_thread():
    # One torch thread while these run: the suite's workers already share the cores.
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


@pytest.fixture(scope="module")
def inception_home(tmp_path_factory):
    """A TORCH_HOME holding a random torchvision Inception-v3 as inception_v3_google-0cc3c7bd.pth."""
    home = tmp_path_factory.mktemp("torch_home")
    (home / "hub" / "checkpoints").mkdir(parents=True)
    model = random_inception(seed=0)
    sd = model.state_dict()
    torch.save(sd, home / "hub" / "checkpoints" / tw.INCEPTION_FILE)
    return model, sd, home


@pytest.fixture(scope="module")
def lpips_files(tmp_path_factory):
    """Random AlexNet + LPIPS heads saved under the real files' names and keys."""
    home = tmp_path_factory.mktemp("lpips")
    (home / "hub" / "checkpoints").mkdir(parents=True)
    alexnet, model = random_lpips(seed=0, hidden=8)  # the classifier is read and dropped: its width is free
    torch.save(alexnet.state_dict(), home / "hub" / "checkpoints" / tw.ALEXNET_FILE)
    torch.save(model.lin_state_dict(), home / tw.LPIPS_LIN_FILE)
    return model, home


def test_fid_features_are_torchevals_torchvision_inception(inception_home, monkeypatch):
    # torcheval FIDInceptionV3 (bilinear resize, transform_input, fc = identity) on the torch
    # reference vs pixel_metrics.fid_features (file -> converter -> Flax), one non-square image.
    # Both run the network at 107 px instead of torcheval's 299 to fit the CPU test budget: every
    # layer still runs (Mixed_7 on a 2x2 map, where padding conventions show); the resize to 299
    # is checked below. Tolerance: 1e-5 of the features' largest magnitude (float32, two frameworks).
    import functools

    model, _, home = inception_home
    monkeypatch.setattr(inception, "inception_features", functools.partial(inception.inception_features, size=107))
    fn = pm.fid_features(home)
    x = np.random.default_rng(0).uniform(size=(1, 24, 20, 3)).astype(np.float32)
    with torch.no_grad():
        want = torcheval_features(model, _nchw(x), size=107).numpy()
    got = fn(x)
    assert got.shape == (1, inception.FEATURE_DIM) and np.abs(want).max() > 1.0
    np.testing.assert_allclose(got, want, atol=1e-5 * np.abs(want).max())
    assert fn.distance is pm.fid


def test_fid_preprocess_is_bilinear_299_then_transform_input():
    # torch F.interpolate(bilinear, align_corners=False, no antialias) + torchvision _transform_input
    # on an image shrunk along H (where antialiasing would differ) and enlarged along W; atol 1e-6.
    x = np.random.default_rng(1).uniform(size=(1, 320, 200, 3)).astype(np.float32)
    t = F.interpolate(_nchw(x), size=(299, 299), mode="bilinear", align_corners=False)
    mean, std = (0.485, 0.456, 0.406), (0.229, 0.224, 0.225)
    t = torch.cat([t[:, i:i + 1] * (std[i] / 0.5) + (mean[i] - 0.5) / 0.5 for i in range(3)], 1)
    got = np.asarray(inception.fid_preprocess(x))
    np.testing.assert_allclose(got, t.numpy().transpose(0, 2, 3, 1), atol=1e-6)
    assert got.min() > -0.19 and got.max() < 0.43  # [0, 1] fed to transform_input, as torcheval does


def test_inception_converter_names_bad_keys(inception_home):
    _, sd, home = inception_home
    sd = {k: v.numpy() for k, v in sd.items() if not k.endswith("num_batches_tracked")}  # as the 2017 file
    template = tw.inception_template()

    def convert(d):
        return tw.convert_state_dict(d, template, module_key=".".join, unused=tw._INCEPTION_UNUSED,
                                     what="FID Inception-v3", src="f.pth")

    bad = dict(sd)
    del bad["Mixed_6c.branch7x7dbl_3.bn.running_var"]
    bad["Mixed_5b.branch9x9.conv.weight"] = np.zeros(3)
    bad["Conv2d_1a_3x3.conv.weight"] = np.zeros((32, 3, 5, 5), np.float32)
    with pytest.raises(ValueError) as e:
        convert(bad)
    msg = str(e.value)
    assert "missing keys: Mixed_6c.branch7x7dbl_3.bn.running_var;" in msg
    assert "unknown keys: Mixed_5b.branch9x9.conv.weight;" in msg
    assert "wrong shapes: Conv2d_1a_3x3.conv.weight (32, 3, 5, 5)" in msg
    assert "AuxLogits" not in msg and "fc.weight" not in msg and "num_batches" not in msg
    with pytest.raises(pm.MissingWeightsError, match=tw.INCEPTION_FILE) as e:
        tw.load_inception(home)  # a folder without the file
    assert str(home / tw.INCEPTION_FILE) in str(e.value)


def test_lpips_matches_the_lpips_package_forward(lpips_files):
    # lpips.LPIPS(net="alex", v0.1).forward(normalize=True) written in torch vs pixel_metrics.lpips_metric
    # (JAX, jitted, params passed as an argument). 64x64, tolerance 1e-5 absolute (float32).
    model, home = lpips_files
    rng = np.random.default_rng(2)
    a = rng.uniform(size=(3, 64, 64, 3)).astype(np.float32)
    b = rng.uniform(size=(3, 64, 64, 3)).astype(np.float32)
    b[1] = np.clip(a[1] + 0.02 * rng.normal(size=a[1].shape), 0, 1)
    b[2] = a[2]
    with torch.no_grad():
        want = model(_nchw(a), _nchw(b)).reshape(-1).numpy()
    got = pm.lpips_metric(home, home / tw.LPIPS_LIN_FILE)(a, b)
    np.testing.assert_allclose(got, want, atol=1e-5)
    assert want[0] > 10 * want[1] > 0 and got[2] == 0.0


def test_lpips_files_missing_or_wrong_are_named(lpips_files, tmp_path):
    _, home = lpips_files
    ckpt = home / "hub" / "checkpoints"
    with pytest.raises(pm.MissingWeightsError, match=r"lpips/weights/v0.1/alex.pth") as e:
        tw.load_lpips(ckpt, tmp_path)
    assert str(tmp_path / tw.LPIPS_LIN_FILE) in str(e.value)
    with pytest.raises(pm.MissingWeightsError, match=tw.ALEXNET_FILE):
        tw.load_lpips(tmp_path, home)
    torch.save({"lin0.model.1.weight": torch.zeros(1, 64, 1, 1), "lin5.model.1.weight": torch.zeros(1, 8, 1, 1)},
               tmp_path / tw.LPIPS_LIN_FILE)
    with pytest.raises(ValueError, match=r"missing keys: lin1.model.1.weight.*unknown keys: lin5.model.1.weight"):
        tw.load_lpips(ckpt, tmp_path)


def _scipy_fid(x, y):
    import scipy.linalg

    mx, my = x.mean(0), y.mean(0)
    sx, sy = np.cov(x, rowvar=False), np.cov(y, rowvar=False)
    covmean = scipy.linalg.sqrtm(sx @ sy).real
    return np.sum((mx - my) ** 2) + np.trace(sx) + np.trace(sy) - 2 * np.trace(covmean)


def test_torcheval_fid_formula():
    # float64: against scipy's sqrtm closed form (rtol 1e-8). float32: against torcheval's compute()
    # transcribed in torch (float32 states, eigvals of S_r S_f), rtol 1e-4.
    rng = np.random.default_rng(3)
    real = rng.normal(size=(60, 8)) @ rng.normal(size=(8, 8))
    fake = 0.8 * rng.normal(size=(50, 8)) @ rng.normal(size=(8, 8)) + 0.3
    assert inception.torcheval_fid(real, fake) == pytest.approx(_scipy_fid(real, fake), rel=1e-8)
    assert pm.fid(fake, real) == inception.torcheval_fid(real, fake)

    r, f = torch.tensor(real, dtype=torch.float32), torch.tensor(fake, dtype=torch.float32)
    mr, mf = (r.sum(0) / len(r))[None], (f.sum(0) / len(f))[None]
    cr = (r.T @ r - len(r) * mr.T @ mr) / (len(r) - 1)
    cf = (f.T @ f - len(f) * mf.T @ mf) / (len(f) - 1)
    want = ((mr - mf).square().sum() + cr.trace() + cf.trace()
            - 2 * torch.linalg.eigvals(cr @ cf).sqrt().real.sum()).item()
    assert inception.torcheval_fid(real, fake, dtype=np.float32) == pytest.approx(want, rel=1e-4)
    with pytest.raises(ValueError, match=r"\[N >= 2, F\]"):
        inception.torcheval_fid(real[:1], fake)


def test_cem_lpips_score_is_the_authors(lpips_files, tmp_path):
    """eval.planning.LpipsScore vs the authors' planning_eval.py path written in torch on the same
    decoded frames: decode_latent_to_img (nan_to_num, bicubic to the goal size, clamp) then LPIPS to
    the logged goal image; tolerance 1e-5 absolute (float32). The goal tokens play no part."""
    import jax
    import jax.numpy as jnp

    from rae_nwm_jax.encoders.rae_decoder import RAEDecoderConfig, decode_unclamped, init_rae_decoder
    from rae_nwm_jax.eval.planning import LpipsScore

    model, home = lpips_files
    weights = tmp_path / "weights"
    (weights / "torch" / "hub").mkdir(parents=True)
    (weights / "torch" / "hub" / "checkpoints").symlink_to(home / "hub" / "checkpoints")
    (weights / pm.LPIPS_LIN_PATH).parent.mkdir(parents=True)
    (weights / pm.LPIPS_LIN_PATH).symlink_to(home / tw.LPIPS_LIN_FILE)
    cfg = RAEDecoderConfig(in_dim=32, hidden=32, depth=1, heads=2, mlp_dim=64, patch=4, grid=4)  # 16 px frames
    dec = init_rae_decoder(cfg, jax.random.key(0))
    final = jax.random.normal(jax.random.key(1), (3, 16, 32))
    decoded = np.asarray(jax.jit(decode_unclamped, static_argnums=0)(cfg, dec, final))
    with torch.no_grad():  # the authors' decode_latent_to_img, then lpips(pred, goal) with inputs in [0, 1]
        pred = torch.clamp(F.interpolate(torch.nan_to_num(_nchw(decoded)), size=(64, 64), mode="bicubic",
                                         align_corners=False), 0.0, 1.0)
        goal = pred[1:2].clone()  # the goal image is candidate 1's frame: it must score 0
        want = model(pred, goal.expand_as(pred)).reshape(-1).numpy()
    goal_image = jnp.asarray(goal[0].permute(1, 2, 0).numpy())
    score = LpipsScore(cfg)
    variables = {"decoder": dec, "lpips": pm.lpips_params(weights)}
    fn = jax.jit(score)
    got = np.asarray(fn(variables, final, jnp.zeros((16, 32)), {"goal_image": goal_image}))
    np.testing.assert_allclose(got, want, atol=1e-5)
    assert abs(got[1]) < 1e-6 and got[0] > 0 and got[2] > 0
    other = np.asarray(fn(variables, final, jnp.ones((16, 32)), {"goal_image": goal_image}))
    np.testing.assert_array_equal(other, got)
    assert hash(score) == hash(LpipsScore(cfg))  # equal settings share the compiled planner
