"""torchvision's Inception-v3 as torcheval's ``FrechetInceptionDistance`` uses it, in Flax (FID,
docs/protocol.md#fid: the authors' ``evaluate.py`` builds ``FrechetInceptionDistance(feature_dim=2048)``).

torcheval's default feature network is ``torchvision.models.inception_v3(weights="DEFAULT")``
(the file ``inception_v3_google-0cc3c7bd.pth``) with ``fc`` replaced by the identity, in eval mode:

* inputs are float images in [0, 1] (torcheval refuses anything else), resized to 299x299 with
  ``F.interpolate(mode="bilinear", align_corners=False)`` (no antialias);
* loading weights switches on torchvision's ``transform_input``, which maps an ImageNet-normalized
  input to [-1, 1] (``x * std / 0.5 + (mean - 0.5) / 0.5`` per channel). torcheval feeds it the
  [0, 1] image itself, so the network sees about [-0.19, 0.43]; that is what is reproduced here;
* every convolution is bias-free and followed by BatchNorm with ``eps = 1e-3`` and a ReLU;
* the 3x3 average pools of the Mixed blocks (stride 1, padding 1) count the zero padding in the
  divisor (torch's default ``count_include_pad=True``), and both Mixed_7 blocks average-pool;
* the output is the global average over the final 8x8 map: ``[B, 2048]``.

pytorch-fid's port of the TF graph (``pt_inception-2015-12-05``) differs in three places, so its
numbers differ: it scales [0, 1] inputs to [-1, 1], its average pools exclude the padding
(``count_include_pad=False``), and its last block (Mixed_7c) max-pools its pool branch; its
weights are the 2015 TF ones. That path stays available as ``pixel_metrics``'s ``fid_pytorch_fid``.

Images are channels-last ``[B, H, W, 3]``; weight conversion lives in ``eval.nets.torch_weights``.
"""

from __future__ import annotations

import functools

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from rae_nwm_jax.errors import InvalidInputError

BN_EPS = 1e-3  # torchvision BasicConv2d: nn.BatchNorm2d(out_channels, eps=0.001)
FEATURE_DIM = 2048
INPUT_SIZE = 299
# torchvision Inception3._transform_input: ImageNet mean/std re-expressed for a [-1, 1] input.
_IMAGENET_MEAN = (0.485, 0.456, 0.406)
_IMAGENET_STD = (0.229, 0.224, 0.225)
_HI = jax.lax.Precision.HIGHEST


class BasicConv2d(nn.Module):
    """Conv (no bias) -> BatchNorm (eps 1e-3, running statistics) -> ReLU; ``[B, H, W, C]``.

    Variables as Flax's ``Conv``/``BatchNorm`` name them (``conv/kernel [kh, kw, I, O]``,
    ``bn/{scale, bias}``, batch_stats ``bn/{mean, var}``), written with plain ``lax`` ops: ~95 of
    these trace several times faster than the Flax layers.
    """

    features: int
    kernel: tuple[int, int]
    stride: int = 1
    padding: tuple[int, int] = (0, 0)

    @nn.compact
    def __call__(self, x):
        conv = _ConvNoBias(self.features, self.kernel, self.stride, self.padding, name="conv")
        return nn.relu(_FrozenBatchNorm(name="bn")(conv(x)))


class _ConvNoBias(nn.Module):
    features: int
    kernel: tuple[int, int]
    stride: int
    padding: tuple[int, int]

    @nn.compact
    def __call__(self, x):
        k = self.param("kernel", nn.initializers.lecun_normal(), (*self.kernel, x.shape[-1], self.features))
        return jax.lax.conv_general_dilated(x, k, (self.stride, self.stride), [(p, p) for p in self.padding],
                                            dimension_numbers=("NHWC", "HWIO", "NHWC"), precision=_HI)


class _FrozenBatchNorm(nn.Module):
    """Eval-mode BatchNorm: ``(x - mean) / sqrt(var + eps) * scale + bias``."""

    @nn.compact
    def __call__(self, x):
        c = x.shape[-1]
        scale = self.param("scale", nn.initializers.ones, (c,))
        bias = self.param("bias", nn.initializers.zeros, (c,))
        mean = self.variable("batch_stats", "mean", jnp.zeros, (c,)).value
        var = self.variable("batch_stats", "var", jnp.ones, (c,)).value
        mul = scale * jax.lax.rsqrt(var + BN_EPS)
        return x * mul + (bias - mean * mul)


def _avg_pool3(x):
    """torch ``F.avg_pool2d(x, 3, stride=1, padding=1)``: the zero padding counts in the mean."""
    return nn.avg_pool(x, (3, 3), strides=(1, 1), padding=((1, 1), (1, 1)), count_include_pad=True)


def _max_pool3s2(x):
    return nn.max_pool(x, (3, 3), strides=(2, 2))


class InceptionA(nn.Module):
    pool_features: int

    @nn.compact
    def __call__(self, x):
        b1 = BasicConv2d(64, (1, 1), name="branch1x1")(x)
        b5 = BasicConv2d(48, (1, 1), name="branch5x5_1")(x)
        b5 = BasicConv2d(64, (5, 5), padding=(2, 2), name="branch5x5_2")(b5)
        b3 = BasicConv2d(64, (1, 1), name="branch3x3dbl_1")(x)
        b3 = BasicConv2d(96, (3, 3), padding=(1, 1), name="branch3x3dbl_2")(b3)
        b3 = BasicConv2d(96, (3, 3), padding=(1, 1), name="branch3x3dbl_3")(b3)
        bp = BasicConv2d(self.pool_features, (1, 1), name="branch_pool")(_avg_pool3(x))
        return jnp.concatenate([b1, b5, b3, bp], axis=-1)


class InceptionB(nn.Module):
    @nn.compact
    def __call__(self, x):
        b3 = BasicConv2d(384, (3, 3), stride=2, name="branch3x3")(x)
        bd = BasicConv2d(64, (1, 1), name="branch3x3dbl_1")(x)
        bd = BasicConv2d(96, (3, 3), padding=(1, 1), name="branch3x3dbl_2")(bd)
        bd = BasicConv2d(96, (3, 3), stride=2, name="branch3x3dbl_3")(bd)
        return jnp.concatenate([b3, bd, _max_pool3s2(x)], axis=-1)


class InceptionC(nn.Module):
    channels_7x7: int

    @nn.compact
    def __call__(self, x):
        c7 = self.channels_7x7
        b1 = BasicConv2d(192, (1, 1), name="branch1x1")(x)
        b7 = BasicConv2d(c7, (1, 1), name="branch7x7_1")(x)
        b7 = BasicConv2d(c7, (1, 7), padding=(0, 3), name="branch7x7_2")(b7)
        b7 = BasicConv2d(192, (7, 1), padding=(3, 0), name="branch7x7_3")(b7)
        bd = BasicConv2d(c7, (1, 1), name="branch7x7dbl_1")(x)
        bd = BasicConv2d(c7, (7, 1), padding=(3, 0), name="branch7x7dbl_2")(bd)
        bd = BasicConv2d(c7, (1, 7), padding=(0, 3), name="branch7x7dbl_3")(bd)
        bd = BasicConv2d(c7, (7, 1), padding=(3, 0), name="branch7x7dbl_4")(bd)
        bd = BasicConv2d(192, (1, 7), padding=(0, 3), name="branch7x7dbl_5")(bd)
        bp = BasicConv2d(192, (1, 1), name="branch_pool")(_avg_pool3(x))
        return jnp.concatenate([b1, b7, bd, bp], axis=-1)


class InceptionD(nn.Module):
    @nn.compact
    def __call__(self, x):
        b3 = BasicConv2d(192, (1, 1), name="branch3x3_1")(x)
        b3 = BasicConv2d(320, (3, 3), stride=2, name="branch3x3_2")(b3)
        b7 = BasicConv2d(192, (1, 1), name="branch7x7x3_1")(x)
        b7 = BasicConv2d(192, (1, 7), padding=(0, 3), name="branch7x7x3_2")(b7)
        b7 = BasicConv2d(192, (7, 1), padding=(3, 0), name="branch7x7x3_3")(b7)
        b7 = BasicConv2d(192, (3, 3), stride=2, name="branch7x7x3_4")(b7)
        return jnp.concatenate([b3, b7, _max_pool3s2(x)], axis=-1)


class InceptionE(nn.Module):
    @nn.compact
    def __call__(self, x):
        b1 = BasicConv2d(320, (1, 1), name="branch1x1")(x)
        b3 = BasicConv2d(384, (1, 1), name="branch3x3_1")(x)
        b3 = jnp.concatenate([BasicConv2d(384, (1, 3), padding=(0, 1), name="branch3x3_2a")(b3),
                              BasicConv2d(384, (3, 1), padding=(1, 0), name="branch3x3_2b")(b3)], axis=-1)
        bd = BasicConv2d(448, (1, 1), name="branch3x3dbl_1")(x)
        bd = BasicConv2d(384, (3, 3), padding=(1, 1), name="branch3x3dbl_2")(bd)
        bd = jnp.concatenate([BasicConv2d(384, (1, 3), padding=(0, 1), name="branch3x3dbl_3a")(bd),
                              BasicConv2d(384, (3, 1), padding=(1, 0), name="branch3x3dbl_3b")(bd)], axis=-1)
        bp = BasicConv2d(192, (1, 1), name="branch_pool")(_avg_pool3(x))
        return jnp.concatenate([b1, b3, bd, bp], axis=-1)


class InceptionV3(nn.Module):
    """torchvision ``Inception3`` up to the global pool (``fc`` = identity, no AuxLogits, eval mode).

    ``x [B, H, W, 3]`` already transformed (``transform_input``), H, W >= 75 -> ``[B, 2048]``.
    Submodule names are torchvision's, so its state-dict keys map one to one.
    """

    @nn.compact
    def __call__(self, x):
        x = BasicConv2d(32, (3, 3), stride=2, name="Conv2d_1a_3x3")(x)
        x = BasicConv2d(32, (3, 3), name="Conv2d_2a_3x3")(x)
        x = BasicConv2d(64, (3, 3), padding=(1, 1), name="Conv2d_2b_3x3")(x)
        x = _max_pool3s2(x)
        x = BasicConv2d(80, (1, 1), name="Conv2d_3b_1x1")(x)
        x = BasicConv2d(192, (3, 3), name="Conv2d_4a_3x3")(x)
        x = _max_pool3s2(x)
        x = InceptionA(32, name="Mixed_5b")(x)
        x = InceptionA(64, name="Mixed_5c")(x)
        x = InceptionA(64, name="Mixed_5d")(x)
        x = InceptionB(name="Mixed_6a")(x)
        for name, c7 in (("Mixed_6b", 128), ("Mixed_6c", 160), ("Mixed_6d", 160), ("Mixed_6e", 192)):
            x = InceptionC(c7, name=name)(x)
        x = InceptionD(name="Mixed_7a")(x)
        x = InceptionE(name="Mixed_7b")(x)
        x = InceptionE(name="Mixed_7c")(x)
        return jnp.mean(x, axis=(1, 2))


@functools.lru_cache(maxsize=32)
def bilinear_matrix(in_size: int, out_size: int) -> np.ndarray:
    """``[out, in]`` weights of torch ``F.interpolate(mode="bilinear", align_corners=False)`` along
    one axis, antialias off: half-pixel centres, negative source positions clamped to 0."""
    # torch's CPU kernel: a float32 scale and one fused multiply-add for the source position
    # (rounding twice moves weights by up to ~7e-6 at 299 px).
    scale = np.float32(in_size / out_size)
    src = np.maximum((np.float64(scale) * (np.arange(out_size) + 0.5) - 0.5).astype(np.float32), 0)
    lo = np.minimum(np.floor(src).astype(int), in_size - 1)
    hi = np.minimum(lo + 1, in_size - 1)
    frac = (src - lo).astype(np.float32)
    m = np.zeros((out_size, in_size), np.float32)
    rows = np.arange(out_size)
    np.add.at(m, (rows, lo), 1 - frac)
    np.add.at(m, (rows, hi), frac)
    return m


def fid_preprocess(images: jnp.ndarray, size: int = INPUT_SIZE) -> jnp.ndarray:
    """torcheval's input path: ``images [B, H, W, 3]`` in [0, 1] -> bilinear ``size`` x ``size``
    (torcheval: 299) -> torchvision's ``transform_input`` -> ``[B, size, size, 3]``."""
    _, h, w, _ = images.shape
    mh, mw = jnp.asarray(bilinear_matrix(h, size)), jnp.asarray(bilinear_matrix(w, size))
    x = jnp.einsum("oh,bhwc->bowc", mh, images.astype(jnp.float32), precision=_HI)
    x = jnp.einsum("pw,bowc->bopc", mw, x, precision=_HI)
    scale = jnp.asarray([s / 0.5 for s in _IMAGENET_STD], jnp.float32)
    shift = jnp.asarray([(m - 0.5) / 0.5 for m in _IMAGENET_MEAN], jnp.float32)
    return x * scale + shift


@functools.partial(jax.jit, static_argnames="size")
def inception_features(variables, images: jnp.ndarray, size: int = INPUT_SIZE) -> jnp.ndarray:
    """torcheval's FID features: ``images [B, H, W, 3]`` in [0, 1] -> pool features ``[B, 2048]``.

    ``variables``: ``{"params", "batch_stats"}`` from ``torch_weights.load_inception``. ``size``
    is torcheval's 299; the network runs at any size >= 75 (tests use smaller ones).
    """
    return InceptionV3().apply(variables, fid_preprocess(images, size))


def fid_statistics(features, dtype=np.float64) -> tuple[np.ndarray, np.ndarray]:
    """torcheval's running statistics of ``features [N, F]`` (N >= 2): mean ``[F]`` and the
    covariance ``(sum x x^T - N mu mu^T) / (N - 1)`` ``[F, F]``, accumulated in ``dtype``
    (torcheval's states are float32; float64 by default here)."""
    x = np.asarray(features, dtype)
    n = x.shape[0]
    mu = x.sum(axis=0) / dtype(n)
    cov = (x.T @ x - dtype(n) * np.outer(mu, mu)) / dtype(n - 1)
    return mu, cov


def torcheval_fid(real_features, fake_features, dtype=np.float64) -> float:
    """FID as torcheval's ``compute``: ``|mu_r - mu_f|^2 + tr(S_r) + tr(S_f) - 2 sum Re sqrt(eig(S_r S_f))``.

    The trace of the matrix square root is taken from the (complex) eigenvalues of the
    non-symmetric product ``S_r @ S_f``, their principal square roots' real parts summed (a
    round-off negative eigenvalue adds nothing), and the result is not clipped at 0, exactly as
    torcheval's ``gaussian_frechet_distance``. ``real_features [N1, F]``, ``fake_features [N2, F]``;
    ``dtype=np.float32`` reproduces torcheval's float32 states (results then differ from torch's by
    summation order only). Fewer than 2 images on a side: torcheval warns and returns 0; here that
    is an error.
    """
    r, f = np.asarray(real_features), np.asarray(fake_features)
    if r.ndim != 2 or f.ndim != 2 or r.shape[1] != f.shape[1] or min(len(r), len(f)) < 2:
        raise InvalidInputError(f"torcheval_fid: expected two feature sets [N >= 2, F] with the same F, got "
                                f"{r.shape} and {f.shape}")
    mu_r, cov_r = fid_statistics(r, dtype)
    mu_f, cov_f = fid_statistics(f, dtype)
    eig = np.linalg.eigvals(cov_r @ cov_f).astype(np.complex128 if dtype == np.float64 else np.complex64)
    tr_sqrt = np.sqrt(eig).real.sum()
    return float(np.sum((mu_r - mu_f) ** 2) + np.trace(cov_r) + np.trace(cov_f) - 2 * tr_sqrt)
