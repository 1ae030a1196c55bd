"""MiDaS DPT_Large depth consistency (docs/protocol.md#depth-l1; the authors' ``evaluate.py``
``DepthConsistencyMetric``): a tiny random-weight DPT against the hand-written torch MiDaS
reference (``rae_nwm_reference/midas_dpt.py``, real checkpoint key names), the converter's key
checks, the missing-file error, and the full DPT_Large parameter shapes against the checkpoint's
key set (shapes only: ``jax.eval_shape`` and torch's meta device, nothing full-size runs)."""

import dataclasses

import jax
import numpy as np
import pytest
import torch

from rae_nwm_jax.errors import InvalidInputError
from rae_nwm_jax.eval.nets import midas
from rae_nwm_jax.eval.nets.torch_weights import MissingWeightsError
from rae_nwm_reference.midas_dpt import DPTDepth, depth_l1, randomize_

# DPT_Large's structure (patch 16, 4 hooked blocks, project readout, x4/x2/x1/x1/2 reassembly, 4 fusion
# blocks, the head) at tiny widths. The metric's 80 px input is a 5x5 patch grid against a 4x4 position
# table, so MiDaS's bilinear position resize and odd feature-map sizes (5 -> 3 at stage 4) are exercised.
TINY = midas.MidasConfig(width=32, depth=4, heads=2, mlp_dim=64, patch_size=16, pos_grid=4, hooks=(0, 1, 2, 3),
                         reassemble=(8, 16, 32, 32), features=16, head_features=8, num_classes=5, input_size=80)


def _torch_kwargs(cfg: midas.MidasConfig) -> dict:
    kw = dataclasses.asdict(cfg)
    kw.pop("input_size")
    return kw


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    """The torch reference with random weights, its state dict, and a TORCH_HOME holding it as
    ``hub/checkpoints/dpt_large_384.pt`` (where torch.hub caches the real file)."""
    model = randomize_(DPTDepth(**_torch_kwargs(TINY)), seed=0).eval()
    home = tmp_path_factory.mktemp("torch_home")
    (home / "hub" / "checkpoints").mkdir(parents=True)
    torch.save(model.state_dict(), home / "hub" / "checkpoints" / midas.CHECKPOINT_FILE)
    return model, model.state_dict(), home


def test_depth_and_metric_match_torch_midas(tiny):
    """Loaded from the file, the JAX DPT gives the torch reference's depth maps (to 1e-4 of the map's
    range) after the authors' preprocessing (bicubic antialias resize to 80, (x - 0.5) / 0.5), and
    the authors' metric (per-image min-max normalization, L1 mean) to 1e-5 absolute, per image and
    as evaluate.py's batch scalar; the image-metric factory returns the same values."""
    model, _, home = tiny
    params = midas.load_midas(home, TINY)
    g = torch.Generator().manual_seed(1)
    pred, truth = torch.rand(2, 3, 56, 48, generator=g), torch.rand(2, 3, 56, 48, generator=g)
    ref_scalar, ref_per_image, ref_depth = depth_l1(model, pred, truth, TINY.input_size)
    ref_depth = ref_depth.numpy()
    assert ref_depth.max() - ref_depth.min() > 1.0  # a depth map with structure, not a constant

    nhwc = lambda x: x.permute(0, 2, 3, 1).numpy()  # noqa: E731
    l1, depth_pred, _ = midas.depth_consistency(params, nhwc(pred), nhwc(truth), TINY, return_depth=True)
    assert depth_pred.shape == (2, 80, 80)
    np.testing.assert_allclose(np.asarray(depth_pred), ref_depth, rtol=0, atol=1e-4 * np.ptp(ref_depth))
    np.testing.assert_allclose(np.asarray(l1), ref_per_image.numpy(), rtol=0, atol=1e-5)
    assert abs(float(np.mean(l1)) - float(ref_scalar)) < 1e-5
    assert float(np.min(l1)) > 0.01  # different images: the metric is not trivially zero

    metric = midas.midas_depth_metric(home / "hub" / "checkpoints" / midas.CHECKPOINT_FILE, TINY)
    np.testing.assert_allclose(metric(nhwc(pred), nhwc(truth)), np.asarray(l1), rtol=0, atol=1e-6)
    with pytest.raises(InvalidInputError, match="one shape"):
        metric(nhwc(pred), nhwc(truth)[:, :40])


def test_converter_names_unknown_missing_and_misshaped_keys(tiny):
    state = dict(tiny[1])
    del state["scratch.refinenet2.out_conv.bias"]
    state["pretrained.model.blocks.9.attn.qkv.weight"] = torch.zeros(3)
    state["scratch.layer1_rn.weight"] = torch.zeros(16, 8, 1, 1)
    with pytest.raises(InvalidInputError) as e:
        midas.convert_state_dict(state, TINY, where="ckpt.pt")
    msg = str(e.value)
    assert "missing keys: scratch.refinenet2.out_conv.bias" in msg
    assert "unexpected keys: pretrained.model.blocks.9.attn.qkv.weight" in msg
    assert "scratch.layer1_rn.weight (16, 8, 1, 1) (expected (16, 8, 3, 3))" in msg
    assert msg.startswith("ckpt.pt")


def test_missing_weights_name_the_file_and_where_looked(tmp_path):
    with pytest.raises(MissingWeightsError) as e:
        midas.midas_depth_metric(tmp_path)
    assert str(tmp_path / "dpt_large_384.pt") in str(e.value)
    assert str(tmp_path / "hub" / "checkpoints" / "dpt_large_384.pt") in str(e.value)
    with pytest.raises(MissingWeightsError, match="elsewhere.pt"):
        midas.load_midas(tmp_path / "elsewhere.pt")


def test_dpt_large_shapes_match_the_checkpoint_key_set():
    """The converter expects exactly the keys and shapes of MiDaS's dpt_large_384.pt (the torch
    reference's state dict at DPT_Large size, built on the meta device: 368 keys, 344M parameters),
    and what it produces from them is the Flax DPT_Large's parameter tree, leaf for leaf and shape
    for shape (``jax.eval_shape`` of the init)."""
    with torch.device("meta"):
        full = DPTDepth(**_torch_kwargs(midas.DPT_LARGE))
    reference = {k: tuple(v.shape) for k, v in full.state_dict().items()}
    assert len(reference) == 368 and sum(np.prod(s) for s in reference.values()) == 344_055_465
    assert midas.torch_key_shapes(midas.DPT_LARGE) == reference
    flax_shapes = jax.tree.map(lambda leaf: tuple(leaf.shape), midas.param_shapes(midas.DPT_LARGE))
    assert midas.converted_shapes(midas.DPT_LARGE) == flax_shapes
    assert midas.DPT_LARGE.input_size == 384  # the authors' evaluate.py: input_size = (384, 384)
