"""Database files and the estimator's input checks: every bad file or argument gives one clear
ValueError naming it (exact messages), no file is loaded unsafely, and the experiments' cache
rebuilds a database it cannot use (issue 19)."""

from __future__ import annotations

import io
import os
import zipfile

import numpy as np
import pytest

from experiments import common
from jaxreorient.perception.database import Database
from jaxreorient.perception.estimator import PoseEstimator
from sim import CameraConfig

CAM = CameraConfig(width=160, height=160)
YAW_STEP = 180.0  # two views per resting pose: a database in seconds


@pytest.fixture(scope="module")
def cache(tmp_path_factory):
    """A cache folder of its own, with the juice box's small database built in it."""
    root = tmp_path_factory.mktemp("cache")
    mp = pytest.MonkeyPatch()
    mp.setenv("JAXREORIENT_CACHE", str(root))
    db = common.get_database("juice_box", CAM, yaw_step_deg=YAW_STEP, progress=False)
    yield root, db
    mp.undo()


def _cached_path() -> os.PathLike:
    return common.database_path("juice_box", CAM.width, YAW_STEP, "bbox", 1000)


def _npz_bytes(**arrays) -> bytes:
    buf = io.BytesIO()
    np.savez(buf, **arrays)
    return buf.getvalue()


def _write(tmp_path, name: str, data: bytes):
    path = tmp_path / name
    path.write_bytes(data)
    return path


def _all_entries(**override):
    entries = dict(meta=np.array("{}"), descriptors=np.zeros((1, 32), np.uint8), points_px=np.zeros((1, 2), np.float32),
                   points_obj=np.zeros((1, 3), np.float32), view_index=np.zeros(1, np.int32),
                   T_cam_obj_views=np.zeros((1, 4, 4)), view_condition=np.zeros(1, np.int32), view_yaw=np.zeros(1))
    entries.update(override)
    return entries


def _npy_bytes() -> bytes:
    buf = io.BytesIO()
    np.save(buf, np.arange(4))
    return buf.getvalue()


def _zip_bytes() -> bytes:
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w") as z:
        z.writestr("readme.txt", "not numpy")
    return buf.getvalue()


_ALL_MISSING = "T_cam_obj_views, descriptors, meta, points_obj, points_px, view_condition, view_index, view_yaw"
BAD_FILES = {
    "random.npz": (lambda: np.random.default_rng(0).integers(0, 256, 2000, np.uint8).tobytes(),
                   "not a jaxreorient database (not an .npz archive)"),
    "text.npz": (lambda: b"hello, I am a text file\n", "not a jaxreorient database (not an .npz archive)"),
    "empty.npz": (lambda: b"", "not a jaxreorient database (an empty file)"),
    "array.npz": (_npy_bytes, "not a jaxreorient database (not an .npz archive)"),
    "zip.npz": (_zip_bytes, f"not a jaxreorient database (missing {_ALL_MISSING})"),
    "foreign.npz": (lambda: _npz_bytes(weights=np.zeros(3)), f"not a jaxreorient database (missing {_ALL_MISSING})"),
    "pickled_meta.npz": (lambda: _npz_bytes(**_all_entries(meta=np.array([{"a": 1}], dtype=object))),
                         "not a jaxreorient database (it holds Python objects, which are never loaded)"),
    "pickled_array.npz": (lambda: _npz_bytes(**_all_entries(descriptors=np.array([{"a": 1}], dtype=object))),
                          "not a jaxreorient database (it holds Python objects, which are never loaded)"),
    "number_meta.npz": (lambda: _npz_bytes(**_all_entries(meta=np.arange(3))),
                        "not a jaxreorient database (its meta entry is not one string)"),
    "other_format.npz": (lambda: _npz_bytes(**_all_entries(meta=np.array('{"format": "something.else"}'))),
                         "not a jaxreorient database (format 'something.else')"),
    "bad_zip.npz": (lambda: b"PK\x03\x04" + bytes(200), None),  # zip magic, then garbage
}


@pytest.mark.parametrize("name", list(BAD_FILES))
def test_foreign_and_random_files_are_not_databases(tmp_path, name):
    make, expected = BAD_FILES[name]
    path = _write(tmp_path, name, make())
    with pytest.raises(ValueError) as info:
        Database.load(path)
    message = str(info.value)
    if expected is None:
        assert message.startswith(f"{path}: truncated or corrupted database file (BadZipFile: ")
    else:
        assert message == f"{path}: {expected}"
    assert "allow_pickle" not in message and "pickle.load" not in message  # never advise unsafe loading
    assert "\n" not in message


def test_truncated_database_and_directory(cache, tmp_path):
    _, db = cache
    raw = db.save(tmp_path / "db.npz").read_bytes()
    for cut in (len(raw) // 2, len(raw) - 10, 30):
        path = _write(tmp_path, f"cut{cut}.npz", raw[:cut])
        with pytest.raises(ValueError) as info:
            Database.load(path)
        assert str(info.value).startswith(f"{path}: truncated or corrupted database file ("), str(info.value)
    with pytest.raises(ValueError) as info:
        Database.load(tmp_path)
    assert str(info.value) == f"{tmp_path}: is a directory, not a jaxreorient database file"
    with pytest.raises(FileNotFoundError):
        Database.load(tmp_path / "missing.npz")


def test_a_corrupt_cached_database_is_rebuilt_with_one_line(cache, capsys, monkeypatch):
    _, db = cache
    path = _cached_path()
    assert path.exists()
    builds = []
    real_build = common.build_database
    monkeypatch.setattr(common, "build_database", lambda *a, **k: builds.append(1) or real_build(*a, **k))
    # A good cache is loaded, not rebuilt.
    common.get_database("juice_box", CAM, yaw_step_deg=YAW_STEP, progress=False)
    assert builds == [] and capsys.readouterr().err == ""
    # Random bytes in the cache: one line on stderr naming the file and why, then a rebuild.
    path.write_bytes(np.random.default_rng(1).integers(0, 256, 5000, np.uint8).tobytes())
    again = common.get_database("juice_box", CAM, yaw_step_deg=YAW_STEP, progress=False)
    err = capsys.readouterr().err
    assert err == (f"jaxreorient: {path}: not a jaxreorient database (not an .npz archive); "
                   "rebuilding the cached database\n")
    assert builds == [1]
    np.testing.assert_array_equal(again.descriptors, db.descriptors)
    np.testing.assert_array_equal(Database.load(path).points_obj, db.points_obj)  # the cache is whole again
    # A truncated cache: the same.
    raw = path.read_bytes()
    path.write_bytes(raw[: len(raw) // 2])
    common.get_database("juice_box", CAM, yaw_step_deg=YAW_STEP, progress=False)
    err = capsys.readouterr().err
    assert err.startswith(f"jaxreorient: {path}: truncated or corrupted database file (") and err.count("\n") == 1
    assert err.endswith("; rebuilding the cached database\n") and builds == [1, 1]
    # rebuild=True rebuilds a good cache too, silently.
    common.get_database("juice_box", CAM, yaw_step_deg=YAW_STEP, progress=False, rebuild=True)
    assert builds == [1, 1, 1] and capsys.readouterr().err == ""


def test_a_bad_database_given_by_path_is_not_overwritten(cache, tmp_path):
    path = _write(tmp_path, "mine.npz", b"my own notes, not a database")
    with pytest.raises(ValueError) as info:
        common.get_database("juice_box", CAM, yaw_step_deg=YAW_STEP, path=path, progress=False)
    assert str(info.value) == f"{path}: not a jaxreorient database (not an .npz archive)"
    assert path.read_bytes() == b"my own notes, not a database"


# ---------------------------------------------------------------------------------------------
# The estimator's input checks.


@pytest.fixture(scope="module")
def estimator(cache):
    return PoseEstimator(cache[1])


_MIN = "the pose estimator needs at least 64 x 64 (ORB finds no features within 31 px of the border)"


@pytest.mark.parametrize(
    "image, message",
    [
        (np.zeros((1, 1, 3), np.uint8), f"image is 1 x 1 pixels; {_MIN}"),
        (np.zeros((1, 1), np.uint8), f"image is 1 x 1 pixels; {_MIN}"),
        (np.zeros((0, 0, 3), np.uint8), f"image is 0 x 0 pixels; {_MIN}"),
        (np.zeros((200, 10, 3), np.uint8), f"image is 10 x 200 pixels; {_MIN}"),
        (np.zeros((64, 64, 3), np.float32), "image must be (H, W) or (H, W, 3) uint8, got (64, 64, 3) float32"),
        (np.zeros((64, 64, 4), np.uint8), "image must be (H, W) or (H, W, 3) uint8, got (64, 64, 4) uint8"),
    ],
)
def test_estimate_refuses_bad_images(estimator, image, message):
    with pytest.raises(ValueError) as info:
        estimator.estimate(image, estimator.database.K)
    assert str(info.value) == message


def test_estimate_batch_names_the_bad_image(estimator):
    good = np.full((CAM.height, CAM.width, 3), 90, np.uint8)
    with pytest.raises(ValueError) as info:
        estimator.estimate_batch([good, np.zeros((1, 1, 3), np.uint8)], estimator.database.K)
    assert str(info.value) == f"images[1] is 1 x 1 pixels; {_MIN}"


def test_estimate_refuses_bad_K(estimator):
    image = np.full((CAM.height, CAM.width, 3), 90, np.uint8)
    K = np.asarray(estimator.database.K)
    K_nan = K.copy()
    K_nan[0, 0] = np.nan
    cases = [
        (K_nan, f"K must be finite, got {K_nan.tolist()}"),
        (np.full((3, 3), np.inf), f"K must be finite, got {np.full((3, 3), np.inf).tolist()}"),
        (K[:2], "K must have shape (3, 3), got (2, 3)"),
        ("K", "K must be a (3, 3) matrix of numbers, got 'K'"),
        (-K, "K must be upper-triangular with positive focal lengths and last row [0, 0, 1], "
             f"got {(-K).tolist()}"),
    ]
    for bad, message in cases:
        with pytest.raises(ValueError) as info:
            estimator.estimate(image, bad)
        assert str(info.value) == message


def test_the_smallest_image_is_a_status_not_an_error(estimator):
    r = estimator.estimate(np.full((64, 64, 3), 128, np.uint8), estimator.database.K)
    assert not r.ok and r.status.name == "TOO_FEW_CORRESPONDENCES" and np.all(np.isfinite(r.T_cam_obj))


def test_a_failed_save_leaves_the_earlier_file_and_no_temporary(cache, tmp_path, monkeypatch):
    """A save that dies mid-write keeps the earlier database whole and leaves no temporary; a
    save does not write into another process's temporary (two processes, e.g. a sweep split
    over processes, may build the same cached database at once)."""
    _, db = cache
    path = db.save(tmp_path / "db.npz")
    before = path.read_bytes()
    other = tmp_path / ".db.npz.tmp-1"  # what another process (pid 1) would be writing
    other.write_bytes(b"another process's bytes")

    def dies(fh, **arrays):
        fh.write(b"half a database")
        raise OSError("disk full")

    monkeypatch.setattr(np, "savez_compressed", dies)
    with pytest.raises(OSError, match="disk full"):
        db.save(path)
    assert path.read_bytes() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == [".db.npz.tmp-1", "db.npz"]
    assert other.read_bytes() == b"another process's bytes"
    monkeypatch.undo()
    db.save(path)
    np.testing.assert_array_equal(Database.load(path).descriptors, db.descriptors)
