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
            "--samples", "16", "--traj-sampler", "line", "--stride", "2", "--max-problems", "3", "--seed", "-1"]
    job = options.from_args(PlanJob, build_parser(argv).parse_args(argv))
    assert (job.cem.num_samples, job.cem.sampler, job.cem.rollout_stride) == (16, "line", 2)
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
