"""grain pipeline: a small on-disk dataset read back, sampling rules, mixing, determinism, resume."""

import itertools
import math

import numpy as np
import pytest

from rae_nwm_jax.data import nwm_format as nf
from rae_nwm_jax.data import pipeline
from rae_nwm_jax.data.bad_input import DataError

CFG = pipeline.SamplingConfig(context=4, goals_per_obs=4, max_horizon=8, image_size=16)
LENGTHS = {"alpha": 20, "beta": 16}  # records per trajectory: T - H - C + 1 = 9 and 5


@pytest.fixture(scope="module")
def root(tmp_path_factory):
    root = tmp_path_factory.mktemp("nav")
    for seed, (name, length) in enumerate(LENGTHS.items()):
        nf.write_synthetic_dataset(root, name, 4, length, image_hw=(24, 32), seed=seed, num_test=1)
    return root


def _source(root, **kw):
    return pipeline.open_source(root, list(LENGTHS), "train", cfg=CFG,
                                spacings={"alpha": 0.3, "beta": 0.5}, **kw)


def _iter(source, batch=3, **kw):
    kw = {"seed": 7, "shard_index": 0, "shard_count": 1, **kw}
    return pipeline.make_iterator(source, batch, **kw)


def _expected_action(pos, yaw, t, g, spacing):
    """Independent of the library: the goal in the robot frame by explicit trig, / spacing / 64."""
    ex, ey = pos[g] - pos[t]
    c, s = math.cos(yaw[t]), math.sin(yaw[t])
    dyaw = math.atan2(math.sin(yaw[g] - yaw[t]), math.cos(yaw[g] - yaw[t]))
    return [(c * ex + s * ey) / spacing / 64, (-s * ex + c * ey) / spacing / 64, dyaw]


def test_samples_match_poses_and_frames_on_disk(root):
    source = _source(root)
    it = _iter(source, num_epochs=1)
    n = 0
    for batch in it:
        assert batch["context"].shape == (3, 4, 16, 16, 3) and batch["goals"].shape == (3, 4, 16, 16, 3)
        for b in range(3):
            d, ti, t = int(batch["dataset"][b]), int(batch["traj"][b]), int(batch["t"][b])
            traj = source.trajs[d][ti]
            T, k = len(traj), batch["offsets"][b]
            traj_index = int(traj.name.split("_")[1])
            assert CFG.context - 1 <= t <= T - CFG.max_horizon - 1
            assert (k != 0).all() and (t + k >= 0).all() and (t + k <= T - 1).all() and (abs(k) <= 8).all()
            # The frames are the ones on disk: context t-3..t, goals t+k (grey levels tell them apart).
            levels = batch["context"][b].mean(axis=(1, 2, 3))
            want = [nf.synthetic_level(traj_index, s) for s in range(t - 3, t + 1)]
            np.testing.assert_allclose((levels + 1) * 127.5, want, atol=1.5)
            glev = (batch["goals"][b].mean(axis=(1, 2, 3)) + 1) * 127.5
            np.testing.assert_allclose(glev, [nf.synthetic_level(traj_index, t + kk) for kk in k], atol=1.5)
            # Poses re-read from traj_data.pkl, not from the source object.
            pos, yaw = nf.read_traj_data(traj.path)
            spacing = [0.3, 0.5][d]
            want_a = [_expected_action(pos, yaw, t, t + kk, spacing) for kk in k]
            np.testing.assert_allclose(batch["actions"][b], want_a, atol=1e-5)
            np.testing.assert_allclose(batch["rel_t"][b], k / 128)
            n += 1
    # Balanced epoch: 3 train trajectories each; alpha has 27 records, beta 15 -> 15 + 15 = 30.
    assert n == 30


def test_balanced_epoch_takes_min_records_from_each():
    mixed = pipeline.MixedRecords([27, 15, 40], seed=0, shuffle=True, balanced=True, num_epochs=2)
    assert len(mixed) == 90
    for epoch in range(2):
        recs = [mixed[i] for i in range(epoch * 45, (epoch + 1) * 45)]
        for d in range(3):
            rows = [r for _, dd, r in recs if dd == d]
            assert len(rows) == 15 and len(set(rows)) == 15
    first = [mixed[i][1:] for i in range(45)]
    second = [mixed[i][1:] for i in range(45, 90)]
    assert first != second  # a fresh subset and order each epoch
    flat = pipeline.MixedRecords([3, 2], seed=0, shuffle=False, balanced=False, num_epochs=1)
    assert [flat[i][1:] for i in range(5)] == [(0, 0), (0, 1), (0, 2), (1, 0), (1, 1)]


def test_goal_offsets_uniform_without_zero():
    rng = np.random.default_rng(0)
    for t, T in [(3, 20), (10, 20), (0, 5), (19, 40)]:
        k = pipeline.goal_offsets(rng, t, T, 4000, 8)
        lo, hi = max(-8, -t), min(8, T - t - 1)
        values = sorted(set(k.tolist()))
        assert values == [v for v in range(lo, hi + 1) if v != 0]
        counts = np.bincount(k - lo)
        counts = counts[counts > 0]
        assert counts.min() > 0.7 * counts.mean()  # roughly uniform (4000 draws over <= 16 values)
    # The 4 goals of an observation are distinct when enough offsets exist (authors' datasets.py:
    # np.random.choice(allowed, size=goals_per_obs, replace=len(allowed) < goals_per_obs)).
    for seed in range(200):
        k = pipeline.goal_offsets(np.random.default_rng(seed), 3, 9, 4, 64)  # allowed: -3..5 without 0
        assert len(set(k.tolist())) == 4 and set(k.tolist()) <= {-3, -2, -1, 1, 2, 3, 4, 5}
    assert sorted(pipeline.goal_offsets(rng, 0, 3, 4, 64).tolist())[0] >= 1  # only 1, 2 allowed: repeats


def _take(it, n):
    return [next(it) for _ in range(n)]


def _same(a, b):
    return all(np.array_equal(x[key], y[key]) for x, y in zip(a, b, strict=True) for key in x)


@pytest.mark.parametrize("threads", [0, 2])
def test_resume_from_state_replays_the_same_batches(root, threads):
    source = _source(root)
    it = _iter(source, num_threads=threads, prefetch=4 if threads else 0)
    _take(it, 4)
    state = it.get_state()
    after = _take(it, 12)  # crosses an epoch boundary (10 batches per epoch)
    resumed = _iter(source, num_threads=threads, prefetch=4 if threads else 0)
    resumed.set_state(state)
    assert _same(_take(resumed, 12), after)
    assert _same(_take(_iter(source), 16)[4:], after)  # and equals an uninterrupted run


def test_seed_determinism_and_shards(root):
    source = _source(root)
    assert _same(_take(_iter(source), 5), _take(_iter(source), 5))
    assert not _same(_take(_iter(source), 5), _take(_iter(source, seed=8), 5))
    full = pipeline.make_dataset(source, seed=3, shard_index=0, shard_count=1)
    shards = [pipeline.make_dataset(source, seed=3, shard_index=i, shard_count=2) for i in range(2)]
    for i in range(10):  # host h holds global indices h, h+2, ... with identical samples
        s = shards[i % 2][i // 2]
        assert all(np.array_equal(s[key], full[i][key]) for key in s)


def test_corrupt_jpeg_at_read_time(root, tmp_path):
    import shutil

    local = tmp_path / "copy"
    shutil.copytree(root, local)
    (local / "beta" / "traj_0" / "5.jpg").write_bytes(b"broken")
    with pytest.raises(DataError, match="5.jpg"):
        for _ in _iter(_source(local), num_epochs=1):
            pass
    source = _source(local, policy="skip")
    n = sum(len(b["t"]) for b in _iter(source, batch=1, num_epochs=1))
    skipped = source.log.counts["corrupt_image"]
    assert skipped > 0 and n + skipped == 30 and "5.jpg" in source.log.report()


def test_split_naming_missing_trajectory(root, tmp_path):
    import shutil

    local = tmp_path / "copy"
    shutil.copytree(root, local)
    shutil.rmtree(local / "alpha" / "traj_2")
    with pytest.raises(DataError, match="traj_2"):
        _source(local)
    source = _source(local, policy="skip")
    assert source.log.counts == {"missing_trajectory": 1} and len(source.trajs[0]) == 2


def test_summary_counts_trajectories_used_and_skipped_and_samples_per_dataset(root, tmp_path):
    """alpha loses traj_2 from disk and gains a 9-frame trajectory (< 4 + 8): 2 used of 20 frames (9
    samples each), 1 missing_trajectory and 1 too_short; beta keeps its 3 of 16 frames (5 each)."""
    import shutil

    local = tmp_path / "copy"
    shutil.copytree(root, local)
    shutil.rmtree(local / "alpha" / "traj_2")
    nf.write_synthetic_dataset(tmp_path / "short", "alpha", 1, 9, image_hw=(24, 32), num_test=0)
    (tmp_path / "short" / "alpha" / "traj_0").rename(local / "alpha" / "short")
    split = local / nf.SPLITS_DIR / "alpha" / "train" / "traj_names.txt"
    split.write_text(split.read_text() + "short\n")
    lines = _source(local, policy="skip").summary("training").splitlines()
    assert lines[0].startswith("training data, 2 datasets (a trajectory of T >= 12 frames, context 4 + max horizon 8")
    assert lines[1] == ("  alpha: 2 trajectories used, 2 skipped (1 missing_trajectory, 1 too_short); "
                        "18 samples (observations); spacing 0.3 m")
    assert lines[2] == "  beta: 3 trajectories used, 0 skipped; 15 samples (observations); spacing 0.5 m"
    assert lines[3] == "  one epoch of the balanced mixture: 30 samples (the smallest dataset's 15 from each)"


def test_worker_processes_give_the_same_stream(root):
    source = _source(root)
    ref = _take(_iter(source), 4)
    with_workers = _iter(source, num_workers=1)
    assert _same(_take(with_workers, 4), ref)


def test_itertools_islice_usage(root):
    # Iterators are plain Python iterators (used by the training loop with islice).
    batches = list(itertools.islice(_iter(_source(root)), 2))
    assert len(batches) == 2 and batches[0]["actions"].dtype == np.float32
