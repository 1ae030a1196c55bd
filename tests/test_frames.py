"""Camera-frame preparation (``data.frames``): NWM's 4:3 centre crop + PIL's bilinear resize, bit for
bit, in numpy, in a jitted JAX program and in an exported one.

The reference is PIL itself: the crop written out as torchvision's ``center_crop`` does it (zero
padding, then the window at ``round((size - crop) / 2)``), independent of ``frames.crop_window``,
then ``Image.resize(BILINEAR)`` of the installed Pillow.
"""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from PIL import Image

from rae_nwm_jax.data import nwm_format
from rae_nwm_jax.data.frames import prepare_frames
from rae_nwm_jax.errors import InvalidInputError

pytestmark = pytest.mark.cross_program  # compares computations across meshes / programs (tests/test_isa.py)


def pil_reference(frame: np.ndarray, size: int) -> np.ndarray:
    """NWM's loader on one uint8 frame: CenterCropAR (torchvision rounding and padding), PIL resize."""
    img = Image.fromarray(frame)
    w, h = img.size
    th, tw = (h, int(h * 4 / 3)) if w > h else (int(w / (4 / 3)), w)
    if tw > w or th > h:
        padded = Image.new(img.mode, (max(tw, w), max(th, h)))
        padded.paste(img, (max(tw - w, 0) // 2, max(th - h, 0) // 2))
        img, (w, h) = padded, padded.size
    top, left = int(round((h - th) / 2.0)), int(round((w - tw) / 2.0))
    return np.asarray(img.crop((left, top, left + tw, top + th)).resize((size, size), Image.BILINEAR))


# (height, width, prepared size): 4:3, 16:9, portrait, square, narrower than 4:3 (zero padding),
# smaller than the target (upsampling), odd sizes, half-pixel crop offsets (round half to even).
CASES = [(120, 160, 56), (480, 640, 224), (90, 160, 56), (1080, 1920, 224), (160, 90, 56), (333, 201, 56),
         (64, 64, 56), (360, 400, 56), (12, 16, 224), (7, 5, 8), (31, 47, 17), (301, 399, 8), (5, 7, 224)]


@pytest.mark.parametrize("h,w,size", CASES)
def test_numpy_prepare_equals_pil_crop_and_bilinear_resize(h, w, size):
    rng = np.random.default_rng(h * 1000 + w)
    frames = rng.integers(0, 256, (2, h, w, 3), dtype=np.uint8)
    got = prepare_frames(frames, size)
    assert got.dtype == np.uint8 and got.shape == (2, size, size, 3)
    for frame, out in zip(frames, got):
        np.testing.assert_array_equal(out, pil_reference(frame, size))


@pytest.mark.parametrize("h,w,size", [(120, 160, 56), (90, 160, 56), (160, 90, 56), (360, 400, 56), (12, 16, 224),
                                      (31, 47, 17)])
def test_jitted_prepare_equals_pil_crop_and_bilinear_resize(h, w, size):
    rng = np.random.default_rng(h + w)
    frames = rng.integers(0, 256, (2, 3, h, w, 3), dtype=np.uint8)  # two leading dimensions
    got = np.asarray(jax.jit(functools.partial(prepare_frames, size=size, xp=jnp))(frames))
    assert got.dtype == np.uint8 and got.shape == (2, 3, size, size, 3)
    for frame, out in zip(frames.reshape(-1, h, w, 3), got.reshape(-1, size, size, 3)):
        np.testing.assert_array_equal(out, pil_reference(frame, size))


def test_exported_prepare_lowers_for_cpu_cuda_and_tpu_and_equals_pil_with_a_symbolic_batch():
    (b,) = jax.export.symbolic_shape("b")
    fn = jax.jit(functools.partial(prepare_frames, size=56, xp=jnp))
    exported = jax.export.export(fn, platforms=["cpu", "cuda", "tpu"])(jax.ShapeDtypeStruct((b, 90, 160, 3), jnp.uint8))
    assert exported.platforms == ("cpu", "cuda", "tpu")
    frames = np.random.default_rng(0).integers(0, 256, (3, 90, 160, 3), dtype=np.uint8)
    got = np.asarray(jax.export.deserialize(exported.serialize()).call(frames))
    for frame, out in zip(frames, got):
        np.testing.assert_array_equal(out, pil_reference(frame, 56))


def test_load_frame_and_preprocess_pil_run_the_same_preparation(tmp_path):
    frame = np.random.default_rng(1).integers(0, 256, (90, 160, 3), dtype=np.uint8)
    Image.fromarray(frame).save(tmp_path / "0.png")
    want = pil_reference(frame, 56)
    np.testing.assert_array_equal(nwm_format.preprocess_pil(Image.fromarray(frame), 56), want)
    np.testing.assert_array_equal(nwm_format.load_frame(tmp_path / "0.png", 56), want)


@pytest.mark.parametrize("frames,match", [
    (np.zeros((1, 1, 3), np.uint8), "too small for the 4:3 centre crop"),  # PIL would give an all-zero frame
    (np.zeros((8, 8, 3), np.float32), "must be uint8"),
    (np.zeros((8, 8, 4), np.uint8), r"\[\.\.\., H, W, 3\]"),
])
def test_frames_too_small_for_the_crop_or_not_uint8_rgb_are_refused(frames, match):
    with pytest.raises(InvalidInputError, match=match):
        prepare_frames(frames, 8)
