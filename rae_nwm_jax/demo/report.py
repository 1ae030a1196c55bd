"""The demo's report: the combined tables and figures of both models, and ``report.md``."""

from __future__ import annotations

import json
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
    """The claims table (paired differences, 95 % intervals) and what they show and do not."""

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
    lines += ["", "### What this shows and what it does not", "", *_reading(metrics, d), ""]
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
    # The two navigation claims the demo makes (every comparison is listed under Navigation below).
    from rae_nwm_jax.runners.navigate import POLICY_LABELS

    cl = metrics.get("navigation_claims", {})
    greedy = cl.get("success_rate", {}).get(POLICY_LABELS["greedy"])
    cem_random = cl.get("success", {}).get(f"{POLICY_LABELS['cem']} - {POLICY_LABELS['random']}")
    if greedy:
        line += f" Goal-greedy's SR above zero: {fmt(greedy)} ({greedy['verdict']})."
    if cem_random:
        line += f" CEM's SR above the random walk's: {fmt(cem_random)} ({cem_random['verdict']})."
    return line


def _reading(metrics: dict, d: dict) -> list[str]:
    """Plain sentences from the numbers (no verdict is written that the intervals do not give)."""
    from rae_nwm_jax.demo.stages import FLOW, REG

    cl = metrics["claims"]
    ol = cl["open_loop"]
    flow_copy = {w: r[f"{FLOW} - copy last"]["verdict"] for w, r in ol.items()}
    failing = [w for w, v in flow_copy.items() if v != "holds"]
    reg_1s = next((r[f"{REG} - copy last"] for w, r in ol.items() if w == "direct 1 s"), None)
    plan = cl["planning"]
    ate_pm = plan["ate"][f"CEM + {FLOW} - prior mean"]
    yaw_pm = plan["final_yaw_err"][f"CEM + {FLOW} - prior mean"]
    vs_reg = plan["ate"][f"CEM + {FLOW} - CEM + {REG}"]
    g = metrics["diagnosis"].get(FLOW, {}).get("mean")
    oracle = metrics["diagnosis"].get(ORACLE, {}).get("mean")
    out = [
        f"- Open loop: RAE-NWM is below copy-last with the interval below zero at "
        f"{len(flow_copy) - len(failing)} of {len(flow_copy)} reported horizons"
        + (f"; not at {', '.join(failing)}." if failing else "."),
        (f"- DINO-Reg vs copy-last at 1 s (direct): {reg_1s['mean']:+.3f}, {reg_1s['verdict']}." if reg_1s else
         "- DINO-Reg vs copy-last at 1 s: not measured (no 1 s horizon)."),
        f"- Planning, CEM + RAE-NWM vs the prior mean (a plan that never looks at the world model): ATE "
        f"{ate_pm['mean']:+.3f} ({ate_pm['verdict']}), final yaw error {yaw_pm['mean']:+.3f} ({yaw_pm['verdict']})."
        + (f" The score's rank correlation with a candidate's final yaw error is {g['rho_yaw']:.2f}, with its ATE "
           f"{g['rho_ate']:.2f} (1: the score orders candidates exactly by the error)." if g else "")
        + (f" With MiniWorld itself as the world model (the oracle row, same candidates) the same score's rank "
           f"correlation is {oracle['rho_yaw']:.2f} with the yaw error and {oracle['rho_ate']:.2f} with ATE"
           + (": even a perfect model's score orders candidates by their heading more than by their path."
              if oracle["rho_ate"] < oracle["rho_yaw"] else ".") if oracle else ""),
        f"- CEM + RAE-NWM vs CEM + DINO-Reg on ATE (the paper's claim: RAE-NWM lower): {vs_reg['mean']:+.3f} "
        f"({vs_reg['verdict']}).",
        _navigation_line(metrics, d),
        "- What limits the comparisons that do not hold at this size was measured outside the demo, on its "
        "models and problems: training length and the number of held-out windows (`bench/bench_demo_steps.py`, "
        "`bench/RESULTS.md` sections 12 and 12b), CEM with MiniWorld itself as a perfect world model under the "
        "same score (`bench/bench_oracle_score.py`, section 13), that oracle in other scenes and at 8x8 tokens "
        "(`bench/bench_env_score.py`, section 14) and as CEM's world model in these navigation episodes "
        "(`bench/bench_nav_oracle.py`, section 15), navigation on more episodes (`bench/bench_nav_episodes.py`, "
        "section 16) and the CEM prior (`bench/bench_prior.py`, section 17). The smallest setting measured that "
        "puts RAE-NWM below copy-last at every reported horizon, the first rollout step (0.25 s) included, is "
        "20000 training steps instead of 5000 (three seeds, every held-out window); 4 Euler steps per prediction "
        "instead of 12 do not (`bench/bench_solvers.py`, section 7c). The CEM prior is fitted per control point "
        "to the logged 8-step windows: with one spread at every point (the demo's prior before, the shape of the "
        "authors' per-dataset priors) CEM + RAE-NWM was not below the prior mean on ATE at any training length "
        "or CEM budget tried (+0.053 [-0.273, +0.380] on these problems), because a candidate's final heading, "
        "which the score tells best, then said nothing about its path; 96 candidates and 24 elites widen the "
        "lead the fitted prior gives (-0.262 [-0.442, -0.082] against the demo's 48 and 12). "
        "CEM's navigation SR is above the random walk's on 96 episodes (eight times these 12, three seeds): "
        "+0.059 [+0.002, +0.116] with the demo's CEM and +0.108 [+0.045, +0.170] with 96 candidates, 24 elites "
        "and 2 iterations, which is level with goal-greedy there; on 12 episodes a difference that size is "
        "inside the noise.",
        f"- Seeds: {len(cl['seeds'])} training runs per model; with so few, an interval over problems or windows "
        "says how sure the comparison is on these problems for these runs, and the per-seed column shows how much "
        "a training run moves it. Nothing here is about pretrained DINOv2 features when the encoder is the random "
        "stand-in.",
    ]
    return out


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
        "## Exact configs", "",
        "```json", json.dumps(config, indent=1, default=str), "```", "",
    ]
    path = out / "report.md"
    path.write_text("\n".join(lines))
    return path
