"""The command line is generated from the job dataclasses: every command builds, its defaults are
the dataclass's own, flags land in the job's (nested) fields, and --help imports no runner."""

import argparse
import dataclasses
import sys

import pytest

from rae_nwm_jax import options
from rae_nwm_jax.cli import COMMANDS, _job_class, build_parser


def _leaf(parser, name):
    for word in name.split():
        sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
        parser = sub.choices[word]
    return parser


@pytest.mark.parametrize("name", list(COMMANDS))
def test_every_command_parses_to_its_job_with_the_dataclass_defaults(name):
    argv = name.split()
    for a in _leaf(build_parser(argv), name)._actions:  # a placeholder for each required flag/positional
        if a.required or (not a.option_strings and a.dest != "help"):
            argv += [*a.option_strings[:1], "placeholder"]
    job_cls = _job_class(name)
    job = options.from_args(job_cls, build_parser(argv).parse_args(argv))
    assert isinstance(job, job_cls)
    for f in dataclasses.fields(job_cls):
        default = f.default if f.default is not dataclasses.MISSING else (
            f.default_factory() if f.default_factory is not dataclasses.MISSING else None)
        if default is not None:
            assert getattr(job, f.name) == default, (name, f.name)


def test_flags_reach_nested_configs():
    from rae_nwm_jax.planning.cem import CEMConfig
    from rae_nwm_jax.runners.evaluate import PlanJob

    argv = ["plan", "--checkpoint", "c", "--cache", "k", "--data", "d", "--dataset", "recon", "--out", "o",
            "--samples", "16", "--trajectory", "line", "--stride", "2", "--max-problems", "3", "--seed", "-1"]
    job = options.from_args(PlanJob, build_parser(argv).parse_args(argv))
    assert (job.cem.num_samples, job.cem.trajectory, job.cem.rollout_stride) == (16, "line", 2)
    assert job.cem.num_elites == CEMConfig().num_elites and job.max_problems == 3 and job.seed == -1
    from rae_nwm_jax.runners.navigate import NavigateJob

    argv = ["navigate", "--checkpoint", "c", "--encoder", "e", "--out", "o", "--horizon", "8", "--stride", "4"]
    nav = options.from_args(NavigateJob, build_parser(argv).parse_args(argv))
    assert (nav.cem.horizon, nav.cem.rollout_stride) == (8, 4)  # the demo's navigation CEM, from the CLI
    assert nav.draw_seed is None  # the draws follow the layout seed unless given
    nav = options.from_args(NavigateJob, build_parser(argv + ["--draw-seed", "2"]).parse_args(argv + ["--draw-seed", "2"]))
    assert nav.draw_seed == 2


def test_help_imports_no_runner_and_no_jax():
    import subprocess

    code = ("import sys\nfrom rae_nwm_jax.cli import main\ntry:\n    main(['--help'])\nexcept SystemExit:\n    pass\n"
            "print('LOADED', sorted(m for m in sys.modules if m.startswith('rae_nwm_jax.runners') or m == 'jax'))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert "plan" in out.stdout and "LOADED []" in out.stdout, out.stdout[-500:] + out.stderr[-500:]


def test_no_transformers_advice_without_torch():
    """In a venv without torch (the user's: torch is a test extra), a command that reaches transformers
    (here ``import transformers`` after ``params``, as reading an encoder's config does) prints no
    "[transformers] PyTorch was not found" advice; the same import without the CLI prints it."""
    import os
    import subprocess

    block = "import sys\nsys.modules['torch'] = None  # find_spec('torch') is None, import torch fails\n"
    with_cli = block + ("from rae_nwm_jax.cli import main\nrc = main(['params', '--config', 'tiny_cpu'])\n"
                        "import transformers\nsys.exit(rc)\n")
    env = {k: v for k, v in os.environ.items() if k != "TRANSFORMERS_NO_ADVISORY_WARNINGS"}
    runs = [subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, env=env)
            for code in (with_cli, block + "import transformers\n")]
    assert runs[0].returncode == 0 and "world model tiny_cpu" in runs[0].stdout, runs[0].stderr[-2000:]
    assert "[transformers]" not in runs[0].stdout + runs[0].stderr
    assert "[transformers] PyTorch was not found" in runs[1].stdout + runs[1].stderr  # the blocking works


def test_train_and_params_user_errors_exit_2_without_a_traceback(tmp_path, capsys):
    # Moved from test_install.py (the same CLI in-process): a --set typo and an unknown preset.
    from rae_nwm_jax.cli import main

    assert main(["train", "--config", "tiny_cpu", "--workdir", str(tmp_path / "w"), "--set", "train.lrr=1"]) == 2
    err = capsys.readouterr().err
    assert "no key 'lrr' under train" in err and "Traceback" not in err
    assert main(["params", "--config", "no_such_preset"]) == 2
    err = capsys.readouterr().err
    assert "rae_nwm_b" in err and "Traceback" not in err
    assert not (tmp_path / "w").exists()  # nothing was created for the refused run
    # small_cpu takes in_dim / grid from the token cache: params names the --set that builds it without one
    assert main(["params", "--config", "small_cpu"]) == 2
    err = capsys.readouterr().err
    assert "--set model.in_dim=" in err and "Traceback" not in err
    assert main(["params", "--config", "small_cpu", "--set", "model.in_dim=768", "--set", "model.grid=16"]) == 0
    assert "world model small_cpu" in capsys.readouterr().out


def test_plan_lpips_score_needs_its_decoder_and_weights(tmp_path, capsys):
    from rae_nwm_jax.cli import main

    base = ["plan", "--checkpoint", str(tmp_path / "c"), "--cache", "k", "--data", "d", "--dataset", "recon",
            "--out", str(tmp_path / "o")]
    assert main([*base, "--score", "lpips", "--decoder", "dec"]) == 2  # no --pixel-weights
    assert "--score lpips needs --decoder" in capsys.readouterr().err
    assert main([*base, "--decoder", "dec"]) == 2  # the DINO score decodes nothing
    assert "only used by --score lpips" in capsys.readouterr().err
    argv = [*base, "--score", "lpips", "--decoder", "dec", "--pixel-weights", "w"]
    from rae_nwm_jax.runners.evaluate import PlanJob

    job = options.from_args(PlanJob, build_parser(argv).parse_args(argv))
    assert (job.score, job.decoder, job.pixel_weights) == ("lpips", "dec", "w")


@pytest.mark.parametrize("override,named", [
    ("train.b1=1.5", "train.b1=1.5: must be in [0, 1)"),
    ("train.b2=1.0", "train.b2=1.0: must be in [0, 1)"),
    ("train.eps=-1e999", "train.eps=-inf: must be a finite number > 0"),
    ("train.end_lr=-1", "train.end_lr=-1.0: must be a finite number >= 0"),
    ("train.weight_decay=-3", "train.weight_decay=-3.0: must be a finite number >= 0"),
    ("train.lr=1e999", "train.lr=inf: must be a finite number > 0"),
    ("train.grad_clip=nan", "train.grad_clip=nan"),
    ("train.time_shift=abc", "train.time_shift takes a number"),
    ("train.decay_steps=abc", "train.decay_steps takes an integer"),
    ("train.time_shift=-2", "train.time_shift=-2.0: must be a finite number > 0"),
    ("data.spacings={'recon': float('nan')}", "data.spacings"),
    ("model.mlp_ratio=-1.0", "WorldModelConfig.mlp_ratio=-1.0 must be a finite number > 0"),
    ("model.depth=0", "WorldModelConfig.depth=0 must be an integer >= 1"),
])
def test_out_of_range_or_mistyped_training_settings_exit_2_before_anything_runs(override, named, tmp_path, capsys):
    """Every optimizer and model setting is range-checked before the model is built: an Adam b1 of 1.5,
    an infinite lr or eps, a negative decay or mlp_ratio, or a word for a number where the preset has
    None, exit 2 naming the key, never a traceback or a run that trains on."""
    from rae_nwm_jax.cli import main

    assert main(["train", "--config", "tiny_cpu", "--workdir", str(tmp_path / "w"), "--set", override]) == 2
    err = capsys.readouterr().err
    assert named in err and "Traceback" not in err, err
    assert not (tmp_path / "w" / "metrics.jsonl").exists()


def test_none_default_settings_take_their_own_type():
    """Keys the presets leave at None take the type they mean: a number for train.time_shift, an
    integer for train.decay_steps, a path for data.token_cache, a dict for data.spacings."""
    from rae_nwm_jax.configs import apply_overrides, load_config

    c = apply_overrides(load_config("rae_nwm_b"), ["train.time_shift=2", "train.decay_steps=1e3", "data.token_cache=cache",
                                                   "data.spacings={'mybot': 0.31}", "train.epochs=None"])
    assert c["train"]["time_shift"] == 2.0 and isinstance(c["train"]["time_shift"], float)
    assert c["train"]["decay_steps"] == 1000 and isinstance(c["train"]["decay_steps"], int)
    assert c["data"]["token_cache"] == "cache" and c["data"]["spacings"] == {"mybot": 0.31}
    assert c["train"]["epochs"] is None
    demo = apply_overrides(load_config("demo"), ["data.spacings={'mybot': 0.31}"])  # a dict, not a section
    assert demo["data"]["spacings"] == {"mybot": 0.31}


@pytest.mark.parametrize("flag,value", [("--sampler-shift", "inf"), ("--sampler-shift", "nan"), ("--spacing", "nan"),
                                        ("--spacing", "-0.25"), ("--spacing", "0"), ("--spacing", "inf")])
@pytest.mark.parametrize("command", ["plan", "eval"])
def test_a_non_finite_or_non_positive_shift_or_spacing_is_a_usage_error(command, flag, value, capsys):
    """A spacing of -0.25 flips the robot's dx, dy; nan gives NaN actions and a NaN ATE with exit 0;
    an infinite time-grid shift breaks the sampler: all refused by the flag itself (exit 2)."""
    from rae_nwm_jax.cli import main

    base = {"plan": ["plan", "--checkpoint", "c", "--cache", "k", "--data", "d", "--dataset", "recon", "--out", "o"],
            "eval": ["eval", "--checkpoint", "c", "--data", "d", "--dataset", "recon", "--cache", "k", "--out", "o"]}
    with pytest.raises(SystemExit) as e:
        main([*base[command], flag, value])
    assert e.value.code == 2 and flag in capsys.readouterr().err


PLAN = ["--checkpoint", "c", "--cache", "k", "--data", "d", "--dataset", "recon", "--out", "o"]


@pytest.mark.parametrize("command,base,old,new,value,read", [
    ("eval", ["--checkpoint", "c", "--data", "d", "--dataset", "recon", "--out", "o"], "--steps", "--sampler-steps",
     "7", lambda job: job.sampler_steps),
    ("navigate", ["--checkpoint", "c", "--encoder", "e", "--out", "o"], "--steps", "--sampler-steps", "7",
     lambda job: job.sampler_steps),
    ("distill", ["--teacher", "t", "--workdir", "w"], "--steps", "--student-steps", "7", lambda job: job.student_steps),
    ("distill", ["--teacher", "t", "--workdir", "w"], "--num-steps", "--train-steps", "7", lambda job: job.train_steps),
    ("plan", PLAN, "--traj-sampler", "--trajectory", "line", lambda job: job.cem.trajectory),
    ("serve", ["--checkpoint", "c", "--encoder", "e"], "--traj-sampler", "--trajectory", "line",
     lambda job: job.cem.trajectory),
])
def test_renamed_flags_keep_their_old_spelling_with_a_notice(command, base, old, new, value, read, capsys):
    """The sampler's steps are --sampler-steps in every command, distill's two step counts are
    --student-steps and --train-steps, CEM's trajectory parametrisation is --trajectory; the old
    spellings set the same field and name the new flag."""
    parse = lambda argv: options.from_args(_job_class(command), build_parser(argv).parse_args(argv))  # noqa: E731
    job = parse([command, *base, old, value])
    assert job == parse([command, *base, new, value]) and str(read(job)) == value
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and f"{old} is renamed {new}" in err
