"""Writing evaluation results: the report convention, markdown tables and figures.

Every evaluation writes ``<out>/<name>.json`` (all its numbers) and ``<out>/<name>.md`` (the table a
person reads) through :func:`write_report`, plus its PNG figures, and returns the written paths as
one ``{label: Path}`` dict: ``"json"``, ``"md"``, then one entry per figure.

Figures are matplotlib ``Figure`` objects made without ``pyplot`` (:func:`figure`), so the library
never switches or uses the global backend: a notebook keeps its inline backend and shows a returned
figure with ``display(fig)``; :func:`save` writes one to PNG.
"""

from __future__ import annotations

import json
import os
from collections.abc import Mapping, Sequence
from pathlib import Path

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


def write_report(out_dir, name: str, results: Mapping, rows: Mapping[str, Mapping[str, float]], *,
                 title: str, intro: str = "", first_col: str = "") -> dict[str, Path]:
    """``<out_dir>/<name>.json`` (``results``, JSON-able; numpy scalars become floats) and
    ``<out_dir>/<name>.md`` (``# title``, ``intro``, the table of ``rows``); returns both paths."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    paths = {"json": out / f"{name}.json", "md": out / f"{name}.md"}
    paths["json"].write_text(json.dumps(results, indent=1, default=float))
    paths["md"].write_text(f"# {title}\n\n" + (f"{intro}\n\n" if intro else "")
                           + markdown_table(rows, first_col=first_col))
    return paths


def figure(nrows: int = 1, ncols: int = 1, *, figsize=(5, 3.5), dpi: int = 100, squeeze: bool = True,
           layout: str | None = None, **kw):
    """``(Figure, axes)`` without pyplot: no global backend or figure registry is touched."""
    from matplotlib.figure import Figure

    fig = Figure(figsize=figsize, dpi=dpi, layout=layout)
    return fig, fig.subplots(nrows, ncols, squeeze=squeeze, **kw)


def save(fig, path: str | os.PathLike, dpi: int | None = None) -> Path:
    """Write ``fig`` as a PNG (its folder is created); returns the path."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=dpi or fig.dpi)
    return path


def curves_figure(x: Sequence[float], curves: Mapping[str, dict], *, xlabel: str, ylabel: str, title: str = "",
                  logx: bool = False):
    """Named curves on one axis. Each curve is ``{"y": [X]}`` and optionally ``{"lo": [X], "hi": [X]}``
    (a shaded band, e.g. an interval) or ``{"err": [X]}`` (error bars), and ``{"x": [X']}`` for its own x."""
    fig, ax = figure(figsize=(5, 3.5), dpi=120)
    for name, c in curves.items():
        cx = np.asarray(c.get("x", x))
        if "err" in c:
            line = ax.errorbar(cx, np.asarray(c["y"]), yerr=np.asarray(c["err"]), marker="o", ms=3, capsize=3,
                               label=name).lines[0]
        else:
            (line,) = ax.plot(cx, np.asarray(c["y"]), marker="o", ms=3, label=name)
        if "lo" in c and "hi" in c:
            ax.fill_between(cx, np.asarray(c["lo"]), np.asarray(c["hi"]), alpha=0.25, color=line.get_color(),
                            linewidth=0)
    if logx:
        ax.set_xscale("log")
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    if title:
        ax.set_title(title)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    return fig


def plot_curves(path: str | os.PathLike, x: Sequence[float], curves: Mapping[str, dict], *,
                xlabel: str, ylabel: str, title: str = "", logx: bool = False) -> Path:
    """:func:`curves_figure` saved to a PNG."""
    return save(curves_figure(x, curves, xlabel=xlabel, ylabel=ylabel, title=title, logx=logx), path)
