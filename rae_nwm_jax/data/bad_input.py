"""The bad-input policy for navigation data: every defect is a clear error or a counted skip.

A long job (indexing, caching, training) must neither crash on one bad file nor pass over it
silently. Each defect raises a ``DataError`` naming the file; under ``policy="skip"`` the caller
catches it through ``BadInputLog.handle`` instead, which counts it (by kind) and logs a warning, and
``BadInputLog.report()`` summarises everything skipped at the end of the job.

Kinds of defect (``DataError.kind``): ``missing_image``, ``corrupt_image``, ``missing_traj_data``,
``malformed_traj_data``, ``length_mismatch``, ``nan_pose``, ``too_short``, ``missing_trajectory``
(named in a split file but absent on disk), ``missing_tokens`` (absent from a token cache),
``corrupt_tokens`` (a cached token file that does not open), ``nonfinite_tokens`` (NaN/inf tokens,
from the encoder or in a cached file).
"""

from __future__ import annotations

import collections
import logging
from typing import Literal

from rae_nwm_jax.errors import InvalidInputError

Policy = Literal["error", "skip"]
POLICIES = ("error", "skip")

_log = logging.getLogger(__name__)


class DataError(InvalidInputError):
    """A defect in one input file. ``path`` names the file, ``kind`` the defect (module docstring)."""

    def __init__(self, kind: str, path, message: str):
        super().__init__(f"{path}: {message}")
        self.kind = kind
        self.path = str(path)


def check_policy(policy: str) -> Policy:
    if policy not in POLICIES:
        raise InvalidInputError(f"bad-input policy must be one of {POLICIES}, got {policy!r}")
    return policy  # type: ignore[return-value]


class BadInputLog:
    """Applies the policy to ``DataError``s and keeps the count of what was skipped.

    Counts live in this process; with grain worker processes each worker keeps its own log, so the
    per-skip warnings (which name the file) are the record there.
    """

    def __init__(self, policy: Policy = "error"):
        self.policy = check_policy(policy)
        self.counts: collections.Counter[str] = collections.Counter()
        self.examples: dict[str, list[str]] = collections.defaultdict(list)

    def handle(self, err: DataError) -> None:
        """Re-raise ``err`` under policy "error"; otherwise count it and warn."""
        if self.policy == "error":
            raise err
        self.counts[err.kind] += 1
        if len(self.examples[err.kind]) < 5:
            self.examples[err.kind].append(str(err))
        _log.warning("skipping (%s): %s", err.kind, err)

    @property
    def total(self) -> int:
        return sum(self.counts.values())

    def report(self) -> str:
        """One line per kind of defect skipped, with up to 5 example files; "" when nothing was."""
        lines = []
        for kind, n in sorted(self.counts.items()):
            lines.append(f"skipped {n} x {kind}, e.g. " + "; ".join(self.examples[kind]))
        return "\n".join(lines)
