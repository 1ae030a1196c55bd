"""`rae-nwm demo` at seconds-scale sizes: every stage runs, the report agrees with metrics.json, and a
second run reuses the finished stages instead of redoing them."""

import json
import os

import pytest
from PIL import Image

from rae_nwm_jax.demo import Stage, run_demo

from helpers import miniworld_env_or_skip

pytestmark = [pytest.mark.sim, pytest.mark.slow, pytest.mark.xdist_group("wheel")]

TINY = [
    "demo.trajectories=3", "demo.steps=36", "demo.render=(64, 48)", "train.num_steps=4",
    "train.checkpoint_every=2", "demo.dino_reg_steps=2", "demo.eval_horizons=(4, 8)", "demo.rollout_steps=4",
    "demo.eval_windows=2", "demo.sampler_steps=2", "demo.plan_problems=2", "demo.plan_samples=8",
    "demo.plan_iterations=1", "demo.nav_episodes=1", "demo.nav_max_steps=2", "demo.nav_samples=8", "demo.nav_elites=2",
    # One block in the world model and the random encoder: every stage still runs, and compiling
    # (most of this run) costs a third less.
    "model.depth=1", "demo.random_encoder.num_hidden_layers=1",
    # Two seeds (four training runs): the claims' seed averaging runs. The planning-score diagnosis is
    # off here (its own test: tests/test_planning_diagnostics.py).
    "demo.seeds=(0, 1)", "demo.plan_elites=2", "demo.diagnosis_samples=0",
]


@pytest.fixture(scope="module")
def demo_dir(tmp_path_factory, installed):
    """The reduced demo once, through the installed wheel's `rae-nwm demo` from an empty folder."""
    miniworld_env_or_skip(32, 24).close()
    out = tmp_path_factory.mktemp("demo")
    run = installed(["demo", "--out", str(out), *[a for item in TINY for a in ("--set", item)]])
    assert run.returncode == 0, run.stderr[-3000:]
    return out, json.loads((out / "metrics.json").read_text())


def test_report_files_exist_and_agree_with_metrics(demo_dir):
    out, metrics = demo_dir
    saved = json.loads((out / "metrics.json").read_text())
    assert saved["checks"] == metrics["checks"]
    report = (out / "report.md").read_text()
    assert "RANDOMLY INITIALISED" in report.upper() or "randomly initialised" in report
    for png in ("dino_vs_horizon.png", "rollout_strip.png", "loss_curve.png", "plans.png", "navigation_strip.png"):
        assert f"]({png})" in report
        with Image.open(out / png) as im:
            assert im.size[0] > 100 and im.size[1] > 100
    # Every open-loop number in the table is the one in metrics.json, and the check follows from them.
    table = saved["open_loop_table"]
    # direct at 4 and 8 frames; the 4-step rollout at the authors' reported steps 1, 2, 3, 4
    assert len(table) == 2 + 4
    for label, row in table.items():
        assert f"| {label} | " + " | ".join(f"{v:.3f}" for v in row.values()) + " |" in report
    name = "RAE-NWM (flow, Euler)"
    assert saved["checks"]["beats_copy_last_everywhere"] == all(r[name] < r["copy last frame"] for r in table.values())
    plan = saved["planning"]
    assert saved["checks"]["beats_random_ate"] == (plan["CEM + world model"]["ate"] < plan["random (prior sample)"]["ate"])
    assert set(saved["navigation"]) == {"CEM + world model", "random walk", "goal-greedy (no world model)"}
    for row in saved["navigation"].values():
        assert 0.0 <= row["spl"] <= row["sr"] <= 1.0
    # CEM against each baseline on the same episodes, paired; the SR difference is the SRs' difference
    from rae_nwm_jax.demo.claims import fmt

    # Navigation with every seed's model: the table is the seeds' mean of each seed's runner summary.
    nav_seeds = saved["navigation_seeds"]
    assert sorted(nav_seeds) == ["0", "1"]
    for name, row in saved["navigation"].items():
        for k, v in row.items():
            assert v == pytest.approx(sum(nav_seeds[s][name][k] for s in nav_seeds) / 2)
    nav_claims = saved["navigation_claims"]
    for name in ("random walk", "goal-greedy (no world model)"):
        c = nav_claims["success"][f"CEM + world model - {name}"]
        assert c["mean"] == pytest.approx(saved["navigation"]["CEM + world model"]["sr"] - saved["navigation"][name]["sr"])
        assert c["higher_is_better"] and c["seeds"] == 2
        assert c["verdict"] == ("holds" if c["lo"] > 0 else "fails" if c["hi"] < 0 else "inside the noise")
        d = nav_claims["final_distance"][f"CEM + world model - {name}"]
        assert f"- CEM + world model - {name} (final distance, m, lower is better): {fmt(d)} ({d['verdict']}" in report
        sr = nav_claims["success_rate"][name]
        assert sr["mean"] == pytest.approx(saved["navigation"][name]["sr"])
        assert f"- {name} (SR, higher is better): {fmt(sr)} ({sr['verdict']}" in report
    # The demo composes the runners: their own reports sit in the eval stage, with the same numbers,
    # and both planning evaluations used the prior fitted to the training split.
    ev = out / "eval"
    runner_plan = json.loads((ev / "planning" / "plan_metrics.json").read_text())["metrics"]
    assert json.dumps(runner_plan, sort_keys=True) == json.dumps(plan, sort_keys=True)  # NaN-safe
    for s, sub in (("0", "navigation"), ("1", "navigation_train_flow_seed1")):
        runner_nav = json.loads((ev / sub / "navigation.json").read_text())
        assert runner_nav["summary"] == nav_seeds[s] and runner_nav["draw_seed"] == int(s)
    assert json.loads((ev / "prior.json").read_text()) == saved["prior"]
    # Fitted per control point of the curve sampler (planning.fit_prior): every point drives forward.
    assert len(saved["prior"]["mu"]) == 3 and all(row[0] > 0 for row in saved["prior"]["mu"])
    # The navigation's prior: one spread at every point (its first step must be free to turn), recorded
    # by the runner.
    nav_prior = json.loads((ev / "nav_prior.json").read_text())
    assert len(nav_prior["mu"]) == 3 and all(isinstance(x, float) for x in nav_prior["mu"]) and nav_prior["mu"][0] > 0
    recorded = json.loads((ev / "navigation" / "navigation.json").read_text())["prior"]
    assert recorded["source"] == str(ev / "nav_prior.json") and list(recorded["mu"]) == nav_prior["mu"]
    # The random encoder has no RAE statistics: the demo caches raw tokens, said so in the cache, and
    # training records it, so eval/plan/navigate accept the pair.
    from rae_nwm_jax.data.token_cache import TokenCache
    from rae_nwm_jax.train.checkpoint import trained_encoder, trained_token_normalization

    assert TokenCache(out / "tokens" / "cache").normalized is False
    assert trained_token_normalization(out / "train_flow") is False
    # ... and the encoder the tokens came from (by content digests), which eval/plan/serve check.
    assert trained_encoder(out / "train_flow") == TokenCache(out / "tokens" / "cache").encoder
    assert set(trained_encoder(out / "train_flow")) >= {"config_sha256", "weights_sha256", "stats_sha256"}
    assert '"num_steps": 4' in report  # the exact configs are in the report
    # Every claim row (paired difference, interval, verdict) is metrics.json's, over both seeds.

    claims = saved["claims"]
    assert claims["seeds"] == [0, 1]
    rows = [(n, w, c, "windows") for w, r in claims["open_loop"].items() for n, c in r.items()]
    rows += [(f"{n} ({m})", "planning", c, "problems") for m, r in claims["planning"].items() for n, c in r.items()]
    assert len(rows) == 3 * len(table) + 8
    for name, where, c, unit in rows:
        name = name if unit == "problems" else f"{name} (DINO distance)"
        per_seed = " / ".join(f"{v:+.3f}" for v in c["per_seed"])
        assert f"| {name} | {where} | {fmt(c)} | {c['units']} {unit} | {c['verdict']} | {per_seed} |" in report
        assert c["seeds"] == 2 and len(c["per_seed"]) == 2
        assert c["lo"] <= c["mean"] <= c["hi"]
        assert c["verdict"] == ("holds" if c["hi"] < 0 else "fails" if c["lo"] > 0 else "inside the noise")
    # The report opens with every claim's verdict and interval, written from the claims: a comparison
    # inside the noise is listed as inside the noise, never as a failed check.
    from rae_nwm_jax.demo.report import METRIC_NAMES

    assert report.index("## Summary") < report.index("## Claims") and "**NO**" not in report
    summary = report.split("## Summary", 1)[1].split("## Claims", 1)[0].splitlines()
    listed = [(n, w, c) for w, r in claims["open_loop"].items() for n, c in r.items()]
    listed += [(n, METRIC_NAMES[m], c) for m, r in claims["planning"].items() for n, c in r.items()]
    listed += [(n, METRIC_NAMES[m], c) for m, r in nav_claims.items() if m != "success_rate" for n, c in r.items()]
    listed += [(f"{n}'s SR above zero", "SR", c) for n, c in nav_claims["success_rate"].items()]
    for name, where, c in listed:
        bullet = next(line for line in summary if line.startswith(f"- {name} ("))
        parts = bullet.split("**")
        assert f"{where} {fmt(c)}" in dict(zip(parts[1::2], parts[2::2]))[c["verdict"]], (name, where, bullet)
    assert f"{len(listed)} comparisons: " in "\n".join(summary)
    # Where the numbers reproduce: the machine the evaluation recorded, and the cross-machine section.
    machine = json.loads((out / "eval" / "stage.json").read_text())["result"]["machine"]
    assert "## Reproducible where" in report and f"JAX {machine['jax']} / jaxlib {machine['jaxlib']}" in report
    assert "docs/evaluation.md#reproducibility-across-machines" in report
    # The planning claims are over every held-out problem of both seeds' runner reports.
    per = json.loads((ev / "planning" / "plan_metrics.json").read_text())["per_problem"]
    assert claims["planning"]["ate"]["CEM + RAE-NWM (flow, Euler) - prior mean"]["units"] == len(per["problems"])
    # A DINO-Reg run records its one-evaluation sampler, so every command runs it as DINO-Reg by default.
    from rae_nwm_jax.api import load_world_model
    from rae_nwm_jax.flow.samplers import SamplerConfig

    assert load_world_model(out / "train_dino_reg").sampler == SamplerConfig("dino_reg", 1)
    assert load_world_model(out / "train_flow").sampler is None


def test_rerun_reuses_finished_stages(demo_dir):
    out, metrics = demo_dir
    marks = {p.parent.name: p.read_text() for p in out.glob("*/stage.json")}
    assert {"data", "encoder", "tokens", "train_flow", "train_dino_reg", "train_flow_seed1", "train_dino_reg_seed1",
            "eval"} <= set(marks)
    again = run_demo(out, overrides=TINY)
    assert again["checks"] == metrics["checks"]
    assert {p.parent.name: p.read_text() for p in out.glob("*/stage.json")} == marks  # nothing redone
    # How often a run checkpoints is how it executes, not what it trains: still nothing redone
    run_demo(out, overrides=[*TINY, "train.checkpoint_every=3"])
    assert {p.parent.name: p.read_text() for p in out.glob("*/stage.json")} == marks


def test_stage_redoes_only_what_changed(tmp_path):
    """The demo's unit of reuse: same inputs keep a finished stage; changed inputs wipe and redo it;
    an unfinished stage keeps its partial content (the token cache and checkpoints resume); a stage
    whose inputs name an upstream stage's key is redone when that one changes."""
    up = Stage(tmp_path, "up", {"n": 1})
    (up.dir / "result.txt").write_text("a")
    up.finish({"value": 1})
    down = Stage(tmp_path, "down", {"up": up.key, "k": 2})
    (down.dir / "partial.txt").write_text("half")
    again = Stage(tmp_path, "up", {"n": 1})
    assert again.done and again.result["value"] == 1 and (again.dir / "result.txt").read_text() == "a"
    resumed = Stage(tmp_path, "down", {"up": up.key, "k": 2})
    assert not resumed.done and (resumed.dir / "partial.txt").is_file()  # interrupted: kept for resuming
    changed = Stage(tmp_path, "up", {"n": 2})
    assert not changed.done and not (changed.dir / "result.txt").exists() and changed.key != up.key
    redo = Stage(tmp_path, "down", {"up": changed.key, "k": 2})
    assert not redo.done and not (redo.dir / "partial.txt").exists()


FIGURES = ("figure:open_loop", "figure:rollout_curve", "figure:rollout_strip", "figure:plans", "figure:gate")


def test_notebook_on_the_demo_reproduces_its_report(demo_dir, tmp_path, monkeypatch):
    """notebooks/evaluate_checkpoint.ipynb with RAE_NWM_DEMO: every named figure is shown, the
    kernel's backend stays inline after every cell, and its saved numbers are the demo report's
    (which are what run_eval / run_plan returned for these settings), exactly."""
    nbformat = pytest.importorskip("nbformat")
    nbclient = pytest.importorskip("nbclient")
    pytest.importorskip("ipykernel")
    from pathlib import Path

    out, metrics = demo_dir
    root = Path(__file__).parents[1]
    monkeypatch.setenv("RAE_NWM_DEMO", str(out))
    monkeypatch.setenv("RAE_NWM_OUT", str(tmp_path / "nb"))
    monkeypatch.setenv("XLA_FLAGS", os.environ["TESTS_ONE_DEVICE_XLA_FLAGS"])  # one device, as the demo ran
    nb = nbformat.read(root / "notebooks" / "evaluate_checkpoint.ipynb", as_version=4)
    probe = "import matplotlib; print('BACKEND=' + matplotlib.get_backend())"
    cells = []
    for cell in nb.cells:
        cells.append(cell)
        if cell.cell_type == "code":
            cells.append(nbformat.v4.new_code_cell(probe, metadata={"tags": ["probe"]}))
    nb.cells = cells
    nbclient.NotebookClient(nb, timeout=600, kernel_name="python3", resources={"metadata": {"path": str(root)}}).execute()
    outputs = {tag: [o for c in nb.cells if tag in c.metadata.get("tags", []) for o in c.get("outputs", [])]
               for tag in {t for c in nb.cells for t in c.metadata.get("tags", [])}}
    assert not [o for outs in outputs.values() for o in outs if o.get("output_type") == "error"]
    for tag in FIGURES:
        assert any("image/png" in o.get("data", {}) for o in outputs[tag]), f"{tag} shows no figure"
    backends = [o["text"].strip() for o in outputs["probe"]]
    assert len(backends) == sum(c.cell_type == "code" for c in nb.cells) // 2
    assert all(b.split("=", 1)[1] in ("inline", "module://matplotlib_inline.backend_inline") for b in backends), backends
    saved = json.loads((tmp_path / "nb" / "notebook_results.json").read_text())
    assert "step 4" in saved["checkpoint"]  # which checkpoint step was loaded is said
    assert json.dumps(saved["open_loop"], sort_keys=True) == json.dumps(metrics["open_loop"]["RAE-NWM (flow, Euler)"],
                                                                        sort_keys=True)  # fmt: skip
    assert json.dumps(saved["planning"], sort_keys=True) == json.dumps(metrics["planning"], sort_keys=True)
    train_names = (out / "data" / "data_splits" / "miniworld" / "train" / "traj_names.txt").read_text().split()
    retrieved = saved["rollout_strip"]["retrieved"]
    assert all(name in train_names for name, _ in retrieved), (retrieved, train_names)  # never the query's frames
    assert saved["rollout_strip"]["trajectory"] not in train_names


def test_each_training_stage_times_its_own_run(demo_dir):
    """A training stage's ``seconds`` (the report's Timings) is its own run's time, not the time since
    the first training run began: each run starts after the previous one finished, and its seconds
    are its own start to its own finish (the stages' recorded times, one clock; no file mtimes)."""
    out, _ = demo_dir
    runs = sorted((json.loads((out / name / "stage.json").read_text())["result"] for name in os.listdir(out)
                   if name.startswith("train_")), key=lambda r: r["started"])
    assert len(runs) == 4
    for before, after in zip(runs, runs[1:]):
        assert after["started"] >= before["finished"]
    for r in runs:
        assert 0 < r["seconds"] == r["finished"] - r["started"]
