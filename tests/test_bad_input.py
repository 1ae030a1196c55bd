"""Bad command-line input is refused before any work: zero-valued counts and output paths that
cannot be written (a file where a folder goes, a folder where a file goes, a missing parent), each
exit code 2 with a message naming the flag; nothing is computed first."""

import pytest

from rae_nwm_jax.cli import main

REQUIRED = {
    "plan": ["--checkpoint", "ck", "--cache", "c", "--data", "d", "--dataset", "recon", "--out", "o"],
    "eval": ["--checkpoint", "ck", "--cache", "c", "--data", "d", "--dataset", "recon", "--out", "o"],
    "cache-tokens": ["--data", "d", "--encoder", "e", "--out", "o"],
}


@pytest.mark.parametrize("command,flag", [("plan", "--batch"), ("plan", "--max-problems"), ("plan", "--samples"),
                                          ("eval", "--stride"), ("eval", "--batch"), ("cache-tokens", "--batch")])
def test_zero_counts_are_refused_up_front(command, flag, capsys):
    with pytest.raises(SystemExit) as info:
        main([command, *REQUIRED[command], flag, "0"])
    assert info.value.code == 2
    err = capsys.readouterr().err
    assert flag in err and "must be >= 1, got 0" in err


# (arguments with FILE / DIR / MISSING standing for an existing file, an existing folder and a
# folder that does not exist, what the message says)
OUTPUT_CASES = [
    (["train", "--config", "tiny_cpu", "--workdir", "FILE"], "is not a folder"),
    (["cache-tokens", *REQUIRED["cache-tokens"], "--out", "FILE"], "is not a folder"),
    (["convert", "raenwm", "src.pth.tar", "FILE"], "is not a folder"),
    (["plan", *REQUIRED["plan"], "--out", "FILE"], "is not a folder"),
    (["eval", *REQUIRED["eval"], "--out", "FILE"], "is not a folder"),
    (["export", "raenwm", "src", "DIR"], "is a folder"),
    (["export", "raenwm", "src", "MISSING/x.pt"], "does not exist"),
    (["encode", "enc", "img.png", "--out", "DIR"], "is a folder"),
]


@pytest.mark.parametrize("args,needle", OUTPUT_CASES, ids=lambda c: " ".join(c) if isinstance(c, list) else "")
def test_unwritable_outputs_are_refused_before_any_work(args, needle, tmp_path, capsys):
    (tmp_path / "FILE").write_text("not a folder")
    (tmp_path / "DIR").mkdir()
    subst = {"FILE": str(tmp_path / "FILE"), "DIR": str(tmp_path / "DIR"), "MISSING/x.pt": str(tmp_path / "MISSING/x.pt")}
    with pytest.raises(SystemExit) as info:
        main([subst.get(a, a) for a in args])
    assert info.value.code == 2
    assert needle in capsys.readouterr().err
