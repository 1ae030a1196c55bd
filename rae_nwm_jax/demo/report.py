"""The demo's report: the combined tables and figures of both models, and ``report.md``."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from rae_nwm_jax.eval import plots


def _losses(workdir: Path) -> tuple[list[int], list[float]]:
    from rae_nwm_jax.train.metrics import read_metrics

    by_step = {r["step"]: r["loss"] for r in read_metrics(str(workdir)) if "loss" in r}  # resumed runs repeat steps
    steps = sorted(by_step)
    return steps, [by_step[s] for s in steps]


def plot_losses(path: Path, runs: dict[str, Path]) -> Path:
    fig, ax = plots.figure(figsize=(6, 3.5))
    for name, wd in runs.items():
        ax.plot(*_losses(wd), label=name)
    ax.set_xlabel("step"), ax.set_ylabel("training loss"), ax.set_yscale("log"), ax.legend(), ax.grid(alpha=0.3)
    fig.tight_layout()
    return plots.save(fig, path)


def open_loop_rows(ol: dict) -> dict[str, dict[str, float]]:
    """Horizon -> DINO distance of each model and of copy-last-frame (direct and rollout)."""
    rows = {}
    first = next(iter(ol.values()))
    for mode in [m for m in first if m == "direct" or m.startswith("rollout_")]:
        for h, m in first[mode].items():
            if not isinstance(m, dict):
                continue
            label = f"{'direct' if mode == 'direct' else 'rollout'} {int(h)} frames ({m['seconds']:g} s)"
            rows[label] = {name: res[mode][h]["dino"]["mean"] for name, res in ol.items()}
            rows[label]["copy last frame"] = m["copy_last"]["mean"]
    return rows


def plot_open_loop(path: Path, ol: dict) -> Path:
    fig, axes = plots.figure(1, 2, figsize=(10, 3.6))
    for name, res in ol.items():
        hs = sorted(res["direct"], key=int)
        axes[0].plot([res["direct"][h]["seconds"] for h in hs], [res["direct"][h]["dino"]["mean"] for h in hs],
                     "o-", label=name)
        roll = next(v for k, v in res.items() if k.startswith("rollout_"))
        axes[1].plot(np.arange(1, len(roll["per_step_dino_mean"]) + 1) / 4, roll["per_step_dino_mean"], "o-", label=name)
    first = next(iter(ol.values()))
    hs = sorted(first["direct"], key=int)
    axes[0].plot([first["direct"][h]["seconds"] for h in hs], [first["direct"][h]["copy_last"]["mean"] for h in hs],
                 "k--", label="copy last frame")
    roll = next(v for k, v in first.items() if k.startswith("rollout_"))
    axes[1].plot(np.arange(1, len(roll["per_step_copy_mean"]) + 1) / 4, roll["per_step_copy_mean"], "k--",
                 label="copy last frame")
    for ax, title in zip(axes, ("direct prediction", "sequential rollout")):
        ax.set_xlabel("horizon (s, 4 fps)"), ax.set_ylabel("DINO distance (lower is better)")
        ax.set_title(title), ax.grid(alpha=0.3), ax.legend(fontsize=8)
    fig.tight_layout()
    return plots.save(fig, path)


def _table(rows: dict[str, dict[str, float]], first: str) -> str:
    from rae_nwm_jax.eval.plots import markdown_table

    return markdown_table(rows, first_col=first)


def write_report(out: Path, *, config: dict, random_encoder: bool, metrics: dict, figures: dict, timings: dict) -> Path:
    checks = metrics["checks"]
    enc_line = ("**Encoder: a randomly initialised small DINOv2 with registers** (no pretrained weights were "
                "given). The numbers show the system working end to end, not the quality of DINOv2 features; "
                "rerun with `--encoder DIR` for real ones." if random_encoder else
                f"Encoder: the pretrained DINOv2 at `{config['encoder_dir']}`.")
    lines = [
        "# rae-nwm demo report", "",
        enc_line, "",
        f"Data: {config['demo']['trajectories']} MiniWorld `{config['demo']['env']}` trajectories of "
        f"{config['demo']['steps']} frames (NWM format, last ones held out). World model: CDiT-DH "
        f"(depth {config['model']['depth']}, hidden {config['model']['hidden']}, DDT head "
        f"{config['model']['head_depth']}x{config['model']['head_hidden']}, {config['model']['conditioning']}) "
        f"trained {config['train']['num_steps']} steps; DINO-Reg baseline {config['demo']['dino_reg_steps']} steps.",
        "",
        "## Checks", "",
        f"- RAE-NWM beats copy-last-frame on DINO distance at every reported horizon: "
        f"**{'yes' if checks['beats_copy_last_everywhere'] else 'NO'}**",
        f"- CEM with the world model beats the random plan on ATE: **{'yes' if checks['beats_random_ate'] else 'NO'}**",
        "",
        "## Open-loop prediction (DINO distance, token space; lower is better)", "",
        _table(metrics["open_loop_table"], "horizon"), "",
        f"![DINO distance vs horizon]({figures['open_loop']})", "",
        f"![Rollout strip]({figures['rollout_strip']})", "",
        "## Planning (CEM toward the frame "
        f"{config['demo']['plan_horizon']} steps ahead; waypoint-spacing units, yaw in rad)", "",
        _table(metrics["planning"], "planner"), "",
        f"![Planned vs true trajectories]({figures['plans']})", "",
        "## Closed-loop image-goal navigation (MiniWorld, held-out layouts; success within 1 m)", "",
        _table(metrics["navigation"], "policy"), "",
        "## Training", "",
        f"![Training loss]({figures['loss']})", "",
        "## Timings (s)", "",
        "\n".join(f"- {k}: {v:.1f}" for k, v in timings.items()), "",
        "## Exact configs", "",
        "```json", json.dumps(config, indent=1, default=str), "```", "",
    ]
    path = out / "report.md"
    path.write_text("\n".join(lines))
    return path
