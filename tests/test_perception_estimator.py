"""The feature database and the pose estimator end to end on rendered images, against the true pose
and against OpenCV's own projection; database files against truncation, corruption and foreign data."""

from __future__ import annotations

import json
import zipfile

import cv2
import numpy as np
import pytest

from jaxreorient.geometry import geodesic_angle
from jaxreorient.perception.database import Database
from jaxreorient.perception.estimator import EstimatorConfig, PoseEstimator
from jaxreorient.perception.features import MatchConfig, OrbConfig
from experiments.common import get_database
from sim import OBJECT_NAMES, CameraConfig, SimWorld

CAM = CameraConfig(width=448, height=448)


@pytest.fixture(scope="module")
def databases(tmp_path_factory):
    """Small databases (45-degree yaw steps) back-projected onto the true surface (depth)."""
    root = tmp_path_factory.mktemp("dbs")
    return {name: get_database(name, CAM, yaw_step_deg=45.0, backproject="depth", path=root / f"{name}.npz",
                               progress=False)
            for name in OBJECT_NAMES}


@pytest.fixture(scope="module")
def bbox_databases(tmp_path_factory):
    """The paper's databases: keypoints back-projected onto the bounding box (Moller-Trumbore)."""
    root = tmp_path_factory.mktemp("bbox_dbs")
    return {name: get_database(name, CAM, yaw_step_deg=45.0, backproject="bbox", path=root / f"{name}.npz",
                               progress=False)
            for name in ("juice_box", "drill", "hammer")}


def _noisy(rgb: np.ndarray, rng: np.random.Generator, sigma: float = 3.0) -> np.ndarray:
    """Sensor noise so the test image is never a database image."""
    return np.clip(rgb.astype(np.float64) + rng.normal(0, sigma, rgb.shape), 0, 255).astype(np.uint8)


def _resting_view(name: str, condition: int, yaw: float, rng: np.random.Generator, segmentation: bool = False):
    """The object resting in ``condition`` at ``yaw`` (radians), rendered by ``CAM`` with sensor
    noise: (noisy (H, W, 3) uint8 image, the rendered frame, true ``T_cam_obj`` (4, 4))."""
    with SimWorld(name, camera=CAM) as world:
        T = world.spec.resting_pose(condition, yaw=yaw)
        world.set_object_pose(T)
        frame = world.render(depth=False, segmentation=segmentation)
    return _noisy(frame.rgb, rng), frame, np.linalg.inv(frame.T_world_cam) @ T


@pytest.mark.parametrize("name", OBJECT_NAMES)
def test_nominal_pose_within_3_degrees_for_every_object(databases, bbox_databases, name):
    rng = np.random.default_rng(1)
    with SimWorld(name, camera=CAM) as world:
        # The nominal orientation, moved 3 cm on the table so the image differs from the database's.
        T = world.spec.T_world_obj_nominal.copy()
        T[:2, 3] += [0.03, 0.02]
        world.set_object_pose(T)
        frame = world.render(depth=False, segmentation=False)
        img = _noisy(frame.rgb, rng)
        T_cam_obj = np.linalg.inv(frame.T_world_cam) @ T
        for dbs in (databases, bbox_databases):
            if name not in dbs:
                continue
            est = PoseEstimator(dbs[name]).estimate(img, frame.K)
            assert est.ok, est.status
            err_deg = np.degrees(float(geodesic_angle(est.R, T_cam_obj[:3, :3])))
            assert err_deg < 3.0, f"{name} ({dbs[name].backproject}): {err_deg:.2f} deg"
            assert np.linalg.norm(est.t - T_cam_obj[:3, 3]) < 0.02
            assert set(est.timings_ms) == {"orb", "match", "ransac", "total"}


def test_database_points_reproject_onto_their_keypoints(bbox_databases):
    """Every stored 3-D point, projected with its view's pose by OpenCV, lands on its keypoint."""
    db = bbox_databases["drill"]
    for v in (0, 3, len(db.T_cam_obj_views) - 1):
        sel = db.view_index == v
        T = db.T_cam_obj_views[v]
        rvec, _ = cv2.Rodrigues(T[:3, :3])
        px, _ = cv2.projectPoints(db.points_obj[sel].astype(np.float64), rvec, T[:3, 3], db.K, None)
        np.testing.assert_allclose(px.reshape(-1, 2), db.points_px[sel], atol=2e-3)
    # bbox back-projection: every point lies on the box surface.
    size = db.spec.bbox_size
    d = np.minimum(np.abs(db.points_obj), np.abs(db.points_obj - size)).min(axis=1)
    assert d.max() < 1e-4 and db.points_obj.min() > -1e-4 and np.all(db.points_obj.max(0) < size + 1e-4)
    assert db.nominal_view == 0
    np.testing.assert_allclose(db.R_cam_nominal, (np.linalg.inv(SimWorld("drill", camera=CAM).T_world_cam)
                                                  @ db.spec.T_world_obj_nominal)[:3, :3], atol=1e-9)


def test_depth_backprojection_lands_on_the_surface(databases):
    db = databases["juice_box"]
    assert db.backproject == "depth" and len(db) > 100
    # The juice box is a box: its surface points lie on the carton's faces (or the cap).
    p = db.points_obj
    carton = np.array([0.095, 0.065, 0.18])
    on_face = np.minimum(np.abs(p), np.abs(p - carton)).min(axis=1) < 2e-3
    assert on_face.mean() > 0.9


def test_database_round_trip_and_bad_files(databases, tmp_path):
    db = databases["hammer"]
    path = db.save(tmp_path / "hammer.npz")
    back = Database.load(path, expected_object="hammer")
    for name in ("descriptors", "points_px", "points_obj", "view_index", "T_cam_obj_views"):
        np.testing.assert_array_equal(getattr(back, name), getattr(db, name))
    assert back.spec.to_dict() == db.spec.to_dict() and back.params == db.params

    with pytest.raises(ValueError, match="hammer.npz.*not 'drill'"):
        Database.load(path, expected_object="drill")
    raw = path.read_bytes()
    (tmp_path / "cut.npz").write_bytes(raw[: len(raw) // 2])
    with pytest.raises(ValueError, match="cut.npz: truncated or corrupted"):
        Database.load(tmp_path / "cut.npz")
    garbage = bytearray(raw)
    garbage[len(garbage) // 3: len(garbage) // 3 + 4096] = np.random.default_rng(0).integers(0, 256, 4096, np.uint8).tobytes()
    (tmp_path / "corrupt.npz").write_bytes(bytes(garbage))
    with pytest.raises(ValueError, match="corrupt.npz"):
        Database.load(tmp_path / "corrupt.npz")
    np.savez(tmp_path / "foreign.npz", weights=np.zeros(3))
    with pytest.raises(ValueError, match="foreign.npz: not a jaxreorient database"):
        Database.load(tmp_path / "foreign.npz")
    (tmp_path / "text.npz").write_text("hello")
    with pytest.raises(ValueError, match="text.npz"):
        Database.load(tmp_path / "text.npz")
    # A newer format version is refused by name.
    with zipfile.ZipFile(path) as z:
        members = {n: z.read(n) for n in z.namelist()}
    meta = json.loads(np.load(path, allow_pickle=False)["meta"][()])
    meta["format_version"] = 99
    with zipfile.ZipFile(tmp_path / "future.npz", "w") as z:
        for n, data in members.items():
            if n != "meta.npy":
                z.writestr(n, data)
        import io

        buf = io.BytesIO()
        np.save(buf, np.array(json.dumps(meta)))
        z.writestr("meta.npy", buf.getvalue())
    with pytest.raises(ValueError, match="version 99 is not supported"):
        Database.load(tmp_path / "future.npz")
    # Object arrays (pickles) are never loaded.
    np.savez(tmp_path / "pickle.npz", meta=np.array([{"a": 1}], dtype=object), descriptors=np.zeros((1, 32), np.uint8),
             points_px=np.zeros((1, 2)), points_obj=np.zeros((1, 3)), view_index=np.zeros(1), T_cam_obj_views=np.zeros((1, 4, 4)),
             view_condition=np.zeros(1), view_yaw=np.zeros(1))
    with pytest.raises(ValueError, match="pickle.npz"):
        Database.load(tmp_path / "pickle.npz")


def test_blank_image_and_bad_input(databases):
    est = PoseEstimator(databases["drill"])
    K = databases["drill"].K
    r = est.estimate(np.full((CAM.height, CAM.width, 3), 128, np.uint8), K)
    assert not r.ok and r.status.name == "TOO_FEW_CORRESPONDENCES"
    assert np.all(np.isfinite(r.T_cam_obj))
    with pytest.raises(ValueError, match="K must be finite"):
        est.estimate(np.zeros((8, 8, 3), np.uint8), np.full((3, 3), np.nan))
    with pytest.raises(ValueError, match="uint8"):
        est.estimate(np.zeros((8, 8, 3), np.float32), K)
    with pytest.raises(ValueError, match="ratio"):
        MatchConfig(ratio=1.5)
    with pytest.raises(ValueError, match="num_features"):
        OrbConfig(num_features=0)
    with pytest.raises(ValueError, match="coarse_views"):
        EstimatorConfig(coarse_views=-1)


def test_full_database_matching_agrees_with_coarse_to_fine(databases):
    """The paper's way (match against every database descriptor) and ours find the same pose."""
    img, frame, T_cam_obj = _resting_view("watering_can", 0, 0.6, np.random.default_rng(4))
    for cfg in (EstimatorConfig(coarse_views=0), EstimatorConfig(coarse_views=3),
                EstimatorConfig(coarse_views=0, match=MatchConfig(method="bruteforce"))):
        est = PoseEstimator(databases["watering_can"], cfg).estimate(img, frame.K)
        assert est.ok
        assert np.degrees(float(geodesic_angle(est.R, T_cam_obj[:3, :3]))) < 3.0


@pytest.mark.parametrize("bits", [32, 64])
@pytest.mark.parametrize("seed", [0, 1])
def test_hamming_kernel_matches_opencv(seed, bits):
    import jax

    from jaxreorient._jax_setup import x64
    from jaxreorient.perception.features import descriptor_words, hamming_distances

    rng = np.random.default_rng(seed)
    a = rng.integers(0, 256, (37, 32), np.uint8)
    b = rng.integers(0, 256, (53, 32), np.uint8)
    b[:5] = a[:5]  # some identical descriptors (distance 0)
    b[5] = ~a[5]  # and one at the largest distance, 256
    with x64(bits == 64):  # uint64 words need JAX's x64 flag
        d = jax.jit(hamming_distances)(descriptor_words(a, bits), descriptor_words(b, bits).T.copy())
    assert d.dtype == np.int32
    ref = np.array([[cv2.norm(x, y, cv2.NORM_HAMMING) for y in b] for x in a])
    assert ref[5, 5] == 256
    np.testing.assert_array_equal(np.asarray(d), ref)
    with pytest.raises(ValueError, match=r"\(N, 32\) uint8"):
        descriptor_words(np.zeros((3, 16), np.uint8))
    with pytest.raises(ValueError, match="bits must be 32 or 64"):
        descriptor_words(a, 16)


@pytest.mark.parametrize("flags,xla_flags,machine,expected", [
    ("fpu avx2 avx512f avx512_vpopcntdq", "", "x86_64", 32),
    ("fpu avx2 avx512f avx512_vpopcntdq", "--xla_cpu_max_isa=AVX2", "x86_64", 64),
    ("fpu avx2 avx512f avx512_vpopcntdq", "--xla_cpu_max_isa=avx512", "x86_64", 32),
    ("fpu avx2", "", "x86_64", 64),
    ("fpu avx2", "", "aarch64", 32),
    (None, "", "x86_64", 32),  # flags unknown: the width measured with the instruction
])
def test_popcount_word_width_follows_the_cpu(monkeypatch, flags, xla_flags, machine, expected):
    from jaxreorient.perception import features

    monkeypatch.setattr(features, "_cpu_flags", lambda: set((flags or "").split()))
    monkeypatch.setattr(features.platform, "machine", lambda: machine)
    monkeypatch.setenv("XLA_FLAGS", xla_flags)
    features.popcount_word_bits.cache_clear()
    try:
        assert features.popcount_word_bits() == expected
    finally:
        features.popcount_word_bits.cache_clear()



@pytest.mark.parametrize("bits", [32, 64])
@pytest.mark.parametrize("seed,entries,queries", [(0, 64, 40), (1, 96, 7), (2, 32, 1)])
def test_running_two_minimum_matches_opencv_knn(seed, entries, queries, bits):
    """The matcher's blocked running minimum (first and second nearest, padding and ties) against
    OpenCV's brute-force 2-NN on the valid entries, with either word width."""
    import jax

    from jaxreorient._jax_setup import x64
    from jaxreorient.perception.estimator import _ROWS, _nearest
    from jaxreorient.perception.features import descriptor_words

    rng = np.random.default_rng(seed)
    db = rng.integers(0, 256, (entries, 32), np.uint8)
    db[1::7] = db[::7][: len(db[1::7])]  # duplicated entries: equal distances, the lower index first
    valid = rng.random(entries) > 0.2
    valid[:2] = True
    q = db[rng.integers(0, entries, queries)] ^ (rng.random((queries, 32)) < 0.05).astype(np.uint8)
    assert entries % _ROWS == 0
    stride, big = 1 << 7, np.int32(2**31 - 1)
    with x64(bits == 64):
        k1, k2 = jax.jit(lambda w, v, qt: _nearest(w, v, qt, stride, big, second=True))(
            descriptor_words(db, bits), valid, descriptor_words(q, bits).T.copy())
    assert k1.dtype == k2.dtype == np.int32
    k1, k2 = np.asarray(k1), np.asarray(k2)
    idx = np.flatnonzero(valid)
    for i, row in enumerate(cv2.BFMatcher(cv2.NORM_HAMMING).knnMatch(q, db[idx], k=2)):
        ref = sorted(int(m.distance) * stride + int(idx[m.trainIdx]) for m in row)
        # OpenCV orders equal distances arbitrarily: compare distances, and the index of the first
        # against the lowest index at that distance.
        assert [k1[i] // stride, k2[i] // stride] == [r // stride for r in ref]
        d = np.array([cv2.norm(q[i], db[j], cv2.NORM_HAMMING) for j in idx])
        assert k1[i] % stride == idx[np.flatnonzero(d == d.min())[0]]

@pytest.mark.parametrize("name,condition,yaw", [("drill", 0, 0.9), ("hammer", 1, -2.0)])
def test_texture_roi_holds_the_object_and_the_estimate_agrees_with_the_whole_image(databases, name, condition, yaw):
    from jaxreorient.perception.features import detect_orb, texture_roi

    img, frame, T_cam_obj = _resting_view(name, condition, yaw, np.random.default_rng(7), segmentation=True)
    gray = cv2.cvtColor(img, cv2.COLOR_RGB2GRAY)
    box = texture_roi(gray, margin_px=40)
    rows, cols = np.nonzero(frame.object_mask)
    assert box is not None
    assert box[0] <= cols.min() and box[1] <= rows.min() and box[2] > cols.max() and box[3] > rows.max()
    assert (box[2] - box[0]) * (box[3] - box[1]) < 0.75 * gray.size  # object and arm base at 448 px
    px, _ = detect_orb(gray, roi=box)
    assert len(px) > 100 and np.all((px >= box[:2]) & (px < box[2:]))
    errs = []
    for cfg in (EstimatorConfig(), EstimatorConfig(roi="none"), EstimatorConfig(roi="none", matcher="opencv")):
        est = PoseEstimator(databases[name], cfg).estimate(img, frame.K)
        assert est.ok
        errs.append(np.degrees(float(geodesic_angle(est.R, T_cam_obj[:3, :3]))))
    assert max(errs) < 3.0, errs
    # Blank and bad images.
    assert texture_roi(np.full((64, 64), 90, np.uint8)) is None
    with pytest.raises(ValueError, match="uint8"):
        texture_roi(np.zeros((64, 64), np.float32))
    with pytest.raises(ValueError, match="roi"):
        detect_orb(gray, roi=(10, 10, 5, 20))
    with pytest.raises(ValueError, match="scale must be an integer"):
        texture_roi(gray, scale=0)


@pytest.mark.parametrize("scale,shape", [(4, (448, 448)), (4, (333, 517)), (2, (200, 301)), (6, (480, 640))])
def test_texture_roi_boxes_a_textured_rectangle(scale, shape):
    """A textured rectangle on a plain image: the box holds it and lies within one block of its
    grid cells grown by the dilation's two, for scales shrunk by halvings, partly (6) and on odd sizes."""
    from jaxreorient.perception.features import texture_roi

    rng = np.random.default_rng(scale)
    H, W = shape
    img = np.full(shape, 120, np.uint8)
    y0, x0 = H // 4, W // 3
    img[y0:y0 + H // 3, x0:x0 + W // 4] = rng.integers(0, 256, (H // 3, W // 4), dtype=np.uint8)
    box = texture_roi(img, margin_px=0, scale=scale)
    b = 2 * scale
    assert box is not None
    # The textured rectangle, on the grid of 2 x scale blocks, grown by the dilation's 2 blocks.
    lo = np.array([x0 // b - 2, y0 // b - 2]).clip(0) * b
    hi = np.minimum(np.array([-(-(x0 + W // 4) // b) + 2, -(-(y0 + H // 3) // b) + 2]) * b, [W, H])
    assert np.all(np.abs(np.array(box[:2]) - lo) <= b) and np.all(np.abs(np.array(box[2:]) - hi) <= b), (box, lo, hi)
    assert box[0] <= x0 and box[1] <= y0 and box[2] >= x0 + W // 4 and box[3] >= y0 + H // 3


def test_jax_matcher_finds_the_opencv_matches(databases):
    """Brute-force Hamming in JAX and OpenCV's matcher give the same correspondences (ties aside)."""
    img, _, _ = _resting_view("watering_can", 0, 2.2, np.random.default_rng(3))
    db = databases["watering_can"]
    sets = {}
    for matcher in ("jax", "opencv"):
        for method, match in (("default", MatchConfig()), ("bruteforce", MatchConfig(method="bruteforce"))):
            est = PoseEstimator(db, EstimatorConfig(matcher=matcher, match=match, roi="none"))
            _, desc, _, _ = est._detect(img)
            q, d = est._match(desc)
            sets[matcher, method] = {(int(a), int(b)) for a, b in zip(q, d)}
    # Like for like: each match set of the JAX matcher against OpenCV's with the same MatchConfig
    # (the default's votes, and brute force), both non-trivial.
    for method in ("default", "bruteforce"):
        ours, theirs = sets["jax", method], sets["opencv", method]
        assert len(ours) >= 20 and len(theirs) >= 20, (method, len(ours), len(theirs))
        assert len(ours & theirs) >= 0.95 * max(len(ours), len(theirs)), method
    # Both word widths of the JAX matcher's popcounts give the very same matches.
    q32, d32 = PoseEstimator(db, EstimatorConfig(roi="none", match_word_bits=32))._match(desc)
    q64, d64 = PoseEstimator(db, EstimatorConfig(roi="none", match_word_bits=64))._match(desc)
    assert len(q32) >= 20
    np.testing.assert_array_equal(q32, q64)
    np.testing.assert_array_equal(d32, d64)
    with pytest.raises(ValueError, match="match_word_bits must be 0"):
        EstimatorConfig(match_word_bits=16)
    with pytest.raises(ValueError, match="matcher"):
        EstimatorConfig(matcher="faiss")
    with pytest.raises(ValueError, match="roi must be"):
        EstimatorConfig(roi="mask")


def test_single_program_ransac_and_second_attempts(databases):
    """``ransac_epnp(single_program=True)`` (the estimator's) equals the staged program (the same
    inliers; poses to float32 rounding, since the single program runs one problem unbatched and
    the staged one vmapped); a forced second attempt (more views, every descriptor voting) keeps
    a pose at least as well supported."""
    import jax

    from jaxreorient.perception.ransac import RansacConfig, ransac_epnp

    img, frame, T_cam_obj = _resting_view("drill", 1, 1.3, np.random.default_rng(5))
    est = PoseEstimator(databases["drill"])
    px, obj, mask, *_ = est.correspondences(img)
    key = jax.random.key(3)
    staged = ransac_epnp(obj, px, frame.K, key, RansacConfig(), mask=mask)
    single = ransac_epnp(obj, px, frame.K, key, RansacConfig(), mask=mask, single_program=True)
    np.testing.assert_allclose(np.asarray(single.R), np.asarray(staged.R), atol=1e-5)
    # A few float32 ulps of 0.8 m: the refit's sums round in another order on another CPU (3 um with
    # AVX-512, under 1 um without).
    np.testing.assert_allclose(np.asarray(single.t), np.asarray(staged.t), atol=1e-5)
    np.testing.assert_array_equal(np.asarray(single.inliers), np.asarray(staged.inliers))
    assert int(single.status) == int(staged.status) == 0
    first = est.estimate(img, frame.K, key=key)
    forced = PoseEstimator(databases["drill"], EstimatorConfig(retry_min_inliers=10**6)).estimate(img, frame.K, key=key)
    assert first.ok and forced.ok and forced.num_inliers >= first.num_inliers
    assert forced.timings_ms["match"] > 0 and set(forced.timings_ms) == {"orb", "match", "ransac", "total"}
    for r in (first, forced):
        assert np.degrees(float(geodesic_angle(r.R, T_cam_obj[:3, :3]))) < 3.0
    with pytest.raises(ValueError, match="vote_stride"):
        EstimatorConfig(vote_stride=0)
    with pytest.raises(ValueError, match="retry_min_inliers"):
        EstimatorConfig(retry_min_inliers=-1)
