"""Small helpers shared by several test files (imported as ``helpers``; pytest puts tests/ on the path)."""

import contextlib
import shutil

import jax
import numpy as np
import pytest

from rae_nwm_jax.model.family import abstract_variables


def random_variables(wm_cfg, seed=0, scale=0.02):
    """Random N(0, scale^2) variables of the world model's shapes (either family): no init trace, so fast on 2 CPU cores."""
    rng = np.random.default_rng(seed)
    return jax.tree.map(lambda s: scale * rng.normal(size=s.shape).astype(np.float32), abstract_variables(wm_cfg))


def tiny_encode(images):
    """A stand-in encoder: mean colour of each 2x2 cell -> fixed random projection, ``[B, 4, 32]``."""
    x = np.asarray(images, np.float32)
    b, h, w, _ = x.shape
    cells = x.reshape(b, 2, h // 2, 2, w // 2, 3).mean(axis=(2, 4)).reshape(b, 4, 3)
    proj = np.random.default_rng(0).normal(size=(3, 32)).astype(np.float32)
    return np.tanh(cells @ proj + 0.1)


def miniworld_env_or_skip(width, height):
    """A rendering MiniWorld OneRoom env, or a pytest skip naming why it cannot render here."""
    from rae_nwm_jax.data import miniworld as mw

    try:
        env = mw.make_env("OneRoom", width, height, seed=0)
        env.render_obs()
    except Exception as e:  # no EGL / GL driver on this machine
        pytest.skip(f"MiniWorld cannot render here: {type(e).__name__}: {e}")
    return env


@contextlib.contextmanager
def count_compilations():
    """Counts XLA backend compilations (any function) while the block runs."""
    events = []

    def listener(name, _secs, **_):
        if name == "/jax/core/compile/backend_compile_duration":
            events.append(name)

    jax.monitoring.register_event_duration_secs_listener(listener)
    try:
        yield events
    finally:
        jax.monitoring.unregister_event_duration_listener(listener)


@contextlib.contextmanager
def mounted_tmpfs(path, size: str = "1m", readonly: bool = False):
    """A tmpfs of ``size`` mounted at ``path`` (created) while the block runs: a real read-only or
    full disk for the output and disk-full tests. Needs root (CI and this project's machines run as
    root); elsewhere the test is skipped with the reason."""
    import os
    import subprocess

    os.makedirs(path, exist_ok=True)
    opts = f"size={size}" + (",ro" if readonly else "")
    res = subprocess.run(["mount", "-t", "tmpfs", "-o", opts, "tmpfs", str(path)], capture_output=True, text=True)
    if res.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here (needs root): {res.stderr.strip()}")
    try:
        yield path
    finally:
        subprocess.run(["umount", "-l", str(path)], check=False)


COMMIT = "0123456789abcdef0123456789abcdef01234567"  # the commit every cached test repo is at


def cache_hub_repo(cache, repo, entries, commit=COMMIT):
    """A repo in the cache layout huggingface_hub reads: ``models--org--name/{refs/main, snapshots/<commit>/}``;
    ``entries``: name in the repo ("" for its root) -> a local file or folder copied there."""
    base = cache / f"models--{repo.replace('/', '--')}"
    (base / "refs").mkdir(parents=True, exist_ok=True)
    (base / "refs" / "main").write_text(commit)
    snap = base / "snapshots" / commit
    for name, src in entries.items():
        if src.is_dir():
            shutil.copytree(src, snap / name, dirs_exist_ok=True)
        else:
            (snap / name).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(src, snap / name)
    return snap
