"""`rae-nwm demo`: the whole system end to end on the embedded MiniWorld default, on a CPU.

Stages (each writes under ``OUT/<stage>/`` and is reused on a re-run when its inputs are unchanged,
so an interrupted demo resumes instead of starting over; training resumes from its checkpoints):

1. ``data``: collect MiniWorld exploration trajectories in the NWM format.
2. ``encoder``: the DINOv2 interface: a converted pretrained encoder (``--encoder``) or a randomly
   initialised small DINOv2 with registers (said plainly in the output and the report).
3. ``tokens``: the token cache of every frame.
4. ``train_flow`` / ``train_dino_reg``: the small CDiT-DH through the real training loop (mesh and
   sharding code path, orbax checkpoints, progress bar), flow matching and the DINO-Reg baseline.
5. ``eval``: open-loop direct prediction and rollouts vs "copy the last context frame" and DINO-Reg;
   CEM planning (ATE/RPE) vs world-model-free plans; closed-loop navigation (SR/SPL) vs random and
   goal-greedy policies.
6. ``report.md`` with the metrics table, PNG plots and the exact configs used.
"""

from __future__ import annotations

import copy
import hashlib
import json
import shutil
import time
from pathlib import Path

import numpy as np


def _digest(obj) -> str:
    return hashlib.sha256(json.dumps(obj, sort_keys=True, default=str).encode()).hexdigest()[:16]


class Stage:
    """A directory whose content is a pure function of ``inputs``; ``done`` marks it complete.

    A stage whose recorded inputs differ from the current ones is wiped and redone; a stage that was
    interrupted (no ``done`` marker) keeps its partial content so resumable work (the token cache,
    training checkpoints) picks up where it stopped.
    """

    def __init__(self, root: Path, name: str, inputs: dict):
        self.dir = root / name
        self.name = name
        self.inputs = inputs
        self.key = _digest(inputs)
        self._t0 = time.perf_counter()
        marker = self.dir / "stage.json"
        if marker.is_file() and json.loads(marker.read_text()).get("key") != self.key:
            print(f"[demo] {name}: inputs changed, redoing it")
            shutil.rmtree(self.dir)
        self.dir.mkdir(parents=True, exist_ok=True)
        if not marker.is_file():
            marker.write_text(json.dumps({"key": self.key, "inputs": inputs, "done": False}, default=str, indent=1))

    @property
    def done(self) -> bool:
        return json.loads((self.dir / "stage.json").read_text())["done"]

    def finish(self, result: dict | None = None) -> None:
        """Mark the stage complete; ``seconds`` is the time of the run that completed it."""
        rec = json.loads((self.dir / "stage.json").read_text())
        rec.update(done=True, result={"seconds": time.perf_counter() - self._t0, **(result or {})})
        (self.dir / "stage.json").write_text(json.dumps(rec, default=str, indent=1))

    @property
    def result(self) -> dict:
        return json.loads((self.dir / "stage.json").read_text()).get("result", {})


def _log(msg: str) -> None:
    print(f"[demo] {msg}", flush=True)


def collect_data(out: Path, d: dict) -> Stage:
    from rae_nwm_jax.runners.data import CollectMiniworldJob, run_collect_miniworld

    st = Stage(out, "data", {k: d[k] for k in ("env", "trajectories", "steps", "render", "seed")})
    if not st.done:
        _log(f"collecting {d['trajectories']} MiniWorld '{d['env']}' trajectories of {d['steps']} frames")
        run_collect_miniworld(CollectMiniworldJob(out=str(st.dir), env=d["env"], trajectories=d["trajectories"],
                                                  seed=d["seed"], steps=d["steps"], width=d["render"][0],
                                                  height=d["render"][1]))  # fmt: skip
        st.finish()
    return st


def make_encoder(out: Path, d: dict, encoder_dir: str | None) -> tuple[Path, bool]:
    """The encoder folder and whether it is the random stand-in."""
    if encoder_dir is not None:
        _log(f"encoder: the pretrained DINOv2 at {encoder_dir}")
        return Path(encoder_dir), False
    import jax
    from transformers import Dinov2WithRegistersConfig

    from rae_nwm_jax.encoders import dinov2

    st = Stage(out, "encoder", {"random_encoder": d["random_encoder"], "seed": d["seed"]})
    if not st.done:
        hf = Dinov2WithRegistersConfig(**d["random_encoder"])
        params = dinov2.init_params(dinov2.DinoV2Config.from_hf(hf), jax.random.key(d["seed"]))
        dinov2.save_converted(st.dir / "dinov2", hf.to_json_string(), params)
        st.finish()
    _log("encoder: a RANDOMLY INITIALISED small DINOv2 with registers (no pretrained weights were given; "
         "pass --encoder DIR with a converted or Hugging Face DINOv2 for real features)")
    return st.dir / "dinov2", True


def cache_tokens(out: Path, d: dict, data: Stage, encoder_dir: Path) -> Stage:
    from rae_nwm_jax.data import token_cache
    from rae_nwm_jax.runners.data import CacheTokensJob, run_cache_tokens

    ident = token_cache.encoder_identity(encoder_dir)
    st = Stage(out, "tokens", {"data": data.key, "encoder": ident, "image_size": d["image_size"]})
    if not st.done:
        res = run_cache_tokens(CacheTokensJob(data=str(data.dir), encoder=str(encoder_dir), out=str(st.dir / "cache"),
                                              dtype="float32", batch=32, image_size=d["image_size"]))  # fmt: skip
        st.finish({"skipped": sum(res.results["skipped"].values()), "skip_report": res.text})
    return st


def train_config(config: dict, data: Stage, tokens: Stage, objective: str) -> dict:
    cfg = copy.deepcopy(config)
    cfg.pop("demo")
    cfg["data"].update(root=str(data.dir), token_cache=str(tokens.dir / "cache"))
    cfg["train"]["objective"] = objective
    if objective == "dino_reg":
        cfg["train"]["num_steps"] = config["demo"]["dino_reg_steps"]
    return cfg


def train_model(out: Path, name: str, cfg: dict) -> Stage:
    from rae_nwm_jax.train.loop import train

    st = Stage(out, name, {"config": cfg})
    if not st.done:
        _log(f"{name}: training {cfg['train']['num_steps']} steps ({cfg['train']['objective']})")
        res = train(cfg, str(st.dir))
        if res["status"] != "done":
            raise RuntimeError(f"{name}: training stopped with status {res['status']!r} at step {res['step']}")
        st.finish({"step": res["step"]})
    return st


# ------------------------------------------------------------------------------------ evaluation


def _test_trajectories(data: Stage, tokens: Stage):
    from rae_nwm_jax.data.miniworld import DATASET
    from rae_nwm_jax.eval.open_loop import load_trajectories

    return load_trajectories(data.dir, DATASET, "test", cache=tokens.dir / "cache")


def evaluate_open_loop(d: dict, trajs, flow, reg, key) -> dict:
    """Direct prediction and rollouts of both models on the held-out trajectories."""
    from rae_nwm_jax.eval import open_loop as ol
    from rae_nwm_jax.flow.samplers import SamplerConfig

    horizons = tuple(d["eval_horizons"])
    base = dict(horizons=horizons, rollout_lengths=(d["rollout_steps"],), context=flow.cfg.context,
                stride=4, max_windows=d["eval_windows"], batch_size=8)
    out = {}
    for name, wm, sampler in (("RAE-NWM (flow, Euler)", flow, SamplerConfig("euler", d["sampler_steps"])),
                              ("DINO-Reg", reg, SamplerConfig("dino_reg"))):
        _log(f"open-loop evaluation: {name}")
        out[name] = ol.evaluate_prediction(wm.apply_fn, wm.variables, trajs, key,
                                           ol.PredictionConfig(**base, sampler=sampler))
    return out


def _retrieve_frames(pred, traj_tokens):
    """Index of the nearest logged frame (DINO distance) for each predicted token set ``[T, L, D]``."""
    from rae_nwm_jax.planning.scores import dino_distance

    d = np.asarray(dino_distance(pred[:, None], traj_tokens[None]))  # [T, frames]
    return d.argmin(axis=1)


def rollout_strip(path: Path, data: Stage, trajs, flow, d: dict, key) -> Path:
    """Predicted (nearest-frame retrieval) vs true frames for one held-out rollout."""
    import jax.numpy as jnp
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from PIL import Image

    from rae_nwm_jax.data import actions as actions_lib
    from rae_nwm_jax.flow.samplers import SamplerConfig

    tr, c, steps = trajs[0], flow.cfg.context, d["rollout_steps"]
    t = c - 1
    acts = actions_lib.step_deltas(tr.positions[t:t + steps + 1], tr.yaws[t:t + steps + 1], tr.spacing)
    ctx = jnp.asarray(tr.tokens[None, t - c + 1:t + 1], jnp.float32)
    pred = np.asarray(flow.rollout(ctx, jnp.asarray(acts[None], jnp.float32), key,
                                   sampler=SamplerConfig("euler", d["sampler_steps"])))[0]
    nearest = _retrieve_frames(pred, np.asarray(tr.tokens, np.float32))
    fig, axes = plt.subplots(2, steps, figsize=(1.6 * steps, 3.6))
    for i in range(steps):
        for row, idx, label in ((0, t + 1 + i, "true"), (1, int(nearest[i]), "predicted (nearest frame)")):
            ax = axes[row, i]
            ax.imshow(Image.open(tr.frames_dir / f"{idx}.jpg"))
            ax.set_xticks([]), ax.set_yticks([])
            ax.set_title(f"t+{i + 1}" if row == 0 else f"#{idx}", fontsize=8)
            if i == 0:
                ax.set_ylabel(label, fontsize=8)
    fig.suptitle(f"Rollout on held-out {tr.name}: true frames (top) vs the logged frame nearest to each "
                 "predicted token map (bottom)", fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return path


def data_prior(data: Stage):
    """CEM prior fitted to the collected training steps: forward mean/std of one step and a lateral
    spread as large as the forward step (turns up to ~45 degrees per control point)."""
    from rae_nwm_jax.data import actions as actions_lib
    from rae_nwm_jax.data import nwm_format
    from rae_nwm_jax.data.miniworld import DATASET
    from rae_nwm_jax.planning.trajectory_samplers import Prior

    spacing = nwm_format.spacing_for(DATASET)
    steps = np.concatenate([actions_lib.step_deltas(tr.positions, tr.yaws, spacing)
                            for tr in nwm_format.load_split(data.dir, DATASET, "train")])
    fwd, spread = float(steps[:, 0].mean()), float(steps[:, 0].std())
    return Prior((fwd, 0.0, 0.0), (max(spread, 1e-3), fwd, 0.1))


def evaluate_planning(d: dict, trajs, flow, prior, key) -> tuple[dict, dict]:
    """CEM with the world model vs world-model-free plans on the same problems; plus a few plans to plot."""
    import jax

    from rae_nwm_jax.eval import trajectory_metrics as tm
    from rae_nwm_jax.eval.open_loop import planning_baselines
    from rae_nwm_jax.flow.samplers import SamplerConfig
    from rae_nwm_jax.planning.cem import CEMConfig, WorldModelRollout, plan_sharded

    cem = CEMConfig(num_samples=d["plan_samples"], horizon=d["plan_horizon"], opt_steps=d["plan_iterations"],
                    rollout_stride=d["plan_stride"])
    rollout_fn = WorldModelRollout(flow.apply_fn, SamplerConfig("euler", d["sampler_steps"]))
    spacing = trajs[0].spacing
    c = flow.cfg.context
    _log(f"CEM planning on {d['plan_problems']} held-out problems")
    per = tm.evaluate_planning(flow.variables, trajs, spacing, rollout_fn=rollout_fn, cfg=cem,
                               prior=prior.arrays(cem.num_control_points), key=key, context=c, every=4,
                               batch_size=8, max_problems=d["plan_problems"])
    rows = {"CEM + RAE-NWM": tm.summarize(per)}
    base = planning_baselines(trajs, spacing, cfg=cem, prior=prior, key=jax.random.fold_in(key, 1), context=c, every=4,
                              max_problems=d["plan_problems"])
    rows.update({name: {**tm.summarize(v), "score": float("nan")} for name, v in base.items()})
    starts = tm.planning_starts([len(t) for t in trajs], cem.horizon, c, every=4)[:4]
    ctx, goal, gt, _ = tm.planning_batch(trajs, starts, cem.horizon, c, spacing)
    mu, sigma = (np.broadcast_to(a, (len(starts), *a.shape)) for a in prior.arrays(cem.num_control_points))
    res = plan_sharded(flow.variables, ctx, goal, mu, sigma, jax.random.fold_in(key, 2), rollout_fn=rollout_fn, cfg=cem)
    plans = {"planned": np.asarray(res.trajectory).tolist(), "true": np.asarray(gt).tolist()}
    return rows, plans


def evaluate_navigation(d: dict, flow, encoder_dir: Path, prior, key) -> dict:
    from rae_nwm_jax.api import load_encoder
    from rae_nwm_jax.eval import navigation as nav
    from rae_nwm_jax.flow.samplers import SamplerConfig
    from rae_nwm_jax.planning.cem import CEMConfig, WorldModelRollout

    cfg = nav.NavConfig(env=d["nav_env"], episodes=d["nav_episodes"], seed=10_000, max_steps=d["nav_max_steps"],
                        width=d["render"][0], height=d["render"][1], image_size=d["image_size"],
                        context=flow.cfg.context)
    enc = load_encoder(encoder_dir, image_size=d["image_size"])
    cem = CEMConfig(num_samples=d["nav_samples"], horizon=d["plan_horizon"], opt_steps=d["nav_iterations"],
                    rollout_stride=d["plan_stride"])
    rollout_fn = WorldModelRollout(flow.apply_fn, SamplerConfig("euler", d["sampler_steps"]))
    policies = {"CEM + RAE-NWM": nav.cem_policy(rollout_fn, flow.variables, cem, prior, cfg.spacing),
                "random walk": nav.random_policy(prior, cem.horizon, cfg.spacing, cem.num_control_points),
                "goal-greedy (no world model)": nav.greedy_policy(cfg.greedy_step, cfg.greedy_turn)}
    _log(f"closed-loop navigation: {cfg.episodes} episodes x {len(policies)} policies")
    return nav.navigate(enc.encode, cfg, key, policies=policies)


# ---------------------------------------------------------------------------------------- report


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _losses(workdir: Path) -> tuple[list[int], list[float]]:
    from rae_nwm_jax.train.metrics import read_metrics

    by_step = {r["step"]: r["loss"] for r in read_metrics(str(workdir)) if "loss" in r}  # resumed runs repeat steps
    steps = sorted(by_step)
    return steps, [by_step[s] for s in steps]


def plot_losses(path: Path, runs: dict[str, Path]) -> Path:
    plt = _plt()
    fig, ax = plt.subplots(figsize=(6, 3.5))
    for name, wd in runs.items():
        ax.plot(*_losses(wd), label=name)
    ax.set_xlabel("step"), ax.set_ylabel("training loss"), ax.set_yscale("log"), ax.legend(), ax.grid(alpha=0.3)
    fig.tight_layout(), fig.savefig(path, dpi=100), plt.close(fig)
    return path


def open_loop_rows(ol: dict) -> dict[str, dict[str, float]]:
    """Horizon -> DINO distance of each model and of copy-last-frame (direct and rollout)."""
    rows = {}
    first = next(iter(ol.values()))
    for mode in [m for m in first if m != "skipped"]:
        for h, m in first[mode].items():
            if not isinstance(m, dict):
                continue
            label = f"{'direct' if mode == 'direct' else 'rollout'} {int(h)} frames ({m['seconds']:g} s)"
            rows[label] = {name: res[mode][h]["dino"]["mean"] for name, res in ol.items()}
            rows[label]["copy last frame"] = m["copy_last"]["mean"]
    return rows


def plot_open_loop(path: Path, ol: dict) -> Path:
    plt = _plt()
    fig, axes = plt.subplots(1, 2, figsize=(10, 3.6))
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
    fig.tight_layout(), fig.savefig(path, dpi=100), plt.close(fig)
    return path


def plot_plans(path: Path, plans: dict) -> Path:
    plt = _plt()
    n = len(plans["true"])
    fig, axes = plt.subplots(1, n, figsize=(3 * n, 3))
    for ax, planned, true in zip(np.atleast_1d(axes), plans["planned"], plans["true"]):
        for xy, style, label in ((true, "k.-", "true"), (planned, "o-", "CEM plan")):
            xy = np.concatenate([[[0.0, 0.0]], np.asarray(xy)])
            ax.plot(xy[:, 1], xy[:, 0], style, label=label)
        ax.set_aspect("equal", "datalim"), ax.invert_xaxis(), ax.grid(alpha=0.3)
        ax.set_xlabel("left (spacings)"), ax.set_ylabel("forward (spacings)")
    np.atleast_1d(axes)[0].legend(fontsize=8)
    fig.suptitle("Planned vs logged trajectories (held-out problems, start frame at the origin)", fontsize=9)
    fig.tight_layout(), fig.savefig(path, dpi=100), plt.close(fig)
    return path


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
        f"- CEM with RAE-NWM beats the random plan on ATE: **{'yes' if checks['beats_random_ate'] else 'NO'}**",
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


# ------------------------------------------------------------------------------------------- run


def run_demo(out: str | Path, encoder: str | None = None, config: str | dict = "demo", overrides=()) -> dict:
    """Run (or resume) the demo under ``out``; returns the metrics written to ``out/metrics.json``."""
    import jax

    from rae_nwm_jax.api import load_world_model
    from rae_nwm_jax.configs import load_config
    from rae_nwm_jax.configs import apply_overrides

    out = Path(out).absolute()
    out.mkdir(parents=True, exist_ok=True)
    cfg = apply_overrides(load_config(config) if isinstance(config, str) else copy.deepcopy(config), overrides)
    d = cfg["demo"]
    timings = {}

    def timed(name, fn, *args):
        t0 = time.perf_counter()
        res = fn(*args)
        timings[name] = time.perf_counter() - t0
        return res

    data = collect_data(out, d)
    encoder_dir, random_encoder = make_encoder(out, d, encoder)
    tokens = cache_tokens(out, d, data, encoder_dir)
    flow_stage = train_model(out, "train_flow", train_config(cfg, data, tokens, "flow"))
    reg_stage = train_model(out, "train_dino_reg", train_config(cfg, data, tokens, "dino_reg"))
    stages = {"collect data": data, "token cache": tokens, "train RAE-NWM": flow_stage, "train DINO-Reg": reg_stage}

    ev = Stage(out, "eval", {"flow": flow_stage.key, "reg": reg_stage.key, "tokens": tokens.key, "demo": d})
    if not ev.done:
        key = jax.random.key(d["seed"])
        flow, reg = load_world_model(flow_stage.dir), load_world_model(reg_stage.dir)
        trajs = _test_trajectories(data, tokens)
        prior = data_prior(data)
        ol = timed("open-loop eval", evaluate_open_loop, d, trajs, flow, reg, jax.random.fold_in(key, 1))
        figures = {
            "open_loop": plot_open_loop(ev.dir / "dino_vs_horizon.png", ol).name,
            "rollout_strip": timed("rollout strip", rollout_strip, ev.dir / "rollout_strip.png", data, trajs, flow, d,
                                   jax.random.fold_in(key, 2)).name,
            "loss": plot_losses(ev.dir / "loss_curve.png", {"RAE-NWM (flow matching)": flow_stage.dir,
                                                            "DINO-Reg": reg_stage.dir}).name,
        }
        plan_rows, plans = timed("planning", evaluate_planning, d, trajs, flow, prior, jax.random.fold_in(key, 3))
        figures["plans"] = plot_plans(ev.dir / "plans.png", plans).name
        nav = timed("navigation", evaluate_navigation, d, flow, encoder_dir, prior, jax.random.fold_in(key, 4))
        table = open_loop_rows(ol)
        name = "RAE-NWM (flow, Euler)"
        metrics = {
            "open_loop": ol, "open_loop_table": table, "planning": plan_rows, "plans": plans,
            "navigation": nav["summary"],
            "checks": {
                "beats_copy_last_everywhere": all(r[name] < r["copy last frame"] for r in table.values()),
                "beats_random_ate": plan_rows["CEM + RAE-NWM"]["ate"] < plan_rows["random (prior sample)"]["ate"],
            },
            "random_encoder": random_encoder,
        }
        (ev.dir / "metrics.json").write_text(json.dumps(metrics, indent=1, default=float))
        ev.finish({"figures": figures, "timings": timings})
    metrics = json.loads((ev.dir / "metrics.json").read_text())
    # Seconds of the run that completed each stage (a reused stage keeps its original time).
    timings = {name: st.result["seconds"] for name, st in stages.items() if "seconds" in st.result}
    timings |= ev.result["timings"]
    for name in ev.result["figures"].values():
        shutil.copy(ev.dir / name, out / name)
    shutil.copy(ev.dir / "metrics.json", out / "metrics.json")
    report = write_report(out, config={**cfg, "encoder_dir": str(encoder_dir)}, random_encoder=random_encoder,
                          metrics=metrics, figures=ev.result["figures"], timings=timings)
    _log(f"wrote {report}")
    print(report.read_text().split("## Training")[0])
    return metrics
