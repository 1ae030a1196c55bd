"""Writing evaluation results: markdown tables and PNG curves (matplotlib, Agg backend)."""

from __future__ import annotations

import os
from collections.abc import Mapping, Sequence

import numpy as np

from rae_nwm_jax.errors import InvalidInputError


def markdown_table(rows: Mapping[str, Mapping[str, float]], first_col: str = "",
                   digits: int = 3) -> str:
    """One row per name (dataset, method, k, ...), one column per metric."""
    if not rows:
        raise InvalidInputError("markdown_table: no rows to write")
    cols = list(next(iter(rows.values())))
    lines = [f"| {first_col} | " + " | ".join(cols) + " |", "|---" * (len(cols) + 1) + "|"]
    for name, vals in rows.items():
        lines.append(f"| {name} | " + " | ".join(f"{vals[c]:.{digits}f}" for c in cols) + " |")
    return "\n".join(lines) + "\n"


def plot_curves(path: str | os.PathLike, x: Sequence[float], curves: Mapping[str, dict], *,
                xlabel: str, ylabel: str, title: str = "", logx: bool = False) -> None:
    """Plot named curves to a PNG.

    Each curve is ``{"y": [X]}`` and optionally ``{"lo": [X], "hi": [X]}`` drawn as a shaded band
    (e.g. the inter-quartile range around a median).
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5, 3.5), dpi=120)
    x = np.asarray(x)
    for name, c in curves.items():
        (line,) = ax.plot(x, np.asarray(c["y"]), marker="o", ms=3, label=name)
        if "lo" in c and "hi" in c:
            ax.fill_between(x, np.asarray(c["lo"]), np.asarray(c["hi"]), alpha=0.25,
                            color=line.get_color(), linewidth=0)
    if logx:
        ax.set_xscale("log")
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    if title:
        ax.set_title(title)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    fig.savefig(path)
    plt.close(fig)
