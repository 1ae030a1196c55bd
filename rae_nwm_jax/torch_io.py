"""Reading PyTorch checkpoint files without running code from them.

``torch.save`` files are pickles, and unpickling can call any Python function: a crafted
checkpoint can run code the moment it is opened. ``load_torch_file`` therefore uses
``torch.load(weights_only=True)``, which rebuilds only tensors, plain containers and numbers, plus
the one extra class the authors' training checkpoints hold (their ``args``, an
``argparse.Namespace``). A file that needs anything else is refused with a message naming the
class; ``trust=True`` (``--trust-checkpoint`` on the command line) opens it with the full unpickler
after a warning, for files whose origin the user vouches for.
"""

from __future__ import annotations

import argparse
import pickle
import warnings
from pathlib import Path

import numpy as np

from rae_nwm_jax.errors import InputFileNotFoundError, InvalidInputError

# What the authors' checkpoints need beyond tensors and containers (docs/conversion.md#trust).
SAFE_GLOBALS = (argparse.Namespace,)


class UntrustedCheckpointError(InvalidInputError):
    """The file needs a Python class outside the safe set to be unpickled; ``reason``: torch's line naming it."""

    reason = ""


def load_torch_file(path: str | Path, what: str, *, trust: bool = False):
    """``torch.load`` on CPU, weights only unless ``trust``; clear errors for missing, truncated,
    foreign or code-carrying files."""
    import torch

    p = Path(path)
    if not p.is_file():
        raise InputFileNotFoundError(f"{what}: no such file {p}")
    if trust:
        warnings.warn(
            f"{what}: opening {p} with the full unpickler (--trust-checkpoint); this runs any code "
            "the file carries", stacklevel=2,
        )
        try:
            return torch.load(p, map_location="cpu", weights_only=False)
        except Exception as e:
            raise _unreadable(what, p, e) from e
    try:
        with torch.serialization.safe_globals(list(SAFE_GLOBALS)):
            return torch.load(p, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as e:
        if "Weights only load failed" in str(e):
            detail = str(e).split("\n")
            reason = next((line.strip() for line in detail if "GLOBAL" in line or "Unsupported" in line), detail[0])
            err = UntrustedCheckpointError(
                f"{what}: refused to open {p}: it needs Python objects beyond tensors and plain "
                f"containers to be unpickled ({reason}). Unpickling such a file can run code. If you "
                "trust where it came from, pass --trust-checkpoint (Python: trust=True)"
            )
            err.reason = reason
            raise err from None
        raise _unreadable(what, p, e) from e
    except Exception as e:  # torch raises RuntimeError/EOFError for truncated or foreign files
        raise _unreadable(what, p, e) from e


def _unreadable(what: str, p: Path, e: Exception) -> InvalidInputError:
    return InvalidInputError(
        f"{what}: could not read {p} with torch.load ({type(e).__name__}: {e}); "
        "the file may be truncated (re-download it) or not a PyTorch checkpoint"
    )


def to_numpy(t) -> np.ndarray:
    """A torch tensor (any float dtype, any device) -> float32 numpy."""
    return t.detach().cpu().float().numpy() if hasattr(t, "detach") else np.asarray(t, np.float32)
