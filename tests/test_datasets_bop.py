"""BOP-format data the tests write themselves (the juice box rendered at known poses, 320 px, a PLY
model in mm in a frame that is not the object frame): build a database from it, estimate on
held-out views, read the results CSV back; the BOP metrics against hand-computed cases; bad
input (a missing file, a non-finite K, a non-rigid pose, a mask of the wrong size, an empty
split) as one clear error naming the file and the entry (issue 16)."""

from __future__ import annotations

import json
import shutil

import cv2
import numpy as np
import pytest

from experiments.cli import main
from jaxreorient.datasets import (
    bop_images,
    load_bop_model,
    mspd,
    mssd,
    read_bop_results,
    read_views_file,
    symmetry_transforms,
)
from jaxreorient.datasets.metrics import average_recall, recalls, rotation_error_deg
from jaxreorient.perception.database import Database
from sim import CameraConfig
from sim.bop_export import write_bop_dataset
from sim.objects import make_object

SIZE = 320


@pytest.fixture(scope="module")
def bop_set(tmp_path_factory):
    """A BOP-layout folder: train (every resting pose, 30 deg of yaw apart) and test (4 held-out yaws)."""
    root = tmp_path_factory.mktemp("bop") / "jb"
    obj = make_object("juice_box")
    spec = obj.spec
    train = [spec.resting_pose(m, yaw=np.deg2rad(y)) for m in range(len(spec.standing_names)) for y in range(0, 360, 30)]
    test = [spec.resting_pose(0, yaw=np.deg2rad(y)) for y in (15.0, 110.0, 200.0, 285.0)]
    T_model_obj = write_bop_dataset(root, obj, {"train": train, "test": test},
                                    camera=CameraConfig(width=SIZE, height=SIZE))
    return root, T_model_obj


@pytest.fixture(scope="module")
def bop_db(bop_set, tmp_path_factory):
    root, _ = bop_set
    out = tmp_path_factory.mktemp("db") / "juice.db"  # no .npz: written exactly there
    assert main(["build-db", "--bop", str(root), "--scene", "1", "--obj", "1", "--out", str(out),
                 "--backproject", "mesh"]) == 0
    assert out.is_file() and not out.with_suffix(".db.npz").exists()
    return out


def test_build_records_the_model_frame(bop_set, bop_db):
    db = Database.load(bop_db)
    assert db.backproject == "mesh" and len(db) > 1000
    assert db.params["bop"]["obj_id"] == 1
    # The database's views, taken back to the model frame, are the ground truth of scene_gt.json.
    gt = json.loads((bop_set[0] / "train" / "000001" / "scene_gt.json").read_text())
    T = db.T_cam_obj_views[0] @ db.T_obj_model
    np.testing.assert_allclose(T[:3, :3].reshape(-1), gt["0"][0]["cam_R_m2c"], atol=1e-6)
    np.testing.assert_allclose(1000 * T[:3, 3], gt["0"][0]["cam_t_m2c"], atol=1e-3)
    # The derived object frame: origin at the box's lowest corner (every model point in [0, size]).
    pts = db.spec.bbox_size
    model = load_bop_model(bop_set[0], 1)
    import trimesh

    v = np.asarray(trimesh.load(str(model.path), force="mesh", process=False).vertices) * 1e-3
    v_obj = v @ db.T_obj_model[:3, :3].T + db.T_obj_model[:3, 3]
    assert v_obj.min() > -1e-6 and np.all(v_obj.max(0) < pts + 1e-6)


def test_eval_bop_csv_round_trip(bop_set, bop_db, tmp_path, capsys):
    root, _ = bop_set
    out, js = tmp_path / "results.csv", tmp_path / "summary.json"
    assert main(["eval-bop", str(root), "--obj", "1", "--db", str(bop_db), "--out", str(out),
                 "--json", str(js)]) == 0
    text = capsys.readouterr().out
    assert "AR_MSSD" in text and "AR_MSPD" in text
    rows = read_bop_results(out)
    gt = json.loads((root / "test" / "000001" / "scene_gt.json").read_text())
    assert len(rows) == 4
    errors_deg = []
    for r in rows:
        R, t = r["R"], r["t_mm"]
        np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-6)
        assert np.linalg.det(R) > 0
        g = gt[str(r["im_id"])][0]
        R_gt, t_gt = np.reshape(g["cam_R_m2c"], (3, 3)), np.asarray(g["cam_t_m2c"])
        assert 300 < t[2] < 2000  # millimetres
        errors_deg.append(rotation_error_deg(R, R_gt))
        assert errors_deg[-1] < 5.0
        assert np.linalg.norm(t - t_gt) < 15.0
        assert r["obj_id"] == 1 and r["scene_id"] == 1 and r["time"] > 0
    assert np.median(errors_deg) < 2.5
    s = json.loads(js.read_text())
    assert s["poses"] == 4 and s["ar_mssd"] > 0.7 and s["ar_mspd"] > 0.7


# ---- metrics against hand-computed cases -----------------------------------------------------------
PTS = np.array([[0.0, 0.0, 0.0], [10.0, 0.0, 0.0], [0.0, 20.0, 0.0], [0.0, 0.0, 30.0]])


def test_mssd_mspd_hand_cases():
    K = np.array([[100.0, 0, 50], [0, 100.0, 50], [0, 0, 1]])
    I, t = np.eye(3), np.array([0.0, 0.0, 1000.0])
    syms = symmetry_transforms({})
    assert syms.shape == (1, 4, 4)
    # A pure shift: every point moves by it.
    assert mssd(I, t + [3.0, 4.0, 0.0], I, t, PTS, syms) == pytest.approx(5.0)
    # Turned 180 deg about z: the farthest point (0, 20, 0) moves 40.
    Rz = np.diag([-1.0, -1.0, 1.0])
    assert mssd(Rz, t, I, t, PTS, syms) == pytest.approx(40.0)
    # ... unless that turn is a symmetry of the object.
    sym = np.eye(4)
    sym[:3, :3] = Rz
    assert mssd(Rz, t, I, t, PTS, symmetry_transforms({"symmetries_discrete": [sym.reshape(-1).tolist()]})) == 0.0
    # A shift of 5 mm across the axis at 1000 mm: 100 px * 5 / 1000 = 0.5 px for points at z 1000;
    # the point at z 1030 moves 100 * 5 / 1030.
    assert mspd(I, t + [5.0, 0, 0], I, t, K, PTS, syms) == pytest.approx(0.5)


def test_continuous_symmetry_discretisation():
    syms = symmetry_transforms({"symmetries_continuous": [{"axis": [0, 0, 1], "offset": [0, 0, 0]}]})
    assert len(syms) == int(np.ceil(np.pi / 0.01))  # the toolkit's step count
    R_turned = syms[7, :3, :3]
    t = np.array([0.0, 0.0, 500.0])
    assert mssd(R_turned, t, np.eye(3), t, PTS, syms) == pytest.approx(0.0, abs=1e-9)
    for s in syms:
        np.testing.assert_allclose(s[:3, :3] @ s[:3, :3].T, np.eye(3), atol=1e-12)


def test_recall_thresholds():
    th = np.arange(0.05, 0.51, 0.05)
    # 0.05 is not below 0.05 (strict), inf is an image without a pose.
    np.testing.assert_allclose(recalls([0.05, 0.12, np.inf], th)[:3], [0.0, 1 / 3, 2 / 3])
    assert average_recall([0.0, np.nan], th) == pytest.approx(0.5)


# ---- bad input: one line naming the file and the entry ----------------------------------------------
@pytest.fixture()
def broken(bop_set, tmp_path):
    root = tmp_path / "jb"
    shutil.copytree(bop_set[0], root)
    return root


def _edit_json(path, fn):
    d = json.loads(path.read_text())
    fn(d)
    path.write_text(json.dumps(d))


def _bad(root, match, capsys, *extra):
    rc = main(["build-db", "--bop", str(root), "--scene", "1", "--obj", "1", "--out", str(root / "db.npz"), *extra])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and len(err.splitlines()) == 1, err
    assert match in err, err
    assert not (root / "db.npz").exists()


def test_missing_image(broken, capsys):
    (broken / "train" / "000001" / "rgb" / "000003.png").unlink()
    _bad(broken, "image 3 is missing", capsys)


def test_non_finite_K(broken, capsys):
    _edit_json(broken / "train" / "000001" / "scene_camera.json", lambda d: d["2"].update(cam_K=[float("nan")] * 9))
    _bad(broken, "scene_camera.json: image 2: K is not finite", capsys)


def test_non_rigid_pose(broken, capsys):
    def scale(d):
        d["4"][0]["cam_R_m2c"] = (2 * np.asarray(d["4"][0]["cam_R_m2c"])).tolist()
    _edit_json(broken / "train" / "000001" / "scene_gt.json", scale)
    _bad(broken, "scene_gt.json: image 4, entry 0: T_cam_obj", capsys)


def test_mask_of_wrong_size(broken, capsys):
    cv2.imwrite(str(broken / "train" / "000001" / "mask_visib" / "000005_000000.png"), np.zeros((10, 12), np.uint8))
    _bad(broken, "image 5: mask", capsys)


def test_empty_split(broken, capsys):
    _edit_json(broken / "train" / "000001" / "scene_gt.json", lambda d: [v[0].update(obj_id=7) for v in d.values()])
    _bad(broken, "no image of object 1", capsys)


def test_views_file(bop_set, tmp_path, capsys):
    """A views file of photos with known poses in the project's object frame (no masks: features
    inside the projected box), built with the box back-projection; bad entries name their index."""
    root, T_model_obj = bop_set
    imgs = bop_images(root, "train", 1, 1)
    views = [{"image": str(i.entry.image), "K": [i.entry.K[0, 0], i.entry.K[1, 1], i.entry.K[0, 2], i.entry.K[1, 2]],
              "T_cam_obj": (i.entry.T_cam_frame @ T_model_obj).tolist()} for i in imgs]
    vf = tmp_path / "views.json"
    vf.write_text(json.dumps({"format": "jaxreorient.views", "format_version": 1, "object": "juice_box",
                              "views": views}))
    out = tmp_path / "v.npz"
    assert main(["build-db", "--views", str(vf), "--out", str(out)]) == 0
    assert str(out) in capsys.readouterr().out
    db = Database.load(out, expected_object="juice_box")
    assert len(db.T_cam_obj_views) == len(imgs) and len(db) > 500
    # The views' poses are the ground truth taken into the object frame.
    np.testing.assert_allclose(db.T_cam_obj_views[1], imgs[1].entry.T_cam_frame @ T_model_obj, atol=1e-9)
    from jaxreorient.datasets.views import read_rgb
    from jaxreorient.perception.estimator import PoseEstimator

    e = imgs[1].entry
    r = PoseEstimator(db).estimate(read_rgb(e.image, ""), e.K)
    assert r.ok and rotation_error_deg(r.R, (e.T_cam_frame @ T_model_obj)[:3, :3]) < 5.0
    views[2]["K"] = [1.0, float("inf"), 2.0, 3.0]
    views[3]["T_cam_obj"] = np.diag([1.0, 1.0, 2.0, 1.0]).tolist()
    for bad, match in ((views[:3], "views[2]: K is not finite"), (views[3:], "views[0]: T_cam_obj")):
        vf.write_text(json.dumps({"format": "jaxreorient.views", "format_version": 1, "object": "juice_box",
                                  "views": bad}))
        with pytest.raises(ValueError, match=match.replace("[", r"\[").replace("]", r"\]")):
            read_views_file(vf)


# ---- --db FILE on the commands -----------------------------------------------------------------------
def test_db_file_checks(bop_db, tmp_path, capsys):
    """A database for another object, a corrupt file or one of another size: one line, exit 2."""
    corrupt = tmp_path / "bad.npz"
    corrupt.write_bytes(b"PK\x03\x04 not really")
    for argv, match in (
            (["plan", "--db", str(corrupt), "--rpy-deg", "0,0,30"], "truncated or corrupted database file"),
            (["table2", "--db", str(tmp_path / "none.npz")], "no such database file"),
            (["demo", "--db", str(bop_db), "--out", str(tmp_path / "demo")], "database is for object")):
        rc = main(argv)
        err = capsys.readouterr().err.strip().splitlines()
        assert rc == 2 and len(err) == 1 and match in err[0], (argv, err)


# ---- the real camera path ----------------------------------------------------------------------------
def test_estimate_image_and_video(bop_set, bop_db, tmp_path, capsys):
    root, _ = bop_set
    test = bop_images(root, "test", 1, 1)
    e = test[0].entry
    K = ",".join(f"{v:.6f}" for v in (e.K[0, 0], e.K[1, 1], e.K[0, 2], e.K[1, 2]))
    out = tmp_path / "drawn.png"
    assert main(["estimate", "--db", str(bop_db), "--image", str(e.image), "--K", K, "--out", str(out)]) == 0
    text = capsys.readouterr().out
    assert "(roll, pitch, yaw) from nominal" in text and "T_cam_model" in text
    drawn = cv2.imread(str(out))
    assert drawn.shape == (SIZE, SIZE, 3) and np.abs(drawn.astype(int) - cv2.imread(str(e.image))).max() > 100
    # A video of the test images, frame by frame.
    video = tmp_path / "clip.mp4"
    w = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*"mp4v"), 5.0, (SIZE, SIZE))
    for im in test:
        w.write(cv2.imread(str(im.entry.image)))
    w.release()
    assert main(["estimate", "--db", str(bop_db), "--video", str(video), "--K", K, "--out", str(tmp_path / "o.mp4")]) == 0
    assert "4 frames" in capsys.readouterr().out and (tmp_path / "o.mp4").stat().st_size > 0
    assert main(["estimate", "--db", str(bop_db), "--image", str(e.image), "--K", "1,2,3"]) == 2
    assert "--K expects 4 numbers" in capsys.readouterr().err


def test_recorded_world(bop_set):
    from jaxreorient.datasets.recorded import RecordedWorld, RecordedWorldCannotExecute
    root, _ = bop_set
    test = bop_images(root, "test", 1, 1)
    world = RecordedWorld(test[0].entry.K, images=[t.entry.image for t in test])
    assert not hasattr(world, "object_pose")  # no ground truth: the loop's metrics leave it out
    frames = [world.render() for _ in test]
    assert [f.rgb.shape for f in frames] == [(SIZE, SIZE, 3)] * len(test)
    np.testing.assert_array_equal(frames[1].rgb, cv2.cvtColor(cv2.imread(str(test[1].entry.image)), cv2.COLOR_BGR2RGB))
    with pytest.raises(StopIteration):
        world.render()
    with pytest.raises(RecordedWorldCannotExecute, match="cannot execute motions"):
        world.execute(None, None)


def test_without_masks_the_model_is_projected(broken, capsys):
    """No mask_visib/: the features come from inside the model's silhouette at the ground-truth pose,
    which covers what the renderer drew (IoU against the rendered masks the set was written with)."""
    from jaxreorient.datasets import model_frame
    from jaxreorient.datasets.views import read_mask, silhouette_mask

    model = model_frame(load_bop_model(broken, 1).path, "m", unit_m=1e-3)
    for im in bop_images(broken, "train", 1, 1)[::6]:
        e = im.entry
        drawn = read_mask(e.mask, (SIZE, SIZE), e.source)
        projected = silhouette_mask(model.triangles_model, e.K, e.T_cam_frame, (SIZE, SIZE))
        assert (drawn & projected).sum() / (drawn | projected).sum() > 0.9
    shutil.rmtree(broken / "train" / "000001" / "mask_visib")
    out = broken / "nomask.npz"
    assert main(["build-db", "--bop", str(broken), "--scene", "1", "--obj", "1", "--out", str(out)]) == 0
    assert len(Database.load(out)) > 1000


def test_build_db_out_and_table1_db(tmp_path, capsys):
    """build-db writes exactly --out and says so; table1 --db runs on that file (no database built)."""
    out = tmp_path / "jb.database"
    assert main(["build-db", "juice_box", "--size", "160", "--yaw-step-deg", "180", "--out", str(out)]) == 0
    assert f"-> {out}" in capsys.readouterr().out and out.is_file()
    n = len(Database.load(out))
    js = tmp_path / "t1.json"
    rc = main(["table1", "--db", str(out), "--size", "160", "--trials", "1", "--json", str(js)])
    assert rc in (0, 1)  # 1: nothing found at 160 px is a result, not an error
    res = json.loads(js.read_text())
    assert list(res["methods"]) == ["bbox"] and res["methods"]["bbox"]["objects"]["juice_box"]["database_entries"] == n
    assert main(["table1", "--db", str(out), "--size", "320", "--trials", "1"]) == 2
    assert "pass --size 160" in capsys.readouterr().err


def test_eval_skips_scenes_without_the_object(broken, bop_db, tmp_path, capsys):
    scene2 = broken / "test" / "000002"
    shutil.copytree(broken / "test" / "000001", scene2)
    _edit_json(scene2 / "scene_gt.json", lambda d: [v[0].update(obj_id=7) for v in d.values()])
    out = tmp_path / "r.csv"
    assert main(["eval-bop", str(broken), "--obj", "1", "--db", str(bop_db), "--out", str(out)]) == 0
    assert {r["scene_id"] for r in read_bop_results(out)} == {1}
    # Named with --scenes, a scene without the object is an error.
    assert main(["eval-bop", str(broken), "--obj", "1", "--db", str(bop_db), "--out", str(out), "--scenes", "2"]) == 2
    assert "no image of object 1" in capsys.readouterr().err
