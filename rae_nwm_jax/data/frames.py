"""Camera frames -> the world model's frames: NWM's 4:3 centre crop, then PIL's 8-bit bilinear resize.

One function, :func:`prepare_frames`, serves every path that turns a camera frame into the frame
the encoder sees: ``cache-tokens`` (``nwm_format.load_frame``), ``navigate``
(``nwm_format.preprocess_pil``), the planning server and the exported planner. It is written with
array operations only, so the very same code runs in numpy (``xp=np``) and inside a jitted or
``jax.export``-ed program (``xp=jax.numpy``; int32 gathers and integer arithmetic, which lowers
for cpu, cuda and tpu). Its output equals, bit for bit, what NWM's loader computes with PIL::

    center_crop_aspect(Image.fromarray(frame)).resize((size, size), Image.BILINEAR)

The rules reproduced:

* Crop (``CenterCropAR``, torchvision ``center_crop``): a landscape frame (``W > H``) keeps its
  height and ``int(H * 4/3)`` columns, any other frame its width and ``int(W / (4/3))`` rows; the
  window's offsets are ``int(round((size - crop) / 2))`` (Python's round: halves to even). When the
  window is wider than the frame (a landscape frame narrower than 4:3) the frame is padded with
  zeros, ``(crop - W) // 2`` columns on the left and the rest on the right.
* Resize (Pillow's ``Resample.c``, ``precompute_coeffs`` and the ``_8bpc`` passes): per axis,
  ``scale = in / out`` and ``support = max(scale, 1)`` (the bilinear kernel ``1 - |x|`` stretched
  by the downscale factor); output ``i`` has centre ``(i + 0.5) * scale``, taps
  ``int(centre - support + 0.5) .. int(centre + support + 0.5)`` cut at the borders, weights
  ``kernel((j - centre + 0.5) * (1 / max(scale, 1)))`` normalised to sum to one (float64) and converted
  to fixed point with 22 fractional bits (``int(w * 2**22 +- 0.5)``, rounded away from zero). A
  pass computes ``sum(pixel * weight) + 2**21``, shifts right by 22 and clips to 0..255. The
  horizontal pass runs first and its output is rounded to uint8 before the vertical pass. (Pillow
  skips a pass whose size does not change; the taps of such a pass are the identity, so running
  it changes nothing.)

The crop is folded into the resize's taps: a tap reads the frame at its position plus the crop's
offset, and a tap on a padding column gets weight 0. ``tests/test_frames.py`` checks both paths
against the installed Pillow on random frames of several sizes and aspect ratios.
"""

from __future__ import annotations

import functools

import numpy as np

from rae_nwm_jax.errors import InvalidInputError

ASPECT_RATIO = 4 / 3  # width / height of NWM's crop
PRECISION_BITS = 22  # Pillow's fixed point for 8-bit images: 32 - 8 - 2


def crop_window(height: int, width: int, ar: float = ASPECT_RATIO) -> tuple[int, int, int, int]:
    """NWM's ``CenterCropAR`` window of an ``height x width`` frame: ``(top, left, crop_h, crop_w)``
    in the frame's pixel coordinates (``top`` / ``left`` negative where the window reaches into the
    zero padding; see the module docstring)."""
    th, tw = (height, int(height * ar)) if width > height else (int(width / ar), width)
    pad_t, pad_l = max(th - height, 0) // 2, max(tw - width, 0) // 2
    padded_h, padded_w = max(th, height), max(tw, width)
    top, left = int(round((padded_h - th) / 2.0)), int(round((padded_w - tw) / 2.0))
    return top - pad_t, left - pad_l, th, tw


@functools.lru_cache(maxsize=256)
def resize_taps(in_size: int, out_size: int, offset: int = 0, valid: int | None = None):
    """Pillow's bilinear taps for resizing ``in_size`` pixels to ``out_size`` (module docstring):
    ``(index int32 [out, K], weight int32 [out, K])`` with ``K`` Pillow's kernel size.

    Tap ``j`` of the window reads pixel ``j + offset`` of a row of ``valid`` pixels (default
    ``in_size``); a tap outside ``0..valid-1`` (zero padding) and the unused taps of a short window
    get weight 0 and a valid index. The arrays are read-only (cached)."""
    valid = in_size if valid is None else valid
    scale = in_size / out_size
    filterscale = max(scale, 1.0)
    support = 1.0 * filterscale  # the bilinear kernel's support is 1
    inverse = 1.0 / filterscale  # Pillow multiplies by the reciprocal (a division can round otherwise)
    ksize = int(np.ceil(support)) * 2 + 1
    index = np.zeros((out_size, ksize), np.int64)
    weight = np.zeros((out_size, ksize), np.int64)
    for i in range(out_size):
        centre = (i + 0.5) * scale
        lo = max(int(centre - support + 0.5), 0)
        hi = min(int(centre + support + 0.5), in_size)
        taps = [max(1.0 - abs((j - centre + 0.5) * inverse), 0.0) for j in range(lo, hi)]
        total = sum(taps)  # accumulated in order, as Pillow does
        for k, (j, w) in enumerate(zip(range(lo, hi), taps)):
            w = w / total if total != 0.0 else w
            fixed = int(w * (1 << PRECISION_BITS) + (0.5 if w >= 0 else -0.5))
            src = j + offset
            if 0 <= src < valid:
                index[i, k], weight[i, k] = src, fixed
            else:
                index[i, k] = min(max(src, 0), valid - 1)
    index, weight = index.astype(np.int32), weight.astype(np.int32)
    index.flags.writeable = weight.flags.writeable = False
    return index, weight


def _resample(x, index, weight, axis: int, xp):
    """One Pillow pass along ``axis`` of ``x`` (uint8 or int32 in 0..255):
    ``clip((sum(x[index] * weight) + 2**21) >> 22, 0, 255)`` in int32 (no overflow: the weights are
    >= 0 and sum to about ``2**22``). Only the gathered taps are widened to int32, never the frame."""
    shape = [1] * x.ndim
    shape[axis] = index.shape[0]
    acc = None
    for k in range(index.shape[1]):
        term = xp.take(x, index[:, k], axis=axis).astype(xp.int32) * weight[:, k].reshape(shape)
        acc = term if acc is None else acc + term
    return xp.clip(xp.right_shift(acc + (1 << (PRECISION_BITS - 1)), PRECISION_BITS), 0, 255)


def prepare_frames(frames, size: int, xp=np):
    """Camera frames uint8 ``[..., H, W, 3]`` -> the model's frames uint8 ``[..., size, size, 3]``:
    the 4:3 centre crop and PIL's bilinear resize of NWM's loader, bit for bit (module docstring).

    ``xp``: ``numpy`` (default) or ``jax.numpy`` (inside ``jit`` / ``jax.export``: the frame size
    must be static, leading dimensions may be symbolic). Raises ``InvalidInputError`` for frames
    that are not ``uint8 [..., H, W, 3]`` or too small for a 4:3 crop."""
    if frames.ndim < 3 or frames.shape[-1] != 3 or frames.dtype != np.uint8:
        raise InvalidInputError(f"camera frames must be uint8 [..., H, W, 3], got {frames.dtype} {tuple(frames.shape)}")
    if not (isinstance(size, int) and size >= 1):
        raise InvalidInputError(f"the prepared frame size must be an integer >= 1, got {size!r}")
    height, width = int(frames.shape[-3]), int(frames.shape[-2])
    top, left, crop_h, crop_w = crop_window(height, width)
    if crop_h < 1 or crop_w < 1:
        raise InvalidInputError(f"a {height}x{width} camera frame is too small for the 4:3 centre crop "
                                f"(it would keep {crop_h}x{crop_w} pixels)")
    x = _resample(frames, *resize_taps(crop_w, size, left, width), axis=frames.ndim - 2, xp=xp)
    x = _resample(x, *resize_taps(crop_h, size, top, height), axis=frames.ndim - 3, xp=xp)
    return x.astype(xp.uint8)
