"""The notebook's settings (``runners.notebook``): ``RAE_NWM_*`` variables -> the runner jobs it runs.

The notebook itself runs on the reduced demo's outputs in ``tests/test_demo.py`` (figures by tag,
inline backend after every cell, numbers equal to the demo report's)."""

import dataclasses
import json

import pytest

from rae_nwm_jax.data import nwm_format
from rae_nwm_jax.errors import InputError
from rae_nwm_jax.eval.open_loop import PredictionConfig
from rae_nwm_jax.options import job_from_dict
from rae_nwm_jax.planning.cem import CEMConfig
from rae_nwm_jax.runners.evaluate import EvalJob, PlanJob
from rae_nwm_jax.runners.notebook import VARIABLES, notebook_settings


def test_settings_from_variables_default_to_the_protocol_and_the_data(tmp_path):
    nwm_format.write_synthetic_dataset(tmp_path / "data", "recon", 2, 10, image_hw=(12, 16), num_test=1)
    env = {"RAE_NWM_CHECKPOINT": "ckpt", "RAE_NWM_DATA": str(tmp_path / "data"), "RAE_NWM_CACHE": "cache",
           "RAE_NWM_OUT": str(tmp_path / "nb"), "RAE_NWM_HORIZONS": "4 8", "RAE_NWM_ROLLOUT": "8",
           "RAE_NWM_CEM_SAMPLES": "2", "RAE_NWM_SEED": "3"}
    s = notebook_settings(env)
    assert s.eval_job.dataset == "recon"  # the only dataset under the data root
    assert s.eval_job.prediction.horizons == (4, 8) and s.eval_job.prediction.rollout_lengths == (8,)
    assert s.eval_job.prediction.stride == PredictionConfig().stride
    assert s.eval_job.sampler_steps is None and s.plan_job.sampler_steps is None  # the model's own, else 49 (api)
    assert s.plan_job.cem.num_samples == 2 and s.plan_job.cem.num_elites == 2  # elites clipped to the samples
    assert s.eval_job.seed == s.plan_job.seed == 3 and s.eval_job.out == str(tmp_path / "nb" / "open_loop")
    assert "| CEM | 2 samples" in s.table()
    assert notebook_settings({**env, "RAE_NWM_CACHE": ""}).plan_job is None  # planning needs a cache
    for bad, match in (({"RAE_NWM_SEED": "x"}, "RAE_NWM_SEED"), ({"RAE_NWM_HORIZON": "4"}, "unknown notebook variables")):
        with pytest.raises(InputError, match=match):
            notebook_settings({**env, **bad})
    nwm_format.write_synthetic_dataset(tmp_path / "data", "scand", 2, 10, image_hw=(12, 16), num_test=1)
    with pytest.raises(InputError, match="set RAE_NWM_DATASET"):
        notebook_settings(env)  # two datasets: which one is not guessed
    with pytest.raises(InputError, match="RAE_NWM_DEMO"):
        notebook_settings({})


def test_demo_jobs_round_trip_and_variables_override_them(tmp_path):
    ev = EvalJob(checkpoint="c", data="d", dataset="miniworld", out="o", cache="k", sampler_steps=12, seed=5,
                 prediction=PredictionConfig(horizons=(4, 8, 16), rollout_lengths=(8,), stride=4, window_frames=16))
    plan = PlanJob(checkpoint="c", cache="k", data="d", dataset="miniworld", out="p", prior="prior.json",
                   cem=CEMConfig(num_samples=48, horizon=8, opt_steps=2, rollout_stride=4), sampler_steps=12)
    jobs = {"eval": dataclasses.asdict(ev), "plan": dataclasses.asdict(plan)}
    assert job_from_dict(EvalJob, json.loads(json.dumps(jobs["eval"]))) == ev
    assert job_from_dict(PlanJob, json.loads(json.dumps(jobs["plan"]))) == plan
    (tmp_path / "demo" / "eval").mkdir(parents=True)
    (tmp_path / "demo" / "eval" / "jobs.json").write_text(json.dumps(jobs))
    s = notebook_settings({"RAE_NWM_DEMO": str(tmp_path / "demo"), "RAE_NWM_OUT": str(tmp_path / "nb")})
    assert dataclasses.replace(s.eval_job, out="o") == ev and dataclasses.replace(s.plan_job, out="p") == plan
    assert s.encoder == str(tmp_path / "demo" / "encoder" / "dinov2")
    s = notebook_settings({"RAE_NWM_DEMO": str(tmp_path / "demo"), "RAE_NWM_SAMPLER_STEPS": "4"})
    assert s.eval_job.sampler_steps == s.plan_job.sampler_steps == 4
    assert s.eval_job.sampler_shift is None
    s = notebook_settings({"RAE_NWM_DEMO": str(tmp_path / "demo"), "RAE_NWM_SAMPLER_SHIFT": "3"})
    assert s.eval_job.sampler_shift == s.plan_job.sampler_shift == 3.0
    with pytest.raises(InputError, match="jobs.json"):
        notebook_settings({"RAE_NWM_DEMO": str(tmp_path)})
    with pytest.raises(InputError, match="no fields"):
        job_from_dict(EvalJob, {**jobs["eval"], "color": 1})


def test_a_demo_jobs_file_with_the_old_field_names_still_loads(tmp_path):
    """A jobs.json written before the renames (EvalJob.steps, CEMConfig.sampler) reads into today's
    jobs, with a DeprecationWarning naming each new field."""
    ev = EvalJob(checkpoint="c", data="d", dataset="miniworld", out="o", cache="k", sampler_steps=12)
    plan = PlanJob(checkpoint="c", cache="k", data="d", dataset="miniworld", out="p",
                   cem=CEMConfig(num_samples=48, trajectory="line"))
    old_eval = {("steps" if k == "sampler_steps" else k): v for k, v in dataclasses.asdict(ev).items()}
    old_plan = dataclasses.asdict(plan)
    old_plan["cem"]["sampler"] = old_plan["cem"].pop("trajectory")
    (tmp_path / "demo" / "eval").mkdir(parents=True)
    (tmp_path / "demo" / "eval" / "jobs.json").write_text(json.dumps({"eval": old_eval, "plan": old_plan}))
    with pytest.warns(DeprecationWarning) as record:
        s = notebook_settings({"RAE_NWM_DEMO": str(tmp_path / "demo"), "RAE_NWM_OUT": str(tmp_path / "nb")})
    assert {str(w.message).split()[0] for w in record} == {"EvalJob.steps", "CEMConfig.sampler"}
    assert dataclasses.replace(s.eval_job, out="o") == ev and dataclasses.replace(s.plan_job, out="p") == plan


def test_a_dataset_of_ones_own_takes_its_spacing_from_RAE_NWM_SPACING(tmp_path):
    nwm_format.write_synthetic_dataset(tmp_path / "data", "mybot", 2, 10, image_hw=(12, 16), num_test=1)
    env = {"RAE_NWM_CHECKPOINT": "ckpt", "RAE_NWM_DATA": str(tmp_path / "data"), "RAE_NWM_CACHE": "cache"}
    s = notebook_settings({**env, "RAE_NWM_SPACING": "0.31"})
    assert s.eval_job.spacing == s.plan_job.spacing == 0.31 and "| spacing (m per frame) | 0.31 |" in s.table()
    assert notebook_settings(env).eval_job.spacing is None  # a registered dataset's own, in the runners
    for bad in ("nan", "inf", "0", "-0.3", "x"):
        with pytest.raises(InputError, match=f"RAE_NWM_SPACING='{bad}' is not a valid value .*finite, > 0"):
            notebook_settings({**env, "RAE_NWM_SPACING": bad})


def test_the_tables_show_the_demo_folder_that_is_set(tmp_path):
    from rae_nwm_jax.runners.notebook import variables_table, write_demo_jobs

    demo = tmp_path / "demo"
    (demo / "eval").mkdir(parents=True)
    write_demo_jobs(demo / "eval" / "jobs.json", {
        "eval": dataclasses.asdict(EvalJob(checkpoint="c", data="d", dataset="miniworld", out="o")),
        "plan": dataclasses.asdict(PlanJob(checkpoint="c", cache="k", data="d", dataset="miniworld", out="p"))}, demo)
    env = {"RAE_NWM_DEMO": str(demo), "RAE_NWM_OUT": str(tmp_path / "nb")}
    table = variables_table(env)
    assert f"| `RAE_NWM_DEMO` | {VARIABLES['RAE_NWM_DEMO']} | `{demo}` |" in table
    assert f"| `RAE_NWM_SEED` | {VARIABLES['RAE_NWM_SEED']} | unset |" in table
    assert f"| demo folder | {demo} |" in notebook_settings(env).table()
    assert "| demo folder | none |" in notebook_settings({"RAE_NWM_CHECKPOINT": "c", "RAE_NWM_DATA": str(demo),
                                                          "RAE_NWM_DATASET": "miniworld"}).table()


def test_a_copied_demo_folders_settings_point_into_the_copy(tmp_path):
    """The demo writes its jobs with paths relative to its folder: moved elsewhere, the notebook's jobs
    are the copy's checkpoint, data, cache and prior; an older jobs.json of absolute paths still loads
    as it is."""
    from rae_nwm_jax.runners.notebook import write_demo_jobs

    demo = tmp_path / "demo_out"
    (demo / "eval").mkdir(parents=True)
    at = {"checkpoint": str(demo / "train_flow"), "data": str(demo / "data"), "cache": str(demo / "tokens" / "cache")}
    ev = EvalJob(**at, dataset="miniworld", out=str(demo / "eval" / "open_loop" / "train_flow"), sampler_steps=12)
    plan = PlanJob(**at, dataset="miniworld", out=str(demo / "eval" / "planning"), prior=str(demo / "eval" / "prior.json"),
                   cem=CEMConfig(num_samples=48))
    jobs = {"eval": dataclasses.asdict(ev), "plan": dataclasses.asdict(plan)}
    write_demo_jobs(demo / "eval" / "jobs.json", jobs, demo)
    assert str(tmp_path) not in (demo / "eval" / "jobs.json").read_text()
    copy = tmp_path / "elsewhere" / "copied_demo"
    copy.parent.mkdir()
    demo.rename(copy)
    s = notebook_settings({"RAE_NWM_DEMO": str(copy), "RAE_NWM_OUT": str(tmp_path / "nb")})
    assert (s.eval_job.checkpoint, s.eval_job.data, s.eval_job.cache) == (
        str(copy / "train_flow"), str(copy / "data"), str(copy / "tokens" / "cache"))
    assert (s.plan_job.checkpoint, s.plan_job.prior) == (str(copy / "train_flow"), str(copy / "eval" / "prior.json"))
    assert s.eval_job.sampler_steps == 12 and s.plan_job.cem.num_samples == 48 and s.plan_job.dataset == "miniworld"
    assert f"| checkpoint | {copy / 'train_flow'} |" in s.table()
    (copy / "eval" / "jobs.json").write_text(json.dumps(jobs))  # as written before: absolute, no "relative"
    s = notebook_settings({"RAE_NWM_DEMO": str(copy), "RAE_NWM_OUT": str(tmp_path / "nb")})
    assert s.eval_job.checkpoint == str(demo / "train_flow") and s.plan_job.prior == str(demo / "eval" / "prior.json")
