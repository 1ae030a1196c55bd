"""Test-wide setup: 8 fake CPU devices, float32 matmuls, shared tiny configs.

Tiny-config convention: every test builds its model from a config small enough to compile and run
in seconds on two CPU cores (widths 32-64, 1-2 layers, a few heads). Full-size parity or compile
checks, and tests that take over ~10 s on two cores, carry ``@pytest.mark.slow``; they run by
default and ``-m "not slow"`` skips them.
"""

import os

# Compiling dominates the tiny programs' cost. Backend optimisation level 0 and XLA:CPU's older loop
# emitters instead of its MLIR fusion emitters (``--xla_cpu_use_fusion_emitters=false``): faster to
# compile for somewhat slower steps (docs/results.md#compile-flags); rounding differences stay far
# below every parity tolerance. Subprocesses that run with one device take
# FAST_COMPILE alone.
FAST_COMPILE = "--xla_backend_optimization_level=0 --xla_cpu_use_fusion_emitters=false"
# TESTS_XLA_CPU_MAX_ISA=SSE4_2 (or AVX, AVX2, AVX512) caps the instructions XLA:CPU may use, here and in
# every subprocess: the same suite as on an older or smaller CPU (tests/test_isa.py runs the tests
# that compare two computations under such caps).
if os.environ.get("TESTS_XLA_CPU_MAX_ISA"):
    FAST_COMPILE += f" --xla_cpu_max_isa={os.environ['TESTS_XLA_CPU_MAX_ISA']}"
os.environ.setdefault("TESTS_ONE_DEVICE_XLA_FLAGS", FAST_COMPILE)
os.environ.setdefault("XLA_FLAGS", "--xla_force_host_platform_device_count=8 " + FAST_COMPILE)
# One persistent compilation cache for the run, shared by the xdist workers and the subprocesses.
os.environ.setdefault("JAX_COMPILATION_CACHE_DIR", os.path.join(os.path.dirname(os.path.dirname(__file__)), ".jax_cache"))
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0.5")
# float32 matmuls everywhere, set by environment so the subprocesses (the CLI, the installed wheel, the
# notebook kernel, the two-process test) lower the same programs as this process and share the cache.
os.environ.setdefault("JAX_DEFAULT_MATMUL_PRECISION", "highest")
os.environ.setdefault("TOKENIZERS_PARALLELISM", "false")
os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("TRANSFORMERS_OFFLINE", "1")

import jax  # noqa: E402

jax.config.update("jax_num_cpu_devices", 8)
jax.config.update("jax_default_matmul_precision", "highest")

import subprocess  # noqa: E402
import sys  # noqa: E402
import sysconfig  # noqa: E402
from pathlib import Path  # noqa: E402

import pytest  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]


def pytest_xdist_auto_num_workers(config):
    """``-n auto``: one worker per available core, at most 4 (each worker compiles its own programs
    and holds ~1-2 GiB); a 1-core runner gets 1."""
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
    return max(1, min(cores, 4))


@pytest.fixture(scope="session")
def installed(tmp_path_factory):
    """The built wheel installed (not editable) in a fresh virtual environment whose only other
    packages are this one's dependencies (the test venv's site-packages, by a .pth path line, so
    nothing is downloaded). Returns ``run(args, cwd) -> CompletedProcess`` for its ``rae-nwm``,
    run from ``cwd`` (an empty folder by default)."""
    import shutil

    base = tmp_path_factory.mktemp("install")
    # Build from a clean copy: setuptools' build/ staging in the checkout could carry stale modules.
    src = base / "src"
    shutil.copytree(ROOT, src, symlinks=True, ignore=shutil.ignore_patterns(
        ".venv", ".git", ".jax_cache", "build", "dist", "*.egg-info", "__pycache__", ".pytest_cache", ".hypothesis"))
    wheels = base / "wheels"
    subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "-q", "-w", str(wheels),
                    str(src)], check=True, capture_output=True, timeout=600)  # fmt: skip
    (wheel,) = wheels.glob("rae_nwm_jax-*.whl")
    venv = base / "venv"
    subprocess.run([sys.executable, "-m", "venv", "--without-pip", str(venv)], check=True, timeout=120)
    site = subprocess.run([str(venv / "bin" / "python"), "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
                          check=True, capture_output=True, text=True).stdout.strip()  # fmt: skip
    Path(site, "deps.pth").write_text(sysconfig.get_paths()["purelib"] + "\n")
    subprocess.run([sys.executable, "-m", "pip", "--python", str(venv / "bin" / "python"), "install", "--no-deps",
                    "--no-index", "-q", str(wheel)], check=True, capture_output=True, timeout=600)  # fmt: skip
    empty = base / "empty"
    empty.mkdir()
    # One real CPU device as a user has; the compile flags of this process (they only speed up compiling).
    env = {**{k: v for k, v in os.environ.items() if k != "PYTHONPATH"},
           "XLA_FLAGS": os.environ["TESTS_ONE_DEVICE_XLA_FLAGS"]}

    def run(args, cwd=empty, timeout=900):
        return subprocess.run([str(venv / "bin" / "rae-nwm"), *args], cwd=cwd, env=env, capture_output=True, text=True,
                              timeout=timeout)  # fmt: skip

    run.venv = venv
    return run
