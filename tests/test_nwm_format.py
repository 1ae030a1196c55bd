"""NWM-format reader: preprocessing as the reference, and every bad-input case named or counted."""

import pickle

import numpy as np
import pytest
import torch
import torch.nn.functional as F
from PIL import Image

from rae_nwm_jax.data import nwm_format as nf
from rae_nwm_jax.data.bad_input import BadInputLog, DataError


def _column_image(w, h):
    """R channel = column index, G = row index (mod 256): a crop's offset is readable from pixel 0."""
    xx, yy = np.meshgrid(np.arange(w), np.arange(h))
    return Image.fromarray(np.stack([xx % 256, yy % 256, np.zeros_like(xx)], -1).astype(np.uint8))


@pytest.mark.parametrize(
    "w,h,box",
    [
        (640, 360, (80, 0, 480, 360)),  # wide: keep full height, width int(360*4/3)=480, left=round(80)
        (300, 400, (0, 88, 300, 225)),  # tall: height int(300/(4/3))=225, top=round(87.5)=88 (half-even)
        (320, 240, (0, 0, 320, 240)),  # already 4:3
    ],
)
def test_center_crop_matches_torchvision_rounding(w, h, box):
    left, top, cw, ch = box
    out = np.asarray(nf.center_crop_aspect(_column_image(w, h)))
    assert out.shape == (ch, cw, 3)
    assert out[0, 0, 0] == left % 256 and out[0, 0, 1] == top % 256


def test_center_crop_pads_like_torchvision_when_crop_exceeds_image():
    # 400x360 is wider than tall but narrower than 4:3, so CenterCropAR asks for 480 wide: torchvision
    # pads 40 zero columns each side (then the crop is the padded image).
    img = Image.fromarray(np.full((360, 400, 3), 200, np.uint8))
    out = np.asarray(nf.center_crop_aspect(img))
    assert out.shape == (360, 480, 3)
    assert (out[:, :40] == 0).all() and (out[:, 440:] == 0).all() and (out[:, 40:440] == 200).all()


def test_resize_close_to_torch_antialiased_bilinear():
    # NWM resizes PIL images (PIL bilinear, which is what we run). Against torch's tensor path
    # F.interpolate(bilinear, antialias=True) the documented difference is <= 1 uint8 level.
    rng = np.random.default_rng(0)
    img = (rng.random((240, 320, 3)) * 255).astype(np.uint8)
    ours = nf.preprocess_pil(Image.fromarray(img), 224).astype(int)
    ref = F.interpolate(torch.tensor(img).permute(2, 0, 1)[None].float(), size=(224, 224),
                        mode="bilinear", antialias=True, align_corners=False)
    ref = ref[0].permute(1, 2, 0).round().clamp(0, 255).numpy().astype(int)
    assert np.abs(ours - ref).max() <= 1


def test_value_ranges():
    u8 = np.array([0, 255], np.uint8)
    np.testing.assert_allclose(nf.to_model_range(u8), [-1, 1])
    np.testing.assert_allclose(nf.to_encoder_range(nf.to_model_range(u8)), [0, 1])


def test_spacing_table():
    # Authors' RAE-NWM config/data_config.yaml: recon 0.25, scand 0.36 (not NWM's 0.38), sacson 0.255,
    # tartan_drive 0.72, go_stanford 0.12; public as rae_nwm_jax.data.spacing_for.
    from rae_nwm_jax.data import spacing_for

    assert {d: spacing_for(d) for d in ("recon", "scand", "sacson", "tartan_drive", "go_stanford")} == {
        "recon": 0.25, "scand": 0.36, "sacson": 0.255, "tartan_drive": 0.72, "go_stanford": 0.12}
    assert nf.spacing_for("sacson") == 0.255 and nf.spacing_for("go_stanford") == 0.12
    assert nf.spacing_for("new_robot", 0.4) == 0.4
    with pytest.raises(KeyError, match="new_robot"):
        nf.spacing_for("new_robot")


@pytest.mark.parametrize("bad", [float("nan"), float("inf"), 0.0, -0.25, "0.3", True])
def test_spacing_for_refuses_nan_inf_zero_negative_and_non_numbers_naming_value_and_dataset(bad):
    # A negative spacing flips dx, dy of every action; nan makes them NaN; 0 divides by zero.
    from rae_nwm_jax.errors import InvalidInputError

    with pytest.raises(InvalidInputError) as info:
        nf.spacing_for("scand", bad)
    assert "'scand'" in str(info.value) and repr(bad) in str(info.value)
    assert "finite number of metres > 0" in str(info.value)
    with pytest.raises(InvalidInputError, match=r"data.spacings\['mybot'\]"):
        nf.spacing_for("mybot", bad, what="data.spacings['mybot']")


def test_roundtrip_and_split_roots(tmp_path):
    names = nf.write_synthetic_dataset(tmp_path / "data", "toy", 3, 10)
    trajs = nf.load_split(tmp_path / "data", "toy", "train")
    assert [t.name for t in trajs] == names[:2]
    assert nf.load_frame(trajs[1].frame_path(4), 32).mean() == pytest.approx(nf.synthetic_level(1, 4), abs=1)
    # NWM layout: data_splits beside the data folder.
    (tmp_path / "data" / "data_splits").rename(tmp_path / "data_splits")
    assert nf.default_split_root(tmp_path / "data") == tmp_path / "data_splits"
    assert len(nf.load_split(tmp_path / "data", "toy", "test")) == 1
    (tmp_path / "data_splits").rename(tmp_path / "elsewhere")
    with pytest.raises(FileNotFoundError, match="data_splits"):
        nf.default_split_root(tmp_path / "data")


def _pickle(path, obj):
    with open(path, "wb") as f:
        pickle.dump(obj, f)


def _break(traj_dir, kind):
    """Introduce one defect of ``kind`` into a good trajectory directory."""
    T = 10
    if kind == "missing_image":
        (traj_dir / "4.jpg").unlink()
    elif kind == "missing_traj_data":
        (traj_dir / nf.TRAJ_DATA).unlink()
    elif kind == "malformed_traj_data":
        (traj_dir / nf.TRAJ_DATA).write_bytes(b"not a pickle")
    elif kind == "length_mismatch":
        _pickle(traj_dir / nf.TRAJ_DATA, {"position": np.zeros((T, 2)), "yaw": np.zeros(T - 1)})
    elif kind == "nan_pose":
        pos = np.zeros((T, 2))
        pos[7, 1] = np.nan
        _pickle(traj_dir / nf.TRAJ_DATA, {"position": pos, "yaw": np.zeros(T)})
    elif kind == "too_short":  # 5 poses (extra JPEGs are ignored) against min_length 8
        _pickle(traj_dir / nf.TRAJ_DATA, {"position": np.zeros((5, 2)), "yaw": np.zeros(5)})
    elif kind == "missing_trajectory":
        import shutil

        shutil.rmtree(traj_dir)


KINDS = ["missing_image", "missing_traj_data", "malformed_traj_data", "length_mismatch", "nan_pose",
         "too_short", "missing_trajectory"]


@pytest.mark.parametrize("kind", KINDS)
def test_bad_trajectory_error_names_file_and_skip_counts(tmp_path, kind):
    nf.write_synthetic_dataset(tmp_path, "toy", 3, 10, num_test=0)
    bad = tmp_path / "toy" / "traj_1"
    min_length = 8
    _break(bad, kind)
    with pytest.raises(DataError) as info:
        nf.load_split(tmp_path, "toy", "train", min_length=min_length)
    assert info.value.kind == kind and "traj_1" in str(info.value)
    log = BadInputLog("skip")
    trajs = nf.load_split(tmp_path, "toy", "train", min_length=min_length, log=log)
    assert [t.name for t in trajs] == ["traj_0", "traj_2"] and log.counts == {kind: 1}
    assert kind in log.report() and "traj_1" in log.report()


def test_malformed_pickle_variants(tmp_path):
    d = tmp_path / "t"
    d.mkdir()
    for obj, needle in [([1, 2], "position"), ({"position": np.zeros((4, 3)), "yaw": np.zeros(4)}, "(T, 2)")]:
        _pickle(d / nf.TRAJ_DATA, obj)
        with pytest.raises(DataError, match=r"traj_data\.pkl") as info:
            nf.read_traj_data(d)
        assert info.value.kind == "malformed_traj_data" and needle in str(info.value)
    _pickle(d / nf.TRAJ_DATA, {"position": np.zeros((4, 2)), "yaw": np.zeros((4, 1))})
    assert nf.read_traj_data(d)[1].shape == (4,)


class _CreatesFile:
    def __init__(self, path):
        self.path = str(path)

    def __reduce__(self):  # unpickling calls open(path, "w")
        return (open, (self.path, "w"))


def test_traj_data_unpickler_admits_arrays_only(tmp_path):
    """A crafted traj_data.pkl that would create a file is refused (malformed_traj_data, naming the
    class) and the file is not created; float32/float64 arrays, lists and OrderedDicts still load."""
    import collections

    d = tmp_path / "t"
    d.mkdir()
    marker = tmp_path / "pwned"
    _pickle(d / nf.TRAJ_DATA, {"position": np.zeros((4, 2)), "yaw": _CreatesFile(marker)})
    with pytest.raises(DataError, match=r"refused to load io\.open") as info:
        nf.read_traj_data(d)
    assert info.value.kind == "malformed_traj_data" and not marker.exists()
    ok = collections.OrderedDict(position=np.ones((3, 2), np.float32).tolist(), yaw=np.float64([0.1, 0.2, 0.3]))
    _pickle(d / nf.TRAJ_DATA, ok)
    pos, yaw = nf.read_traj_data(d)
    assert pos.shape == (3, 2) and np.allclose(yaw, [0.1, 0.2, 0.3])


@pytest.mark.parametrize("payload", [b"garbage bytes", "truncated"])
def test_corrupt_jpeg_names_file(tmp_path, payload):
    path = tmp_path / "0.jpg"
    Image.fromarray(np.random.default_rng(0).integers(0, 255, (64, 64, 3), np.uint8)).save(path)
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2] if payload == "truncated" else payload)
    with pytest.raises(DataError, match="0.jpg") as info:
        nf.load_frame(path)
    assert info.value.kind == "corrupt_image"
    with pytest.raises(DataError) as info:
        nf.load_frame(tmp_path / "9.jpg")
    assert info.value.kind == "missing_image"


def test_missing_split_file_is_clear(tmp_path):
    nf.write_synthetic_dataset(tmp_path, "toy", 2, 5)
    with pytest.raises(FileNotFoundError, match="val/traj_names.txt"):
        nf.load_split(tmp_path, "toy", "val")
