"""Flags declared on job dataclasses (``rae_nwm_jax.options``): renamed flags and fields keep their
old spelling for one release, with a notice naming the new one; ``--help`` shows the defaults."""

import argparse
import dataclasses
import json
import warnings

import pytest

from rae_nwm_jax import options
from rae_nwm_jax.errors import InputError
from rae_nwm_jax.options import job_from_dict, option, renamed_fields


@renamed_fields(kind="shape")
@dataclasses.dataclass(frozen=True)
class Inner:
    size: int = 3
    shape: str = "curve"


@renamed_fields(steps="sampler_steps")
@dataclasses.dataclass(frozen=True)
class Job:
    out: str = option(help="output")
    sampler_steps: int | None = option(None, "steps per prediction", type=int, aliases=("--steps",))
    quiet: bool = option(False, "say less", aliases=("--silent",))
    horizons: tuple[int, ...] = option((4, 8), "horizons", aliases=("--hs",))
    inner: Inner = option(Inner(), flags={"size": ("--size", "how big"), "shape": ("--shape", "which shape")},
                          shape={"choices": ("curve", "line"), "aliases": ("--kind",)})


def _parse(argv):
    parser = argparse.ArgumentParser(prog="rae-nwm job")
    options.add_arguments(parser, Job)
    return options.from_args(Job, parser.parse_args(argv)), parser


def test_an_old_flag_spelling_does_what_the_new_one_does_and_names_it(capsys):
    new, _ = _parse(["--out", "o", "--sampler-steps", "4", "--quiet", "--horizons", "1", "2", "--shape", "line"])
    assert capsys.readouterr().err == ""
    old, _ = _parse(["--out", "o", "--steps", "4", "--silent", "--hs", "1", "2", "--kind", "line"])
    assert old == new == Job("o", 4, True, (1, 2), Inner(3, "line"))
    lines = capsys.readouterr().err.splitlines()
    assert len(lines) == 4  # one line per old spelling used
    assert lines[0] == ("rae-nwm job: DeprecationWarning: --steps is renamed --sampler-steps; the old spelling goes "
                        "in the next release")
    assert [ln.split()[3:6] for ln in lines[1:]] == [["--silent", "is", "renamed"], ["--hs", "is", "renamed"],
                                                    ["--kind", "is", "renamed"]]
    assert "--quiet;" in lines[1] and "--horizons;" in lines[2] and "--shape;" in lines[3]
    default, _ = _parse(["--out", "o"])
    assert default == Job("o")  # an unused alias leaves the new flag's default alone


def test_an_old_spelling_keeps_the_new_flags_checks(capsys):
    with pytest.raises(SystemExit):
        _parse(["--out", "o", "--kind", "spiral"])  # the new flag's choices
    assert "invalid choice: 'spiral'" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        _parse(["--out", "o", "--steps", "four"])  # and its type
    assert "invalid int value" in capsys.readouterr().err


def test_help_shows_defaults_and_old_spellings():
    _, parser = _parse(["--out", "o"])
    text = " ".join(parser.format_help().split())
    assert "how big (default: 3)" in text and "which shape (default: curve)" in text
    assert "horizons (default: (4, 8))" in text
    assert "[old spelling, deprecated: --steps]" in text
    assert "output (default" not in text and "say less (default" not in text  # required and switches: none
    assert "--silent" not in parser.format_usage()  # old spellings are not advertised


def test_a_renamed_field_reads_from_python_and_from_a_saved_job():
    with pytest.warns(DeprecationWarning, match="Job.steps is renamed sampler_steps"):
        job = Job(out="o", steps=2)
    assert job == Job(out="o", sampler_steps=2) and dataclasses.asdict(job)["sampler_steps"] == 2
    with pytest.warns(DeprecationWarning, match="Job.steps is renamed sampler_steps"):
        assert job.steps == 2
    with pytest.raises(TypeError, match="pass only sampler_steps"):
        Job(out="o", steps=2, sampler_steps=3)
    saved = json.loads(json.dumps({"out": "o", "steps": 2, "inner": {"size": 5, "kind": "line"}}))  # an old jobs.json
    with pytest.warns(DeprecationWarning) as record:
        assert job_from_dict(Job, saved) == Job("o", 2, inner=Inner(5, "line"))
    assert {str(w.message).split()[0] for w in record} == {"Job.steps", "Inner.kind"}
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # the current names warn about nothing
        assert job_from_dict(Job, dataclasses.asdict(job)) == job
    with pytest.raises(InputError, match="no fields"):
        job_from_dict(Job, {"out": "o", "stepz": 2})


def test_renamed_fields_refuses_names_that_are_not_a_rename():
    with pytest.raises(TypeError, match="old=missing"):
        renamed_fields(old="missing")(Inner)
    with pytest.raises(TypeError, match="size=shape"):
        renamed_fields(size="shape")(Inner)  # "size" is still a field
