"""The demo's report: the combined tables and figures of both models, and ``report.md``.

Every statement of an outcome in the report is written from the metrics: a comparison's verdict is
its claim's (``demo.claims``: holds, fails or inside the noise, with its interval and seeds). Fixed
text only says what a section measures and how to read it.
"""

from __future__ import annotations

import json
import os
import platform
from pathlib import Path

import numpy as np

from rae_nwm_jax.demo.claims import fmt
from rae_nwm_jax.demo.stages import ORACLE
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


def claims_section(metrics: dict, d: dict) -> list[str]:
    """The claims table (paired differences, 95 % intervals), the planning-score diagnosis, and the
    context the numbers and configs give for reading them."""
    cl = metrics["claims"]
    seeds = ", ".join(map(str, cl["seeds"]))
    lines = ["## Claims, with 95 % intervals", "",
             f"Each row is a paired difference (lower is better for the first method), averaged per unit over "
             f"the seeds {seeds} (seed s: both models trained with seed s and evaluated with seed s, so the "
             "training run and the sampler's and CEM's draws all vary), with a Student-t 95 % interval over the "
             "units (evaluation windows or planning problems) and each seed's own mean in the last column. "
             "**holds**: the interval is below zero; **fails**: above; otherwise inside the noise.", "",
             "| comparison | where | difference [95 % interval] | units | verdict | per seed |",
             "|---|---|---|---|---|---|"]
    for where, row in cl["open_loop"].items():
        for name, c in row.items():
            lines.append(f"| {name} (DINO distance) | {where} | {fmt(c)} | {c['units']} windows | {c['verdict']} "
                         f"| {_seeds(c)} |")
    for metric, row in cl["planning"].items():
        for name, c in row.items():
            lines.append(f"| {name} ({metric}) | planning | {fmt(c)} | {c['units']} problems | {c['verdict']} "
                         f"| {_seeds(c)} |")
    diag = metrics["diagnosis"]
    if diag:
        lines += ["", "### Is the planning score informative?", "",
                  f"For each planning problem, {next(iter(diag.values()))['samples']} candidates drawn from the CEM prior "
                  "are scored as CEM scores them (the world model's rollout, DINO distance of its last frame to the "
                  "goal). Spearman rank correlation of that score with each candidate's error (1 = the score orders "
                  "candidates exactly by the error), the error of the best-scored candidates next to a random one's, "
                  "and the share of candidates that score better than the logged actions"
                  + (f"; the row \"{ORACLE}\" scores the same candidates by the view MiniWorld renders where "
                     "each one's actions really lead (a perfect world model under the same encoder and score)"
                     if ORACLE in diag else "") + ":", "",
                  "| world model | rho(score, ATE) | rho(score, final yaw err) | ATE top / random | yaw err top / random "
                  "| better than logged |", "|---|---|---|---|---|---|"]
        for name, g in diag.items():
            m = g["mean"]
            lines.append(f"| {name} | {m['rho_ate']:.2f} | {m['rho_yaw']:.2f} | {m['top_ate']:.2f} / {m['random_ate']:.2f} "
                         f"| {m['top_yaw']:.2f} / {m['random_yaw']:.2f} | {m['better_than_logged']:.2f} |")
    lines += ["", "### Reading the comparisons", "", *_reading(metrics, d), ""]
    return lines


def _seeds(c: dict) -> str:
    return " / ".join(f"{v:+.3f}" for v in c["per_seed"])


def _nav_claim(name: str, metric: str, c: dict) -> str:
    what = {"final_distance": "final distance, m", "success": "success", "success_rate": "SR"}[metric]
    side = "higher is better" if c.get("higher_is_better") else "lower is better"
    return (f"{name} ({what}, {side}): {fmt(c)} ({c['verdict']}, {c['units']} episodes, {c['seeds']} seeds: "
            f"{_seeds(c)})")


def _navigation_line(metrics: dict, d: dict) -> str:
    from rae_nwm_jax.eval.navigation import NavConfig

    nav, cfg = metrics["navigation"], NavConfig()
    reach = d["nav_max_steps"] * cfg.greedy_step + cfg.success_radius
    srs = ", ".join(f"{name} {row['sr']:.2f}" for name, row in nav.items())
    line = (f"- Navigation ({len(metrics['seeds'])} seeds' models, {d['nav_episodes']} episodes each): mean SR {srs}. "
            f"With {d['nav_max_steps']} steps of at most {cfg.greedy_step:g} m and goals {d['nav_min_goal_dist']:g}-"
            f"{d['nav_max_goal_dist']:g} m away, ")
    if d["nav_max_goal_dist"] <= reach:
        line += (f"every goal is within reach of a straight drive (up to {reach:g} m: steps x step + the "
                 f"{cfg.success_radius:g} m radius), so a policy that knew where the goal is would solve them all.")
    else:
        line += (f"a goal farther than {reach:g} m (steps x step + the {cfg.success_radius:g} m radius) is out of "
                 "reach for any policy: these episodes test reachability more than planning.")
    return line


def _reading(metrics: dict, d: dict) -> list[str]:
    """Context for the comparisons from the numbers and the configs; no verdict but the claims'."""
    from rae_nwm_jax.demo.stages import FLOW

    cl = metrics["claims"]
    g = metrics["diagnosis"].get(FLOW, {}).get("mean")
    oracle = metrics["diagnosis"].get(ORACLE, {}).get("mean")
    out = []
    if g:
        out.append(f"- Planning score ({FLOW}): its rank correlation with a candidate's final yaw error is "
                   f"{g['rho_yaw']:.2f}, with its ATE {g['rho_ate']:.2f} (1: the score orders candidates exactly by "
                   "the error)." + (f" With MiniWorld itself as the world model (the oracle row, the same candidates): "
                                    f"{oracle['rho_yaw']:.2f} with the yaw error, {oracle['rho_ate']:.2f} with ATE."
                                    if oracle else ""))
    out.append(_navigation_line(metrics, d))
    studies = [(area, link, [c for c in claims if c["verdict"] != "holds"], len(claims))
               for area, link, claims in _study_areas(metrics)]
    pointers = [f"{area} ({len(open_)} of {n} not holding): {link}" for area, link, open_, n in studies if open_]
    if pointers:
        out.append("- What moves the comparisons that do not hold here was studied outside the demo, on its models "
                   "and problems (`docs/results.md` in the repository): " + "; ".join(pointers) + ".")
    out.append(f"- Seeds: {len(cl['seeds'])} training runs per model; with so few, an interval over problems or "
               "windows says how sure the comparison is on these problems for these runs, and the per-seed column "
               "shows how much a training run moves it."
               + (" Nothing here is about pretrained DINOv2 features: the encoder is the random stand-in."
                  if metrics.get("random_encoder") else ""))
    return out


def _study_areas(metrics: dict):
    """``(area, docs/results.md pointer, [claims])`` for the open loop, planning and navigation."""
    cl = metrics["claims"]
    nav = [c for metric, r in metrics.get("navigation_claims", {}).items() if metric != "success_rate"
           for c in r.values()]
    return [("open loop", "docs/results.md#training-length", [c for r in cl["open_loop"].values() for c in r.values()]),
            ("planning", "docs/results.md#cem-prior, docs/results.md#oracle-world-models",
             [c for r in cl["planning"].values() for c in r.values()]),
            ("navigation", "docs/results.md#navigation-episodes", nav)]


VERDICTS = ("holds", "inside the noise", "fails")
METRIC_NAMES = {"ate": "ATE", "final_yaw_err": "final yaw error", "final_distance": "final distance (m)",
                "success": "success"}
# What a comparison is, where the paper makes a claim about it (a method statement, not a result).
PAPER_CLAIM = "the paper's claim: RAE-NWM lower"


def _by_verdict(items: list[tuple[str, dict]], word: str) -> str:
    """``holds at A x [lo, hi], B ...; inside the noise at C ...; fails at D ...`` for ``[(where, claim)]``."""
    parts = []
    for v in VERDICTS:
        hits = [f"{where} {fmt(c)}" for where, c in items if c["verdict"] == v]
        if hits:
            parts.append(f"**{v}** {word} " + ", ".join(hits))
    return "; ".join(parts)


def _summary_rows(metrics: dict) -> list[tuple[str, str, list[tuple[str, dict]], str]]:
    """``(comparison, what is compared, [(where, claim)], preposition)`` for every claim of the report."""
    from rae_nwm_jax.demo.stages import FLOW, REG

    cl = metrics["claims"]
    seeds = ", ".join(map(str, cl["seeds"]))
    rows = []
    names = list(dict.fromkeys(n for r in cl["open_loop"].values() for n in r))
    for name in names:
        items = [(where, r[name]) for where, r in cl["open_loop"].items() if name in r]
        n = items[0][1]["units"]
        rows.append((name, f"DINO distance, lower is better; {n} windows, seeds {seeds}", items, "at"))
    names = list(dict.fromkeys(n for r in cl["planning"].values() for n in r))
    for name in names:
        items = [(METRIC_NAMES.get(m, m), r[name]) for m, r in cl["planning"].items() if name in r]
        n = items[0][1]["units"]
        note = f"; {PAPER_CLAIM}" if name == f"CEM + {FLOW} - CEM + {REG}" else ""
        rows.append((name, f"lower is better{note}; {n} problems, seeds {seeds}", items, "on"))
    nav = metrics.get("navigation_claims", {})
    nav_seeds = ", ".join(map(str, metrics.get("seeds", cl["seeds"])))
    names = list(dict.fromkeys(n for m, r in nav.items() if m != "success_rate" for n in r))
    for name in names:
        items = [(METRIC_NAMES.get(m, m), r[name]) for m, r in nav.items() if m != "success_rate" and name in r]
        sides = ", ".join(f"{w}: {'higher' if c['higher_is_better'] else 'lower'} is better" for w, c in items)
        rows.append((name, f"navigation; {sides}; {items[0][1]['units']} episodes, seeds {nav_seeds}", items, "on"))
    for name, c in nav.get("success_rate", {}).items():
        rows.append((f"{name}'s SR above zero", f"navigation, higher is better; {c['units']} episodes, seeds "
                     f"{nav_seeds}", [("SR", c)], "on"))
    return rows


def summary_section(metrics: dict) -> list[str]:
    """The report's opening: every claim's verdict with its interval, grouped by comparison, written from
    ``metrics`` (the claims and the navigation claims) alone."""
    rows = _summary_rows(metrics)
    claims = [c for _, _, items, _ in rows for _, c in items]
    counts = {v: sum(c["verdict"] == v for c in claims) for v in VERDICTS}
    lines = ["## Summary", "",
             "Every comparison of this report, from the claims below: a paired difference (the first method minus "
             "the second) with its 95 % interval over the units, each unit averaged over the seeds. **holds**: the "
             "interval lies on the better side of zero; **fails**: on the worse side; **inside the noise**: it "
             "contains zero, so these units and seeds cannot tell the two apart (neither a success nor a failure).",
             "", f"{len(claims)} comparisons: {counts['holds']} hold, {counts['inside the noise']} inside the noise, "
             f"{counts['fails']} fail.", ""]
    lines += [f"- {name} ({what}): {_by_verdict(items, word)}." for name, what, items, word in rows]
    return [*lines, ""]


def machine_record() -> dict:
    """What computed the evaluation: CPU model, JAX's backend and device, versions, ``XLA_FLAGS``."""
    import jax
    import jaxlib

    cpu = platform.processor() or platform.machine()
    try:
        with open("/proc/cpuinfo") as f:
            cpu = next((line.split(":", 1)[1].strip() for line in f if line.startswith("model name")), cpu)
    except OSError:
        pass
    dev = jax.devices()[0]
    return {"cpu": cpu, "cores": os.cpu_count(), "system": f"{platform.system()} {platform.machine()}",
            "backend": dev.platform, "device": dev.device_kind, "devices": jax.device_count(),
            "jax": jax.__version__, "jaxlib": jaxlib.__version__, "xla_flags": os.environ.get("XLA_FLAGS", "")}


def reproducibility_section(machine: dict | None) -> list[str]:
    """Where this report's numbers reproduce: the machine that computed them, and what a rerun elsewhere gives."""
    if machine:
        where = (f"The evaluation ran on {machine['cpu']} ({machine['cores']} cores, {machine['system']}), JAX {machine['jax']} / jaxlib "
                 f"{machine['jaxlib']} on {machine['devices']} {machine['backend']} device(s) ({machine['device']}), "
                 f"`XLA_FLAGS` {('`' + machine['xla_flags'] + '`') if machine['xla_flags'] else 'empty'}.")
    else:
        where = "The machine of this evaluation is not recorded (an evaluation stage from before the record)."
    return ["## Reproducible where", "",
            f"{where} Rerun on the same machine with the same configs (below), the demo "
            "gives the same numbers to the last digit. On other machines (other CPUs, other XLA builds) each "
            "figure moves within the float32 rounding of the program that computes it, so an interval that ends "
            "that close to zero can change its verdict: "
            "`docs/evaluation.md#reproducibility-across-machines` in the repository.", ""]


def write_report(out: Path, *, config: dict, random_encoder: bool, metrics: dict, figures: dict, timings: dict,
                 machine: dict | None = None) -> Path:
    """``out/report.md`` from the metrics, figures, timings and configs; every verdict in it is a claim's
    (``demo.claims``). ``machine``: :func:`machine_record` of the process that ran the evaluation."""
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
        *summary_section(metrics),
        *claims_section(metrics, config["demo"]),
        "## Open-loop prediction (DINO distance, token space; lower is better)", "",
        _table(metrics["open_loop_table"], "horizon"), "",
        f"![DINO distance vs horizon]({figures['open_loop']})", "",
        f"![Rollout strip]({figures['rollout_strip']})", "",
        "## Planning (CEM toward the frame "
        f"{config['demo']['plan_horizon']} steps ahead; waypoint-spacing units, yaw in rad)", "",
        f"Seed {metrics['seeds'][0]}, {next(iter(metrics['claims']['planning']['ate'].values()))['units']} held-out "
        "problems (the claims above average the seeds); below, DINO-Reg as the world model on the same problems:", "",
        _table(metrics["planning"], "planner"), "",
        _table(metrics["planning_seeds"]["DINO-Reg"][str(metrics["seeds"][0])], "planner (DINO-Reg world model)"), "",
        f"![Planned vs true trajectories]({figures['plans']})", "",
        "## Closed-loop image-goal navigation (MiniWorld, held-out layouts; success within 1 m)", "",
        f"Each seed's flow model on the same {config['demo']['nav_episodes']} episodes (goals "
        f"{config['demo']['nav_min_goal_dist']:g}-{config['demo']['nav_max_goal_dist']:g} m away, "
        f"{config['demo']['nav_max_steps']} steps; CEM re-plans every step with {config['demo']['nav_samples']} "
        f"candidates, {config['demo']['nav_elites']} elites, {config['demo']['nav_iterations']} iteration(s) and "
        f"{config['demo']['nav_sampler_steps']} Euler steps per prediction), the policies' draws from the seed; "
        "the table is the mean over "
        f"the seeds {', '.join(map(str, metrics['seeds']))}, each claim paired over episodes with each episode "
        f"averaged over the seeds; the strip shows seed {metrics['seeds'][0]}'s CEM episodes.", "",
        _table(metrics["navigation"], "policy (mean over seeds)"), "",
        *[f"- {_nav_claim(name, metric, c)}" for metric, r in metrics.get("navigation_claims", {}).items()
          for name, c in r.items()], "",
        *([f"![Navigation]({figures['navigation']})", ""] if "navigation" in figures else []),
        "## Training", "",
        f"![Training loss]({figures['loss']})", "",
        "## Timings (s)", "",
        "\n".join(f"- {k}: {v:.1f}" for k, v in timings.items()), "",
        *reproducibility_section(machine),
        "## Exact configs", "",
        "```json", json.dumps(config, indent=1, default=str), "```", "",
    ]
    path = out / "report.md"
    path.write_text("\n".join(lines))
    return path
