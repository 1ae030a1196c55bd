"""Bad input to the data commands is refused naming what and where, or skipped and counted: spacings,
`prepare recon` arrays and hidden files, `prepare rosbag` flags, and `split` keeping recordings whole."""

import json
import math
import shutil

import numpy as np
import pytest

from rae_nwm_jax import cli
from rae_nwm_jax.data import nwm_format as nf
from rae_nwm_jax.data import pipeline
from rae_nwm_jax.errors import InvalidInputError
from rae_nwm_jax.prepare import split as split_lib
from fixtures_data import jpeg, stripes, write_bag, write_recon

h5py = pytest.importorskip("h5py")
pytest.importorskip("rosbags")


def _exit_code(argv) -> int:
    """``rae-nwm``'s exit code: argparse refuses a flag value with SystemExit(2), a job with 2."""
    try:
        return cli.main([str(a) for a in argv])
    except SystemExit as e:
        return e.code


# ---------------------------------------------------------------------------------- spacings


@pytest.mark.parametrize("bad", [float("nan"), -0.25, 0.0])
def test_training_data_spacings_nan_zero_or_negative_is_refused_naming_the_key(tmp_path, bad):
    nf.write_synthetic_dataset(tmp_path, "mybot", 2, 6, image_hw=(8, 8))
    cfg = pipeline.SamplingConfig(context=1, goals_per_obs=1, max_horizon=2, image_size=8)
    with pytest.raises(InvalidInputError, match=r"data.spacings\['mybot'\]=" + ("nan" if bad != bad else str(bad))):
        pipeline.open_source(tmp_path, ["mybot"], "train", cfg=cfg, spacings={"mybot": bad})


def test_training_data_spacings_that_is_not_a_dict_is_refused(tmp_path):
    nf.write_synthetic_dataset(tmp_path, "mybot", 2, 6, image_hw=(8, 8))
    cfg = pipeline.SamplingConfig(context=1, goals_per_obs=1, max_horizon=2, image_size=8)
    with pytest.raises(InvalidInputError, match="data.spacings must map"):
        pipeline.open_source(tmp_path, ["mybot"], "train", cfg=cfg, spacings=[0.25])


@pytest.mark.parametrize("bad", ["nan", "0", "-0.3", "inf"])
def test_probe_spacing_flag_refuses_nan_zero_negative_and_inf(tmp_path, capsys, bad):
    assert _exit_code(["probe", "--data", tmp_path, "--out", tmp_path / "o", "--datasets", "mybot",
                       "--spacing", bad]) == 2
    assert "--spacing" in capsys.readouterr().err


# ------------------------------------------------------------------------------ prepare recon


def _recon_folder(tmp_path):
    raw = tmp_path / "raw" / "recon_release"
    raw.mkdir(parents=True)
    write_recon(raw / "good.hdf5", 10, 0)
    return raw


def _write_arrays(path, position, yaw, n):
    with h5py.File(path, "w") as f:
        f["jackal/position"], f["jackal/yaw"] = position, yaw
        f["images/rgb_left"] = np.array([jpeg(stripes(i)) for i in range(n)])


def test_recon_position_of_one_column_is_a_counted_skip_naming_file_key_and_shape(tmp_path):
    raw = _recon_folder(tmp_path)
    _write_arrays(raw / "onecol.hdf5", np.zeros((10, 1)), np.zeros(10), 10)
    out = tmp_path / "data" / "recon"
    assert _exit_code(["prepare", "recon", tmp_path / "raw", out, "--min-length", "2"]) == 0
    assert nf.list_trajectories(out.parent, "recon") == ["good"]  # nothing the reader would reject
    s = json.loads((out / "prepare_summary.json").read_text())
    assert s["defects"] == {"malformed_odometry": 1} and s["sources"] == {"processed": 1, "skipped": 1}
    example = s["defect_examples"]["malformed_odometry"][0]
    assert "onecol.hdf5" in example and "jackal/position" in example and "(10, 1)" in example


def test_recon_yaw_of_two_columns_is_a_counted_skip_not_its_column_0(tmp_path):
    raw = _recon_folder(tmp_path)
    _write_arrays(raw / "twoyaw.hdf5", np.cumsum(np.ones((10, 3)), 0), np.zeros((10, 2)), 10)
    out = tmp_path / "data" / "recon"
    assert _exit_code(["prepare", "recon", tmp_path / "raw", out, "--min-length", "2"]) == 0
    assert nf.list_trajectories(out.parent, "recon") == ["good"]
    example = json.loads((out / "prepare_summary.json").read_text())["defect_examples"]["malformed_odometry"][0]
    assert "twoyaw.hdf5" in example and "jackal/yaw" in example and "(10, 2)" in example


def test_recon_accepts_position_of_two_or_three_columns_and_yaw_of_one_column(tmp_path):
    raw = _recon_folder(tmp_path)  # good.hdf5: position (T, 3), yaw (T,), RECON's own layout
    pos = np.cumsum(np.full((10, 2), 0.2), 0)
    _write_arrays(raw / "flat.hdf5", pos, np.zeros((10, 1)), 10)
    out = tmp_path / "data" / "recon"
    assert _exit_code(["prepare", "recon", tmp_path / "raw", out, "--min-length", "2"]) == 0
    traj = nf.load_trajectory(out.parent, "recon", "flat")
    np.testing.assert_array_equal(traj.positions, pos)
    assert traj.yaws.shape == (10,)


def test_a_mean_step_far_from_the_registered_spacing_is_warned_naming_the_measured_value(tmp_path, capsys):
    """RECON logs stepping 0.137 m per frame against recon's registered 0.25 m (45 % below, over the 25 %
    tolerance): a warning line and summary field suggesting data.spacings / --spacing with 0.137; the
    same logs in a folder of their own name are a dataset of one's own, told to give that spacing."""
    raw = tmp_path / "raw"
    raw.mkdir()
    _write_arrays(raw / "slow.hdf5", np.stack([0.137 * np.arange(10), np.zeros(10)], 1), np.zeros(10), 10)
    assert _exit_code(["prepare", "recon", raw, tmp_path / "data" / "recon", "--min-length", "2"]) == 0
    out = capsys.readouterr().out
    s = json.loads((tmp_path / "data" / "recon" / "prepare_summary.json").read_text())
    assert s["mean_step_m"] == pytest.approx(0.137) and s["registered_spacing_m"] == 0.25
    assert s["spacing_warning"] in out.splitlines()
    assert s["spacing_warning"].startswith("warning: the mean step between frames, 0.137 m, is 45% below recon's")
    assert "--set \"data.spacings={'recon': 0.137}\"" in s["spacing_warning"] and "--spacing 0.137" in out
    assert _exit_code(["prepare", "recon", raw, tmp_path / "data" / "mybot", "--min-length", "2"]) == 0
    out = capsys.readouterr().out
    assert "warning" not in out and "--set \"data.spacings={'mybot': 0.137}\"" in out
    _write_arrays(raw / "slow.hdf5", np.stack([0.22 * np.arange(10), np.zeros(10)], 1), np.zeros(10), 10)
    assert _exit_code(["prepare", "recon", raw, tmp_path / "data2" / "recon", "--min-length", "2"]) == 0
    assert json.loads((tmp_path / "data2" / "recon" / "prepare_summary.json").read_text())["spacing_warning"] is None


def test_recon_bad_shape_under_on_bad_input_error_exits_2_naming_file_and_key(tmp_path, capsys):
    raw = _recon_folder(tmp_path)
    _write_arrays(raw / "onecol.hdf5", np.zeros((10, 1)), np.zeros(10), 10)
    assert _exit_code(["prepare", "recon", tmp_path / "raw", tmp_path / "out", "--on-bad-input", "error"]) == 2
    err = capsys.readouterr().err
    assert "onecol.hdf5" in err and "jackal/position" in err and "(10, 1)" in err and "Traceback" not in err


def test_recon_appledouble_and_hidden_files_are_skipped_and_counted_not_crashing(tmp_path, capsys):
    raw = _recon_folder(tmp_path)
    (raw / "._good.hdf5").write_bytes(b"\x00\x05\x16\x07 AppleDouble resource fork")  # macOS copies leave these
    shutil.copy(raw / "good.hdf5", raw / ".hidden.hdf5")
    out = tmp_path / "data" / "recon"
    for policy in ("skip", "error"):  # a hidden file is no defect of the data: skipped either way
        capsys.readouterr()
        assert _exit_code(["prepare", "recon", tmp_path / "raw", out, "--on-bad-input", policy,
                           "--min-length", "2"]) == 0
        assert "skipped 2 hidden files" in capsys.readouterr().out
    assert nf.list_trajectories(out.parent, "recon") == ["good"]
    s = json.loads((out / "prepare_summary.json").read_text())
    assert s["hidden_files_skipped"] == ["._good.hdf5", ".hidden.hdf5"] and s["defects"] == {}


def test_recon_folder_of_only_hidden_files_is_an_error_that_says_so(tmp_path, capsys):
    raw = tmp_path / "raw"
    raw.mkdir()
    (raw / "._a.hdf5").write_bytes(b"\x00\x05\x16\x07")
    assert _exit_code(["prepare", "recon", raw, tmp_path / "out"]) == 2
    assert "1 hidden" in capsys.readouterr().err


@pytest.mark.parametrize("bad", ["0", "-1"])
def test_recon_max_files_zero_or_negative_is_refused_not_dropping_files(tmp_path, capsys, bad):
    _recon_folder(tmp_path)  # -1 would drop the last file, 0 every file: refused
    assert _exit_code(["prepare", "recon", tmp_path / "raw", tmp_path / "out", "--max-files", bad]) == 2
    assert "--max-files" in capsys.readouterr().err and not (tmp_path / "out").exists()


def test_prepare_recon_help_names_the_hdf5_keys_and_the_rate(capsys):
    with pytest.raises(SystemExit):
        cli.main(["prepare", "recon", "--help"])
    text = " ".join(capsys.readouterr().out.split())
    for key in ("jackal/position", "jackal/yaw", "images/rgb_left", "4 Hz"):
        assert key in text, key


# ----------------------------------------------------------------------------- prepare rosbag


@pytest.fixture(scope="module")
def bag(tmp_path_factory):
    root = tmp_path_factory.mktemp("bag")
    (root / "drive1").mkdir()
    write_bag(root / "drive1" / "run.bag", ros2=False)
    return root / "drive1" / "run.bag"


@pytest.mark.parametrize("flag,value", [("--max-gap", "nan"), ("--max-gap", "0"), ("--ang-offset", "nan"),
                                        ("--rate", "-4"), ("--max-gap", "inf")])
def test_rosbag_nan_or_nonpositive_rate_and_max_gap_and_nan_ang_offset_are_refused(bag, tmp_path, capsys, flag,
                                                                                   value):
    out = tmp_path / "out"
    assert _exit_code(["prepare", "rosbag", bag, out, "--dataset", "scand", flag, value]) == 2
    assert flag in capsys.readouterr().err and not out.exists()


@pytest.mark.parametrize("kw", [{"rate": math.nan}, {"rate": math.inf}, {"max_gap": math.nan},
                                {"ang_offset": math.nan}, {"ang_offset": math.inf}])
def test_prepare_bags_python_api_refuses_nan_rate_max_gap_and_ang_offset(bag, tmp_path, kw):
    from rae_nwm_jax.prepare.rosbag import prepare_bags

    with pytest.raises(InvalidInputError, match=next(iter(kw)).replace("_", "-")):
        prepare_bags([bag], tmp_path / "out", "scand", progress=False, **kw)
    assert not (tmp_path / "out").exists()


def test_rosbag_topic_flags_before_the_positionals_and_repeated(bag, tmp_path):
    # The README's natural order (flags, then BAGS OUT); a repeated flag lists topics to try in order.
    out = tmp_path / "mybot"
    assert _exit_code(["prepare", "rosbag", "--dataset", "custom", "--image-topic", "/no/such/topic",
                       "--image-topic", "/image_raw/compressed", "--odom-topic", "/odom", bag, out,
                       "--min-length", "9"]) == 0
    s = json.loads((out / "prepare_summary.json").read_text())
    assert s["settings"]["image_topics"] == ["/no/such/topic", "/image_raw/compressed"]
    assert s["settings"]["odom_topics"] == ["/odom"] and s["written"] == 3
    # The old spelling (positionals first, one topic per flag) still works.
    assert _exit_code(["prepare", "rosbag", bag, tmp_path / "b", "--dataset", "custom", "--image-topic",
                       "/image_raw/compressed", "--odom-topic", "/odom", "--min-length", "9"]) == 0


def test_rosbag_folder_search_skips_appledouble_files_and_counts_them(bag, tmp_path):
    from rae_nwm_jax.prepare.rosbag import find_bags

    folder = tmp_path / "bags" / "drive1"
    folder.mkdir(parents=True)
    shutil.copy(bag, folder / "run.bag")
    (folder / "._run.bag").write_bytes(b"\x00\x05\x16\x07 AppleDouble")
    (tmp_path / "bags" / ".Trash").mkdir()
    shutil.copy(bag, tmp_path / "bags" / ".Trash" / "old.bag")
    found, hidden = find_bags([tmp_path / "bags"])
    assert found == [folder / "run.bag"]
    assert hidden == [tmp_path / "bags" / ".Trash", folder / "._run.bag"]
    assert _exit_code(["prepare", "rosbag", tmp_path / "bags", tmp_path / "o2", "--dataset", "scand",
                       "--min-length", "9"]) == 0
    s = json.loads((tmp_path / "o2" / "prepare_summary.json").read_text())
    assert s["hidden_files_skipped"] == [str(p) for p in hidden] and "unreadable_bag" not in s["defects"]


# ------------------------------------------------------------------------------------ splits


def _dataset(root, dataset, names):
    for name in names:
        nf.write_trajectory(root / dataset / name, np.zeros((2, 4, 4, 3), np.uint8), np.zeros((2, 2)), np.zeros(2))


def _record(root, dataset, source, names):
    d = root / dataset / ".prepare" / "sources"
    d.mkdir(parents=True, exist_ok=True)
    (d / f"{source}.json").write_text(json.dumps({"source": f"/raw/{source}.bag", "trajectories": names}))


def test_split_keeps_the_pieces_of_one_recording_in_one_split(tmp_path):
    # 12 bags cut into 1..4 pieces each, recorded by prepare in .prepare/sources/<bag>.json.
    root = tmp_path / "data"
    recordings = {f"drive_b{i}": [f"drive_b{i}_{k}" for k in range(1 + i % 4)] for i in range(12)}
    for source, names in recordings.items():
        _dataset(root, "mybot", names)
        _record(root, "mybot", source, names)
    n = sum(map(len, recordings.values()))
    runs = {}
    for seed in (0, 1, 2):
        assert _exit_code(["split", root, "--dataset", "mybot", "--seed", seed, "--force"]) == 0
        runs[seed] = {s: nf.read_split(root / "data_splits", "mybot", s) for s in ("train", "test")}
        train, test = set(runs[seed]["train"]), set(runs[seed]["test"])
        assert train | test == {x for v in recordings.values() for x in v} and not train & test
        for names in recordings.values():  # no recording straddles the two splits
            assert set(names) <= train or set(names) <= test, (seed, names)
        assert abs(len(train) - 0.8 * n) <= 2  # the closest a whole-recording cut gets (pieces of <= 4)
    assert runs[0] != runs[1]  # seeded
    assert _exit_code(["split", root, "--dataset", "mybot", "--seed", 0, "--force"]) == 0
    assert {s: nf.read_split(root / "data_splits", "mybot", s) for s in ("train", "test")} == runs[0]


def test_split_without_prepare_records_groups_pieces_by_their_k_suffix(tmp_path):
    # Folders prepared before the records (or by NoMaD's scripts): <stem>_<k> pieces share a recording.
    names = [f"{stem}_{k}" for stem in ("a_bag1", "a_bag2", "a_bag3", "b_bag1", "b_bag2") for k in range(3)]
    groups = split_lib.split_recordings(tmp_path, "mybot", names)
    assert groups["a_bag1_2"] == groups["a_bag1_0"] == "a_bag1" and len(set(groups.values())) == 5
    root = tmp_path / "data"
    _dataset(root, "old", names)
    assert _exit_code(["split", root, "--dataset", "old", "--train-fraction", "0.6"]) == 0
    train = set(nf.read_split(root / "data_splits", "old", "train"))
    assert len(train) == 9 and all({f"{s}_{k}" for k in range(3)} <= train or not {f"{s}_{k}" for k in range(3)} & train
                                   for s in ("a_bag1", "a_bag2", "a_bag3", "b_bag1", "b_bag2"))


def test_split_of_a_single_recording_is_refused_unless_split_by_trajectory(tmp_path, capsys):
    root = tmp_path / "data"
    names = [f"drive1_run_{k}" for k in (0, 1, 3)]
    _dataset(root, "mybot", names)
    _record(root, "mybot", "drive1_run", names)
    assert _exit_code(["split", root, "--dataset", "mybot"]) == 2
    err = capsys.readouterr().err
    assert "1 recording" in err and "--unit trajectory" in err
    assert _exit_code(["split", root, "--dataset", "mybot", "--unit", "trajectory", "--train-fraction", "0.67"]) == 0
    assert len(nf.read_split(root / "data_splits", "mybot", "train")) == 2  # NoMaD's int(0.67 * 3)


def test_split_reads_the_prepare_records_so_files_named_like_pieces_stay_separate_recordings(tmp_path):
    # run_7.hdf5 and run_8.hdf5 are two recordings (the suffix rule alone would merge them as "run");
    # cut.hdf5 is cut at its corrupt frame 5 into cut_0 and cut_1, one recording.
    raw = tmp_path / "raw"
    raw.mkdir()
    for i, name in enumerate(("run_7", "run_8")):
        write_recon(raw / f"{name}.hdf5", 6, i)
    write_recon(raw / "cut.hdf5", 12, 5, corrupt=(5,))
    data = tmp_path / "data"
    assert _exit_code(["prepare", "recon", raw, data / "recon", "--min-length", "2"]) == 0
    names = nf.list_trajectories(data, "recon")
    assert split_lib.split_recordings(data, "recon", names) == {"cut_0": "cut", "cut_1": "cut", "run_7": "run_7",
                                                                 "run_8": "run_8"}
