"""`rae-nwm prepare recon|rosbag` and `rae-nwm split` on raw inputs built here: RECON-layout HDF5
files and ROS1 / ROS2 (MCAP) bags written with `rosbags`, each with a corrupt image, a gap and (bags)
a stop; then a prepared dataset through cache-tokens, train, eval and plan with no glue."""

import io
import json
import shutil

import numpy as np
import pytest
from PIL import Image

from rae_nwm_jax import cli
from rae_nwm_jax.data import nwm_format as nf
from rae_nwm_jax.prepare.split import split_names
from fixtures_data import IMAGE_TIMES, ODOM_TIMES, read_stripes, true_pose, write_bag, write_recon

h5py = pytest.importorskip("h5py")
pytest.importorskip("rosbags")

# ------------------------------------------------------------------ the drive inside both bags
# fixtures_data's drive (1 m/s on a circle, standing still from 5 s to 7 s, an odometry gap between
# 11 s and 12 s, image 92 corrupt). NoMaD's 4 Hz rule (a sample at each message >= 0.25 s after the
# last sample point) then samples at the odometry times 0.25, 0.5, ...; after the gap the phase moves:
# 11.31 (odometry 0.31 s old: within --max-gap, but the same pose as at 11.0, a zero step, so a stop),
# 11.61 and 11.91 (0.61 / 0.91 s old: dropped, one gap), 12.20, 12.45, ...
QUARTERS = lambda a, b: [round(a + 0.25 * i, 2) for i in range(int(round((b - a) / 0.25)) + 1)]  # noqa: E731
# Sample times (s) of each trajectory by the rule above: piece 0 ends at the stop (the 7 samples
# 5.25 .. 6.75 stand still); piece 1 resumes at 7.0 and ends before the corrupt image's sample
# (9.25); piece 2 (9.5 .. 11.0, 7 frames) is below --min-length 9; piece 3 starts after the gap.
PIECES = {0: QUARTERS(0.25, 5.0), 1: QUARTERS(7.0, 9.0), 3: QUARTERS(12.2, 15.95)}
STOPPED = 7 + 1  # standing still, and 11.31


@pytest.fixture(scope="module")
def bags(tmp_path_factory):
    root = tmp_path_factory.mktemp("bags")
    (root / "drive1").mkdir()
    (root / "ros2" / "drive2").mkdir(parents=True)
    write_bag(root / "drive1" / "run.bag", ros2=False)
    write_bag(root / "ros2" / "drive2" / "run2", ros2=True)
    return root


@pytest.fixture(scope="module")
def prepared(bags, tmp_path_factory):
    """Both bags prepared once: ``(data_root, {"ros1": (result text), "ros2": ...})``."""
    data = tmp_path_factory.mktemp("data")
    assert cli.main(["prepare", "rosbag", str(bags / "drive1" / "run.bag"), str(data / "scand"), "--dataset", "scand",
                     "--min-length", "9"]) == 0
    # The ROS2 bag: found by searching its parent folder; topics found by type; a yaw offset.
    assert cli.main(["prepare", "rosbag", str(bags / "ros2"), str(data / "mybot"), "--dataset", "custom",
                     "--ang-offset", "0.5", "--min-length", "9"]) == 0
    return data


def _check_trajectories(folder, base, ang_offset, size, channel):
    names = sorted(p.name for p in folder.iterdir() if (p / nf.TRAJ_DATA).is_file())
    assert names == [f"{base}_{k}" for k in PIECES]  # NoMaD's names; the short piece 2 keeps its number
    for k, times in PIECES.items():
        traj = nf.load_trajectory(folder.parent, folder.name, f"{base}_{k}")
        assert len(traj) == len(times)
        for i, t in enumerate(times):
            t_ns = round(t * 1e9)
            odom = max(o for o in ODOM_TIMES if o <= t_ns)  # the latest odometry and image at the sample
            image = max(j for j, s in enumerate(IMAGE_TIMES) if s <= t_ns)
            pos, yaw = true_pose(odom / 1e9)
            np.testing.assert_allclose(traj.positions[i], pos, atol=1e-9)
            assert traj.yaws[i] == pytest.approx(yaw + ang_offset, abs=1e-9)
            with Image.open(traj.frame_path(i)) as im:
                assert im.size == size
            assert read_stripes(traj.frame_path(i), channel) == image, (k, i, t)


def test_ros1_bag_frames_poses_splits_and_summary(prepared):
    folder = prepared / "scand"
    _check_trajectories(folder, "drive1_run", 0.0, (160, 120), 0)  # SCAND: 4:3 crop, 160x120
    summary = json.loads((folder / "prepare_summary.json").read_text())
    assert summary["defects"] == {"corrupt_image": 1, "odometry_gap": 1}
    assert "/image_raw/compressed at t=9.210 s" in summary["defect_examples"]["corrupt_image"][0]
    assert "/odom" in summary["defect_examples"]["odometry_gap"][0]
    assert summary["written"] == 3 and summary["frames_written"] == sum(map(len, PIECES.values()))
    assert summary["dropped_too_short"] == 1 and summary["frames_stopped_or_reversing"] == STOPPED
    assert summary["mean_step_m"] == pytest.approx(0.25, rel=0.02)
    # The drive's 0.25 m per frame is 31 % below SCAND's registered 0.36 m: warned, with the measured value.
    assert summary["registered_spacing_m"] == 0.36
    assert "31% below scand's registered metric_waypoint_spacing 0.36 m" in summary["spacing_warning"]
    assert "--set \"data.spacings={'scand': 0.25" in summary["spacing_warning"]


def test_ros2_mcap_bag_raw_bgr_images_auto_topics_and_yaw_offset(prepared):
    # Red stripes in bgr8 bytes come out red in RGB; kept at 32x24 (custom: images as decoded).
    _check_trajectories(prepared / "mybot", "drive2_run2", 0.5, (32, 24), 0)
    summary = json.loads((prepared / "mybot" / "prepare_summary.json").read_text())
    assert summary["defects"] == {"corrupt_image": 1, "odometry_gap": 1}
    assert summary["registered_spacing_m"] is None and summary["spacing_warning"] is None  # a dataset of one's own
    assert "/front/image_raw at t=9.210 s" in summary["defect_examples"]["corrupt_image"][0]


def test_resume_skips_finished_work_and_rewrites_nothing(prepared, bags, tmp_path, capsys):
    out = tmp_path / "scand"
    shutil.copytree(prepared / "scand", out)
    stamps = {p: p.stat().st_mtime_ns for p in out.rglob("*.jpg")}
    argv = ["prepare", "rosbag", str(bags / "drive1" / "run.bag"), str(out), "--dataset", "scand", "--min-length", "9"]
    capsys.readouterr()
    assert cli.main(argv) == 0  # the finished bag is not read again
    assert "wrote 0 trajectories (0 frames); 3 already present" in capsys.readouterr().out
    shutil.rmtree(out / "drive1_run_1")  # a trajectory lost: the bag is read again, only it is written
    (out / ".prepare" / "tmp" / "drive1_run_1").mkdir(parents=True)  # and an interrupted one's leftovers
    assert cli.main(argv) == 0
    summary = json.loads((out / "prepare_summary.json").read_text())
    assert summary["trajectories"] == ["drive1_run_1"] and summary["already_present"] == 2
    assert {p: p.stat().st_mtime_ns for p in out.rglob("*.jpg") if "drive1_run_1" not in str(p)} == \
        {p: s for p, s in stamps.items() if "drive1_run_1" not in str(p)}
    assert len(list((out / "drive1_run_1").glob("*.jpg"))) == len(PIECES[1])
    assert not (out / ".prepare" / "tmp").exists()
    capsys.readouterr()
    assert cli.main([*argv[:-1], "5"]) == 2  # another --min-length would cut other trajectories: refused
    err = capsys.readouterr().err
    # Only the key that differs, with both values; not the two whole settings.
    assert "prepared with other settings (min_length was 9, now 5; recorded in" in err
    assert "image_topics" not in err and "max_gap" not in err


def test_bad_raw_input_errors_name_the_file_and_the_message(bags, tmp_path, capsys):
    bag = str(bags / "drive1" / "run.bag")
    assert cli.main(["prepare", "rosbag", bag, str(tmp_path / "a"), "--dataset", "scand", "--on-bad-input",
                     "error"]) == 2
    err = capsys.readouterr().err
    assert f"{bag}: /image_raw/compressed at t=9.210 s: cannot decode the image" in err and "Traceback" not in err
    assert not any((tmp_path / "a").glob("drive1_run_1"))  # the piece open at the error was not finished
    # Topics the bag lacks: the bag is skipped and counted, naming what it has.
    assert cli.main(["prepare", "rosbag", bag, str(tmp_path / "b"), "--dataset", "sacson"]) == 0
    summary = json.loads((tmp_path / "b" / "prepare_summary.json").read_text())
    assert summary["defects"] == {"missing_images": 1} and summary["sources"] == {"skipped": 1}
    assert "/image_raw/compressed (sensor_msgs/msg/CompressedImage)" in summary["defect_examples"]["missing_images"][0]
    assert cli.main(["prepare", "rosbag", bag, str(tmp_path / "c"), "--dataset", "scnd"]) == 2
    assert "'scnd' is not known" in capsys.readouterr().err


def test_image_styles_scand_crop_and_tartan_area_resize():
    from rae_nwm_jax.prepare import images

    wide = np.zeros((36, 64, 3), np.uint8)  # 16:9: SCAND's 4:3 center crop drops 8 columns each side
    wide[:, :8] = wide[:, -8:] = (255, 0, 0)
    wide[:, 8:-8] = (0, 0, 255)
    out = np.asarray(Image.open(io.BytesIO(images.processed_jpeg(Image.fromarray(wide), "scand"))), np.float32)
    assert out.shape == (120, 160, 3) and out[..., 0].max() < 40 and out[..., 2].min() > 200
    rng = np.random.default_rng(0)
    big = rng.integers(0, 256, (240, 320, 3)).astype(np.uint8)  # an integer factor: 2x2 block means
    blocks = big.reshape(120, 2, 160, 2, 3).astype(np.float64).mean(axis=(1, 3))
    np.testing.assert_array_equal(np.asarray(images.area_resize(Image.fromarray(big), (160, 120))),
                                  np.rint(blocks).astype(np.uint8))
    w = images.area_weights(544, 120)  # TartanDrive's 1024x544 -> 160x120: every input row counts equally
    np.testing.assert_allclose(w.sum(axis=1), 1.0)
    np.testing.assert_allclose(w.sum(axis=0), 120 / 544)


# ---------------------------------------------------------------------------------- RECON


def test_recon_files_as_process_recon_with_cuts_and_skips(tmp_path):
    raw = tmp_path / "raw" / "recon_release"
    raw.mkdir(parents=True)
    pos, yaw, frames = write_recon(raw / "jackal_a_0_r00.hdf5", 12, 0)
    pos_b, yaw_b, _ = write_recon(raw / "jackal_b_1_r01.hdf5", 14, 20, corrupt=(5,), nan=(9,))
    (raw / "broken.hdf5").write_bytes(b"not an hdf5 file")
    with h5py.File(raw / "noimages.hdf5", "w") as f:
        f["jackal/position"], f["jackal/yaw"] = np.zeros((3, 3)), np.zeros(3)
    out = tmp_path / "data" / "recon"
    assert cli.main(["prepare", "recon", str(tmp_path / "raw"), str(out), "--min-length", "4"]) == 0
    whole = nf.load_trajectory(out.parent, "recon", "jackal_a_0_r00")  # one file, one trajectory, as recorded
    np.testing.assert_array_equal(whole.positions, pos[:, :2])
    np.testing.assert_array_equal(whole.yaws, yaw)
    assert [whole.frame_path(i).read_bytes() for i in range(12)] == frames  # the JPEGs unchanged
    # Cut at the corrupt frame 5 and the NaN pose 9: pieces 0-4, 6-8 (3 < --min-length 4: dropped), 10-13.
    assert sorted(nf.list_trajectories(out.parent, "recon")) == ["jackal_a_0_r00", "jackal_b_1_r01_0",
                                                                "jackal_b_1_r01_2"]
    for name, rows in (("jackal_b_1_r01_0", slice(0, 5)), ("jackal_b_1_r01_2", slice(10, 14))):
        traj = nf.load_trajectory(out.parent, "recon", name)
        np.testing.assert_array_equal(traj.positions, pos_b[rows, :2])
        np.testing.assert_array_equal(traj.yaws, yaw_b[rows])
        assert [read_stripes(traj.frame_path(i)) for i in range(len(traj))] == [i + 20 for i in range(14)[rows]]
    s = json.loads((out / "prepare_summary.json").read_text())
    assert s["defects"] == {"corrupt_image": 1, "nan_pose": 1, "unreadable_file": 1, "missing_images": 1}
    assert "jackal_b_1_r01.hdf5: images/rgb_left[5]" in s["defect_examples"]["corrupt_image"][0]
    assert s["dropped_too_short"] == 1 and s["sources"] == {"processed": 2, "skipped": 2}


# ---------------------------------------------------------------------------------- splits


def test_split_names_seeded_disjoint_complete():
    names = [f"t{i}" for i in range(50)]
    a = split_names(names, 0.8, seed=1)
    assert len(a["train"]) == 40 and sorted(a["train"] + a["test"]) == sorted(names)  # int(0.8 * 50), complete
    assert split_names(names[::-1], 0.8, seed=1) == a  # depends on the names, not their order
    assert split_names(names, 0.8, seed=2) != a
    assert len(split_names(names[:7], 0.5, seed=0)["train"]) == 3  # int(), as data_split.py


def test_split_cli_and_the_authors_split_folders(prepared, tmp_path, capsys):
    # NWM's layout: data_splits/ beside the data root, holding the authors' files as they ship them
    # (names like theirs, one per line; RAE-NWM's recon train file has no final newline).
    root = tmp_path / "nwm"
    shutil.copytree(prepared / "scand", root / "data" / "scand")
    authors = ["jackal_2019-10-20-16-09-18_0_r04", "jackal_2019-12-19-16-08-09_10_r02"]
    for name in authors:
        nf.write_trajectory(root / "data" / "recon" / name, np.zeros((2, 8, 8, 3), np.uint8), np.zeros((2, 2)),
                            np.zeros(2))
    (root / "data_splits" / "recon" / "train").mkdir(parents=True)
    (root / "data_splits" / "recon" / "train" / "traj_names.txt").write_text("\n".join(authors))
    assert [t.name for t in nf.load_split(root / "data", "recon", "train")] == authors
    # One bag's pieces: split by trajectory (whole recordings cannot be split; test_data_hardening.py).
    argv = ["split", str(root / "data"), "--dataset", "scand", "--train-fraction", "0.67", "--seed", "3", "--unit",
            "trajectory"]
    assert cli.main(argv) == 0
    splits = {s: nf.read_split(root / "data_splits", "scand", s) for s in ("train", "test")}  # the found root
    assert len(splits["train"]) == 2 and sorted(splits["train"] + splits["test"]) == [f"drive1_run_{k}" for k in PIECES]
    assert nf.read_split(root / "data_splits", "recon", "train") == authors  # untouched
    assert [t.name for t in nf.load_split(root / "data", "scand", "test")] == splits["test"]
    capsys.readouterr()
    assert cli.main(argv) == 2 and "pass --force" in capsys.readouterr().err
    assert cli.main([*argv, "--force"]) == 0
    assert {s: nf.read_split(root / "data_splits", "scand", s) for s in splits} == splits  # same seed, same split
