"""Training metrics: one JSON object per line (``metrics.jsonl``) plus TensorBoard events.

Only process 0 writes. Values are plain floats; keys such as ``eval/loss`` keep their slash for
TensorBoard grouping.
"""

from __future__ import annotations

import json
import math
import os

import jax


class MetricWriter:
    """Appends to ``<workdir>/metrics.jsonl``. ``resume_step``: the step training restarts after; records
    of later steps (written after that checkpoint by a run that was then killed, and about to be
    replayed) move to ``metrics.dropped.jsonl`` so every step appears once."""

    def __init__(self, workdir: str, tensorboard: bool = True, resume_step: int | None = None):
        self.active = jax.process_index() == 0
        self._jsonl = None
        self._tb = None
        self.dropped = 0
        if self.active:
            os.makedirs(workdir, exist_ok=True)
            path = os.path.join(workdir, "metrics.jsonl")
            if resume_step is not None and os.path.exists(path):
                self.dropped = _truncate_after(path, resume_step)
            self._jsonl = open(path, "a", buffering=1)
            if tensorboard:
                from tensorboardX import SummaryWriter

                self._tb = SummaryWriter(os.path.join(workdir, "tensorboard"))

    def write(self, step: int, metrics: dict):
        if not self.active:
            return
        values = {k: float(v) for k, v in metrics.items()}
        self._jsonl.write(json.dumps({"step": int(step), **values}, allow_nan=True) + "\n")
        if self._tb is not None:
            for k, v in values.items():
                if math.isfinite(v):
                    self._tb.add_scalar(k, v, int(step))

    def close(self):
        if self._jsonl is not None:
            self._jsonl.close()
        if self._tb is not None:
            self._tb.close()


def read_metrics(workdir: str) -> list[dict]:
    """All records of ``<workdir>/metrics.jsonl`` in file order."""
    with open(os.path.join(workdir, "metrics.jsonl")) as f:
        return [json.loads(line) for line in f if line.strip()]


def _truncate_after(path: str, step: int) -> int:
    """Keep the records of ``path`` up to ``step``; append the rest to ``metrics.dropped.jsonl`` beside
    it. Returns how many moved. A torn last line (a kill mid-write) counts as a later record."""
    with open(path) as f:
        lines = [line for line in f if line.strip()]
    keep, later = [], []
    for line in lines:
        try:
            (keep if int(json.loads(line)["step"]) <= step else later).append(line)
        except (ValueError, KeyError, TypeError):
            later.append(line)
    if later:
        with open(os.path.join(os.path.dirname(path), "metrics.dropped.jsonl"), "a") as f:
            f.writelines(line if line.endswith("\n") else line + "\n" for line in later)
        tmp = path + ".tmp"
        with open(tmp, "w") as f:
            f.writelines(keep)
        os.replace(tmp, path)
    return len(later)
