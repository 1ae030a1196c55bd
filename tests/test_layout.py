"""The layering the README describes: encoders sit below convert/ (conversion maps names and
layouts onto the encoders' modules, never the reverse)."""

import subprocess
import sys


def test_encoders_do_not_import_convert():
    code = ("import sys, rae_nwm_jax.encoders, rae_nwm_jax.encoders.encoder, rae_nwm_jax.encoders.rae_decoder\n"
            "print(sorted(m for m in sys.modules if m.startswith('rae_nwm_jax.convert')))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr[-2000:]
    assert out.stdout.strip() == "[]"
