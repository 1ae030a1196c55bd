"""Small file helpers shared by the CLI and data code: reading images with errors that name the file."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from rae_nwm_jax.errors import InputFileNotFoundError, InvalidInputError


def load_rgb(path: str | Path) -> np.ndarray:
    """Read an RGB image file as float32 ``[H, W, 3]`` in [0, 1].

    Raises FileNotFoundError for a missing file and ValueError for a file that is not a readable
    image or whose mode is not RGB (grayscale, RGBA, palette, CMYK, 16-bit, ...).
    """
    from PIL import Image, UnidentifiedImageError

    path = Path(path)
    if not path.is_file():
        raise InputFileNotFoundError(f"image {path} does not exist")
    try:
        with Image.open(path) as im:
            im.load()
            if im.mode != "RGB":
                raise InvalidInputError(
                    f"image {path} has mode {im.mode!r}, not RGB; convert it first "
                    f"(e.g. PIL: Image.open(p).convert('RGB').save(p))"
                )
            return np.asarray(im, np.float32) / 255.0
    except (UnidentifiedImageError, OSError, SyntaxError) as e:
        raise InvalidInputError(f"image {path} could not be read (corrupt or not an image): {e}") from e
