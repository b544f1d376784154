"""Every command refuses a user's mistake the same way: exit status 2, one line `sdt6d COMMAND:
...` on stderr naming the argument or the file, no traceback, and nothing written or changed.

One table of bad inputs across synth, fuse, train, predict, eval and demo, each run in-process
(sdt6d_warp.commands.main) on a one-scene dataset of tiny.yaml's rig and checkpoints of tiny.yaml's
untrained network. Every case snapshots the fixture folder and its own folder before and after:
an output created, removed or touched fails it. The cases that need CUDA to be absent skip where
there is a GPU. What the rules keep when work has begun is tested beside: tests/test_commands.py.
"""
import json
import shutil
from pathlib import Path

import pytest
import torch

from conftest import cuda_available
from sdt6d_warp.commands import main
from sdt6d_warp.data.parts import PartLibrary
from sdt6d_warp.data.synth import CameraRig, SceneGenerator, write_bop_dataset
from sdt6d_warp.metrics.results_io import PoseEstimate, write_bop_results
from sdt6d_warp.model.sdt6d import SDT6D
from sdt6d_warp.train.checkpoint import save_checkpoint
from sdt6d_warp.train.config import load_config

NO_CUDA = pytest.mark.skipif(cuda_available() or torch.cuda.is_available(), reason="a CUDA device is present")


def tiny_checkpoint(path: Path, overrides=()) -> dict:
    """An export-style checkpoint (model weights and config) of tiny.yaml's untrained network."""
    config = load_config("tiny.yaml", list(overrides))
    state = {"model": SDT6D(config.model).state_dict(), "config": config.to_dict(), "global_step": 0}
    save_checkpoint(path, state)
    return state


def copy_with_depth_scale(src: Path, dst: Path, scale) -> None:
    shutil.copytree(src, dst)
    path = dst / "test" / "000000" / "scene_camera_cam0.json"
    cams = json.loads(path.read_text())
    cams["0"]["depth_scale"] = scale
    path.write_text(json.dumps(cams))


@pytest.fixture(scope="module")
def world(tmp_path_factory) -> Path:
    """The shared inputs of the table; no case may change anything under this folder."""
    w = tmp_path_factory.mktemp("commands")
    data = load_config("tiny.yaml").data
    gen = SceneGenerator(library=PartLibrary(data.parts), rig=CameraRig(num_cameras=2, image_sizes=((96, 80),)),
                         num_objects=2, samples_per_part=256)
    write_bop_dataset(gen, w / "ds", 1, seed=5, split="test", contact_sheet=False)
    state = tiny_checkpoint(w / "ckpt.pt")
    tiny_checkpoint(w / "other_parts.pt", ["data.parts=[u_bolt, elbow_fitting]", "model.num_classes=2"])
    tiny_checkpoint(w / "bop_elsewhere.pt", ["data.source=bop", "data.root=/nonexistent/train",
                                             "data.obj_ids=[1, 4, 5, 7]", "model.num_classes=4"])
    torch.save(torch.zeros(3), w / "tensor.pt")
    (w / "notes.pt").write_text("these are my notes, not a checkpoint\n")
    torch.save({"model": state["model"]}, w / "no_config.pt")
    torch.save({**state, "model": {k: v for k, v in list(state["model"].items())[3:]}}, w / "missing_weights.pt")
    copy_with_depth_scale(w / "ds", w / "ds_nan", float("nan"))
    copy_with_depth_scale(w / "ds", w / "ds_zero", 0)
    copy_with_depth_scale(w / "ds", w / "ds_negative", -1.0)
    shutil.copytree(w / "ds", w / "ds_other_models")  # the same ids, other models
    info_path = w / "ds_other_models" / "models" / "models_info.json"
    info = json.loads(info_path.read_text())
    for entry in info.values():
        entry["diameter"] *= 1.5
    info_path.write_text(json.dumps(info))
    (w / "run" / "tb").mkdir(parents=True)  # an earlier run
    shutil.copy(w / "ckpt.pt", w / "run" / "last.pt")
    (w / "run" / "config.yaml").write_text("model: {}\n")
    (w / "bop.yaml").write_text("data:\n  source: bop\n  root: /nonexistent/ipd\n")
    (w / "foreign").mkdir()
    (w / "foreign" / "holiday.jpg").write_bytes(b"\xff\xd8")
    (w / "demo_earlier").mkdir()
    (w / "demo_earlier" / "results.csv").write_text("scene_id,im_id,obj_id,score,R,t,time\n")
    (w / "a_file").write_text("a file where a folder belongs\n")
    for name in ("existing.ply", "existing.csv", "existing.json"):
        (w / name).write_text("an earlier output\n")
    pose = dict(score=0.5, R=[[1, 0, 0], [0, 1, 0], [0, 0, 1]], t=[0.0, 0.0, 0.5])
    write_bop_results(w / "good.csv", [PoseEstimate(0, 0, 4, **pose)])
    write_bop_results(w / "unknown_scene.csv", [PoseEstimate(0, 0, 4, **pose), PoseEstimate(7, 0, 4, **pose)])
    write_bop_results(w / "unknown_object.csv", [PoseEstimate(0, 0, 99, **pose)])
    (w / "short_row.csv").write_text("scene_id,im_id,obj_id,score,R,t,time\n0,0,4,1.0,1 0 0 0 1 0 0 0 1,0 0 500\n")
    return w


def with_out(extra, default):
    """The extra arguments, and --out `default` unless they name an --out."""
    return list(extra) if "--out" in extra else [*extra, "--out", default]


def synth(w, tmp, *extra):
    return ["synth", "--scenes", "1", "--no-progress", *with_out(extra, tmp / "new")]


def fuse(w, tmp, *extra, dataset=None):
    return ["fuse", "--dataset", dataset or w / "ds", "--scene", "0", "--voxel-size", "0.004",
            *with_out(extra, tmp / "fused.ply")]


def train(w, tmp, *extra):
    return ["train", "--config", "tiny.yaml", "--no-progress", *with_out(extra, tmp / "run")]


def predict(w, tmp, *extra, checkpoint=None, dataset=None):
    return ["predict", "--checkpoint", checkpoint or w / "ckpt.pt", "--dataset", dataset or w / "ds",
            "--no-progress", *with_out(extra, tmp / "results.csv")]


def evaluate(w, tmp, *extra, results=None, dataset=None):
    return ["eval", "--dataset", dataset or w / "ds", "--results", results or w / "good.csv",
            *with_out(extra, tmp / "scores.json")]


def demo(w, tmp, *extra, checkpoint=None):
    return ["demo", "--checkpoint", checkpoint or w / "ckpt.pt", "--scenes", "1", "--no-progress",
            *with_out(extra, tmp / "demo")]


# (case id, argv of (world, the case's folder), what the one line must name)
CASES = [
    # synth
    ("synth-objects-0", lambda w, t: synth(w, t, "--objects", "0"), "--objects"),
    ("synth-objects-min-above-max", lambda w, t: synth(w, t, "--objects", "5", "2"), "--objects"),
    ("synth-objects-three-values", lambda w, t: synth(w, t, "--objects", "1", "2", "3"), "--objects"),
    ("synth-cameras-0", lambda w, t: synth(w, t, "--cameras", "0"), "--cameras"),
    ("synth-scenes-0", lambda w, t: ["synth", "--out", t / "new", "--scenes", "0"], "--scenes"),
    ("synth-scenes-not-a-number", lambda w, t: ["synth", "--out", t / "new", "--scenes", "many"], "--scenes"),
    ("synth-image-size-tiny", lambda w, t: synth(w, t, "--image-size", "4", "4"), "--image-size"),
    ("synth-unknown-part", lambda w, t: synth(w, t, "--parts", "hex_nut", "hex_nutt"), "hex_nutt"),
    ("synth-out-is-a-file", lambda w, t: ["synth", "--out", w / "a_file"], "a_file"),
    ("synth-out-holds-other-files", lambda w, t: ["synth", "--out", w / "foreign"], "did not write"),
    ("synth-out-holds-a-dataset", lambda w, t: ["synth", "--out", w / "ds", "--scenes", "1"], "--overwrite"),
    ("synth-overwrite-other-files", lambda w, t: ["synth", "--out", w / "foreign", "--overwrite"], "did not write"),
    ("synth-split-path", lambda w, t: synth(w, t, "--split", "../up"), "--split"),
    ("synth-like-missing", lambda w, t: synth(w, t, "--like", t / "absent.yaml"), "absent.yaml"),
    ("synth-like-text-as-checkpoint", lambda w, t: synth(w, t, "--like", w / "notes.pt"), "notes.pt"),
    ("synth-like-bop-config", lambda w, t: synth(w, t, "--like", w / "bop.yaml"), "'bop'"),
    pytest.param("synth-cuda-without-gpu", lambda w, t: synth(w, t, "--device", "cuda"), "cuda", marks=NO_CUDA),
    # fuse
    ("fuse-voxel-size-0", lambda w, t: fuse(w, t, "--voxel-size", "0"), "--voxel-size"),
    ("fuse-depth-max-negative", lambda w, t: fuse(w, t, "--depth-max", "-1"), "--depth-max"),
    ("fuse-out-suffix", lambda w, t: fuse(w, t, "--out", t / "fused.txt"), ".ply or .npz"),
    ("fuse-out-exists", lambda w, t: fuse(w, t, "--out", w / "existing.ply"), "--overwrite"),
    ("fuse-out-is-a-folder", lambda w, t: fuse(w, t, "--out", t / "folder.ply"), "is a folder"),
    ("fuse-split-missing", lambda w, t: fuse(w, t, "--split", "val"), "--split val"),
    ("fuse-scene-missing", lambda w, t: fuse(w, t, "--scene", "9"), "--scene 9"),
    ("fuse-depth-scale-nan", lambda w, t: fuse(w, t, dataset=w / "ds_nan"), "scene_camera_cam0.json image 0"),
    ("fuse-depth-scale-negative", lambda w, t: fuse(w, t, dataset=w / "ds_negative"), "depth_scale"),
    pytest.param("fuse-cuda-without-gpu", lambda w, t: fuse(w, t, "--device", "cuda:0"), "cuda:0", marks=NO_CUDA),
    # train
    ("train-config-missing", lambda w, t: ["train", "--config", t / "absent.yaml", "--out", t / "run"], "absent.yaml"),
    ("train-heads-too-many", lambda w, t: train(w, t, "--set", "model.attn_heads=8"), "attn_heads"),
    ("train-num-classes-vs-parts", lambda w, t: train(w, t, "--set", "model.num_classes=5"), "num_classes"),
    ("train-unknown-part", lambda w, t: train(w, t, "--set", "data.parts=[hex_nut, nut]"), "'nut'"),
    ("train-bop-root-missing", lambda w, t: train(w, t, "--config", w / "bop.yaml"), "/nonexistent/ipd"),
    ("train-bop-split-missing", lambda w, t: train(w, t, "--set", "data.source=bop", "--set", f"data.root={w / 'ds'}",
                                                   "--set", "data.train_split=train_pbr"), "train_pbr"),
    ("train-out-is-a-file", lambda w, t: train(w, t, "--out", w / "a_file"), "a_file"),
    ("train-out-holds-a-run", lambda w, t: train(w, t, "--out", w / "run"), "--resume"),
    ("train-overwrite-the-resumed", lambda w, t: train(w, t, "--out", w / "run", "--resume", w / "run" / "last.pt",
                                                       "--overwrite"), "--overwrite would remove"),
    ("train-resume-an-export", lambda w, t: train(w, t, "--resume", w / "ckpt.pt"), "'optimizer'"),
    ("train-resume-text-file", lambda w, t: train(w, t, "--resume", w / "notes.pt"), "notes.pt"),
    ("train-max-steps-0", lambda w, t: train(w, t, "--max-steps", "0"), "--max-steps"),
    pytest.param("train-gpus-without-gpu", lambda w, t: train(w, t, "--gpus", "2"), "--gpus 2", marks=NO_CUDA),
    # predict
    ("predict-checkpoint-is-a-tensor", lambda w, t: predict(w, t, checkpoint=w / "tensor.pt"), "holds a Tensor"),
    ("predict-checkpoint-is-text", lambda w, t: predict(w, t, checkpoint=w / "notes.pt"), "notes.pt: cannot be read"),
    ("predict-checkpoint-without-config", lambda w, t: predict(w, t, checkpoint=w / "no_config.pt"), "'config'"),
    ("predict-checkpoint-missing-weights", lambda w, t: predict(w, t, checkpoint=w / "missing_weights.pt"),
     "3 missing weights"),
    ("predict-split-missing", lambda w, t: predict(w, t, "--split", "val"), "--split val"),
    ("predict-out-in-a-file", lambda w, t: predict(w, t, "--out", w / "a_file" / "results.csv"), "is a file"),
    ("predict-out-is-a-folder", lambda w, t: predict(w, t, "--out", t / "folder.csv"), "is a folder"),
    ("predict-out-exists", lambda w, t: predict(w, t, "--out", w / "existing.csv"), "--overwrite"),
    ("predict-no-common-object", lambda w, t: predict(w, t, checkpoint=w / "other_parts.pt"), "knows none"),
    ("predict-other-models-same-ids", lambda w, t: predict(w, t, dataset=w / "ds_other_models"), "other models"),
    ("predict-bop-checkpoint-without-its-models", lambda w, t: predict(w, t, checkpoint=w / "bop_elsewhere.pt"),
     "/nonexistent/train is not on this machine"),
    ("predict-object-map-syntax", lambda w, t: predict(w, t, "--object-map", "4:1"), "--object-map"),
    ("predict-object-map-unknown-id", lambda w, t: predict(w, t, "--object-map", "99=4"), "99"),
    ("predict-depth-scale-zero", lambda w, t: predict(w, t, dataset=w / "ds_zero"), "scene_camera_cam0.json image 0"),
    pytest.param("predict-cuda-without-gpu", lambda w, t: predict(w, t, "--device", "cuda:0"), "cuda:0",
                 marks=NO_CUDA),
    # eval
    ("eval-results-missing", lambda w, t: evaluate(w, t, results=t / "absent.csv"), "absent.csv"),
    ("eval-dataset-missing", lambda w, t: evaluate(w, t, dataset=t / "nowhere"), "--dataset"),
    ("eval-split-missing", lambda w, t: evaluate(w, t, "--split", "val"), "--split val"),
    ("eval-out-in-a-file", lambda w, t: evaluate(w, t, "--out", w / "a_file" / "scores.json"), "is a file"),
    ("eval-out-exists", lambda w, t: evaluate(w, t, "--out", w / "existing.json"), "--overwrite"),
    ("eval-unknown-scene", lambda w, t: evaluate(w, t, results=w / "unknown_scene.csv"), "row 2 (scene 7)"),
    ("eval-unknown-object", lambda w, t: evaluate(w, t, results=w / "unknown_object.csv"), "row 1 (object 99)"),
    ("eval-short-row", lambda w, t: evaluate(w, t, results=w / "short_row.csv"), "short_row.csv:2"),
    # demo
    ("demo-scenes-0", lambda w, t: demo(w, t, "--scenes", "0"), "--scenes"),
    ("demo-show-out-of-range", lambda w, t: demo(w, t, "--show", "3"), "--show"),
    ("demo-image-size-tiny", lambda w, t: demo(w, t, "--image-size", "8", "8"), "--image-size"),
    ("demo-checkpoint-is-a-tensor", lambda w, t: demo(w, t, checkpoint=w / "tensor.pt"), "tensor.pt"),
    ("demo-checkpoint-missing-weights", lambda w, t: demo(w, t, checkpoint=w / "missing_weights.pt"), "missing weights"),
    ("demo-out-is-a-file", lambda w, t: demo(w, t, "--out", w / "a_file"), "a_file"),
    ("demo-out-holds-earlier-outputs", lambda w, t: demo(w, t, "--out", w / "demo_earlier"), "--overwrite"),
    ("demo-seed-trained-on", lambda w, t: demo(w, t, "--seed", "0"), "--seed 0"),
    ("demo-fallback-config-missing", lambda w, t: ["demo", "--stand-in", "--fallback-config", t / "absent.yaml",
                                                   "--out", t / "demo"], "absent.yaml"),
]


def snapshot(*folders: Path) -> dict:
    """Every path under the folders with its size and modification time."""
    out = {}
    for folder in folders:
        for p in sorted(folder.rglob("*")):
            stat = p.stat()
            out[str(p)] = (p.is_dir(), stat.st_size if p.is_file() else 0, stat.st_mtime_ns)
    return out


def _case_id(case):
    return case.values[0] if hasattr(case, "values") else case[0]


@pytest.mark.parametrize("name, argv, named", CASES, ids=[_case_id(c) for c in CASES])
def test_a_mistake_is_one_line_exit_2_and_writes_nothing(world, tmp_path, capsys, name, argv, named):
    (tmp_path / "folder.ply").mkdir()
    (tmp_path / "folder.csv").mkdir()
    before = snapshot(world, tmp_path)
    rc = main([str(a) for a in argv(world, tmp_path)])
    err = capsys.readouterr().err
    command = name.split("-")[0]
    lines = err.strip().splitlines()
    assert rc == 2, err
    assert "Traceback" not in err and "weights_only" not in err, err
    assert len(lines) == 1 and lines[0].startswith(f"sdt6d {command}: "), err
    assert named in lines[0], lines[0]
    assert snapshot(world, tmp_path) == before, "an output was written, removed or changed"


def test_the_table_covers_every_command():
    commands = {_case_id(c).split("-")[0] for c in CASES}
    assert commands == {"synth", "fuse", "train", "predict", "eval", "demo"}
    assert len(CASES) >= 30
