"""MV-YCB SymMovCam as a training source: YCB-Video model points, scenes as TrainScenes, and the
ADD(-S) evaluation of detections (perfect ones score 100, a missed instance is a failure)."""
import numpy as np
import pytest

pytest.importorskip("yaml")

from test_data_mvycb import OBJECTS, write_symmovcam  # noqa: E402

from sdt6d_warp.train.config import DataConfig  # noqa: E402
from sdt6d_warp.train.mvycb import MvYcbScenes, add_family_of_detections, load_models, objects_from_models  # noqa: E402


def write_models(models_dir, rng):
    clouds = {}
    for obj_id, name in ((1, "002_master_chef_can"), (2, "003_cracker_box"), (3, "024_bowl")):
        pts = rng.uniform(-0.03, 0.03, (200, 3)) + [0.01 * obj_id, 0, 0]
        (models_dir / name).mkdir(parents=True)
        np.savetxt(models_dir / name / "points.xyz", pts, fmt="%.6f")
        clouds[obj_id] = np.round(pts, 6)
    return clouds


def test_scenes_models_and_add_family(tmp_path):
    root = tmp_path / "symmovcam"
    root.mkdir()
    write_symmovcam(root)
    clouds = write_models(tmp_path / "models", np.random.default_rng(0))
    models = load_models(root, tmp_path / "models")
    assert sorted(models) == [1, 2, 3]
    np.testing.assert_allclose(models[2], clouds[2])
    objects = objects_from_models(models, surface_count=128, rot_count=16)
    # bounding-box centre and convex-hull diameter of the cloud, by brute force
    lo, hi = clouds[1].min(0), clouds[1].max(0)
    np.testing.assert_allclose(objects.centres[0].numpy(), (lo + hi) / 2, atol=1e-6)
    d = np.sqrt(((clouds[1][:, None] - clouds[1][None]) ** 2).sum(-1)).max()
    assert float(objects.diameters[0]) == pytest.approx(d, rel=1e-6)

    cfg = DataConfig(source="mvycb", root=str(root), models_dir=str(tmp_path / "models"), frames=[50, 51],
                     train_split="val", val_split="val")
    scenes = MvYcbScenes(cfg, "val", objects)
    scene = scenes[0]
    assert scene.sample.num_views == 2
    want = sorted(obj for obj, _ in OBJECTS.values())
    assert sorted(scene.sample.obj_ids.tolist()) == want
    np.testing.assert_array_equal(objects.class_of(scene.sample.obj_ids), scene.classes)

    perfect = {"obj_ids": scene.sample.obj_ids, "scores": np.ones(len(want)), "poses": scene.sample.poses_m2w}
    scores = add_family_of_detections([scene.sample], [perfect], models)
    assert scores["ALL"]["ADD-S_AUC"] == pytest.approx(100.0) and scores["ALL"]["count"] == len(want)
    # a lower-scored wrong estimate of the same class is ignored; a missed class is a failure
    wrong = scene.sample.poses_m2w[:1].copy()
    wrong[0, :3, 3] += 0.05
    dets = {"obj_ids": np.concatenate([scene.sample.obj_ids[:1], scene.sample.obj_ids[:1]]),
            "scores": np.array([1.0, 0.5]), "poses": np.concatenate([scene.sample.poses_m2w[:1], wrong])}
    scores = add_family_of_detections([scene.sample], [dets], models)
    assert scores["ALL"]["ADD-S_<2cm"] == pytest.approx(100.0 / len(want))


def test_eval_command_scores_an_mvycb_csv(tmp_path, capsys):
    import json

    from sdt6d_warp.commands import main
    from sdt6d_warp.data.mvycb import MvYcbDataset
    from sdt6d_warp.metrics.results_io import PoseEstimate, write_bop_results

    root = tmp_path / "symmovcam"
    root.mkdir()
    write_symmovcam(root)
    write_models(tmp_path / "models", np.random.default_rng(1))
    sample = MvYcbDataset(root, split="val", frames=[50, 51])[0]
    T = sample.T_w2c[sample.reference_view] @ sample.poses_m2w
    # the first object exactly, the second 10 cm off (beyond its 6 cm cloud): ADD-S < 2 cm for one of the two
    est = []
    for g, obj_id in enumerate(sample.obj_ids):
        t = T[g, :3, 3] + (0 if g == 0 else np.array([0.1, 0, 0]))
        est.append(PoseEstimate(sample.scene_id, sample.image_ids[0], int(obj_id), 0.9, T[g, :3, :3], t, 0.1))
    write_bop_results(tmp_path / "res.csv", est)
    rc = main(["eval", "--dataset", str(root), "--results", str(tmp_path / "res.csv"), "--models-dir",
               str(tmp_path / "models"), "--split", "val", "--frames", "50", "51"])
    assert rc == 0
    assert "ADD-S AUC" in capsys.readouterr().out
    scores = json.loads((tmp_path / "res_scores.json").read_text())
    assert scores["ALL"]["ADD-S_<2cm"] == pytest.approx(50.0) and scores["num_scenes"] == 1


def test_train_predict_eval_on_an_mvycb_folder(tmp_path):
    # the whole path on MV-YCB: train a few steps, predict the CSV, score the ADD(-S) family
    from sdt6d_warp.commands import main
    from sdt6d_warp.metrics.results_io import read_bop_results

    root = tmp_path / "symmovcam"
    root.mkdir()
    write_symmovcam(root)
    models = tmp_path / "models"
    write_models(models, np.random.default_rng(2))
    sets = [f"data.root={root}", f"data.models_dir={models}", "data.source=mvycb", "data.frames=[50, 51]",
            "data.train_split=val", "data.val_split=val", "data.val_scenes=1", "model.num_classes=3",
            "data.parts=null", "train.epochs=2", "train.steps_per_epoch=2", "decode.vote_tau=0.0"]
    argv = ["train", "--config", "tiny.yaml", "--out", str(tmp_path / "run"), "--no-progress"]
    for item in sets:
        argv += ["--set", item]
    assert main(argv) == 0
    csv = tmp_path / "res.csv"
    assert main(["predict", "--checkpoint", str(tmp_path / "run" / "last.pt"), "--dataset", str(root),
                 "--split", "val", "--out", str(csv), "--no-progress"]) == 0
    for e in read_bop_results(csv):
        assert e.obj_id in (1, 2, 3) and e.time >= 0
    assert main(["eval", "--dataset", str(root), "--results", str(csv), "--models-dir", str(models),
                 "--split", "val", "--frames", "50", "51"]) == 0
