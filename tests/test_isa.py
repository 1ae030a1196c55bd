"""The tests that compare two computations (``-m cross_program``: batch sizes, meshes, sharded
against unsharded, the exported program against the live one) hold on an older or smaller CPU too: rerun here with
XLA:CPU capped at SSE4.2 (``--xla_cpu_max_isa``), which changes the vector widths, the fusion and
so the float rounding of every program. A test that compares floats of two programs exactly would
pass on one CPU and fail on another; under the cap it fails here.

Only SSE4.2 runs in the suite (the strongest cap: it also excludes AVX and AVX2). Any cap by hand:
``TESTS_XLA_CPU_MAX_ISA=AVX2 .venv/bin/python -m pytest -m cross_program``.
"""

import os
import platform
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.slow
@pytest.mark.skipif(platform.machine().lower() not in ("x86_64", "amd64"),
                    reason="XLA's --xla_cpu_max_isa caps x86 instruction sets (SSE4_2, AVX, AVX2, AVX512)")
def test_cross_program_tests_pass_with_xla_cpu_capped_at_sse4_2(tmp_path):
    env = {k: v for k, v in os.environ.items() if k not in ("XLA_FLAGS", "TESTS_ONE_DEVICE_XLA_FLAGS")}
    env |= {"TESTS_XLA_CPU_MAX_ISA": "SSE4_2", "JAX_COMPILATION_CACHE_DIR": os.environ["JAX_COMPILATION_CACHE_DIR"]}
    # Only the files that hold marked tests are collected (collecting the whole suite takes ~10 s).
    files = sorted(str(p) for p in (ROOT / "tests").glob("test_*.py")
                   if p.name != "test_isa.py" and "cross_program" in p.read_text())
    res = subprocess.run([sys.executable, "-m", "pytest", "-q", "-n", "0", "-m", "cross_program", "-p", "no:cacheprovider",
                          "--basetemp", str(tmp_path / "t"), *files],
                         cwd=ROOT, env=env, capture_output=True, text=True, timeout=1200)  # fmt: skip
    assert res.returncode == 0, res.stdout[-6000:] + res.stderr[-2000:]
    assert " passed" in res.stdout and " failed" not in res.stdout
