"""What the command line's rules keep once work has begun (the refusals are in
tests/test_commands_errors.py): predict keeps the estimates before a bad frame in a partial file
and names the frame; predict matches the checkpoint's objects to the dataset's and says which
score 0; train --overwrite leaves nothing of the earlier run; synth reproduces the rig of a config
or checkpoint and --overwrite replaces an earlier dataset's scenes; eval --ignore-unknown skips
rows the dataset lacks; the parser loads no heavy library; no module outside sdt6d_warp/commands
parses arguments; `python -m sdt6d_warp.train` is `sdt6d train`."""
import ast
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from sdt6d_warp.commands import main
from sdt6d_warp.data.parts import PartLibrary
from sdt6d_warp.data.synth import CameraRig, SceneGenerator, write_bop_dataset
from sdt6d_warp.metrics.results_io import PoseEstimate, read_bop_results, write_bop_results
from sdt6d_warp.model.sdt6d import SDT6D
from sdt6d_warp.train.checkpoint import save_checkpoint
from sdt6d_warp.train.config import load_config
from sdt6d_warp.train.predict import map_objects

REPO = Path(__file__).resolve().parent.parent
# decoding lets every selected voxel vote (vote_tau 0, clusters of one), so an untrained network
# still writes poses
VOTING = ["decode.vote_tau=0.0", "decode.dbscan_min_samples=1", "decode.max_per_scene=10"]


def run_cli(capsys, *argv):
    rc = main([str(a) for a in argv])
    out = capsys.readouterr()
    return rc, out.out, out.err


def write_dataset(root, parts, scenes, seed=9, split="test"):
    gen = SceneGenerator(library=PartLibrary(parts), rig=CameraRig(num_cameras=2, image_sizes=((96, 80),)),
                         num_objects=3, samples_per_part=256)
    return write_bop_dataset(gen, root, scenes, seed=seed, split=split, contact_sheet=False)


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory):
    """An export-style checkpoint of tiny.yaml's untrained network (parts 4, 1, 5)."""
    path = tmp_path_factory.mktemp("ckpt") / "tiny.pt"
    config = load_config("tiny.yaml", VOTING)
    save_checkpoint(path, {"model": SDT6D(config.model).state_dict(), "config": config.to_dict(), "global_step": 0})
    return path


def test_predict_keeps_the_estimates_before_a_bad_frame(checkpoint, tmp_path, capsys):
    root = tmp_path / "ds"
    write_dataset(root, load_config("tiny.yaml").data.parts, scenes=2)
    broken = root / "test" / "000001" / "depth_cam1" / "000000.png"
    broken.write_bytes(broken.read_bytes()[:100])  # a truncated PNG in the second group
    out = tmp_path / "res" / "results.csv"
    rc, printed, err = run_cli(capsys, "predict", "--checkpoint", checkpoint, "--dataset", root, "--out", out,
                               "--no-progress")
    assert rc == 2 and "Traceback" not in err
    lines = err.strip().splitlines()
    assert len(lines) == 1 and "group 1 (scene 1: cam0/0, cam1/0)" in lines[0] and str(broken) in lines[0], err
    partial = tmp_path / "res" / "results.partial.csv"
    assert str(partial) in lines[0] and not out.exists()
    kept = read_bop_results(partial)
    assert kept and {e.scene_id for e in kept} == {0}  # scene 0's estimates, nothing of scene 1
    # the partial file of a stopped run is an output too: a new run replaces it only with --overwrite
    rc, _, err = run_cli(capsys, "predict", "--checkpoint", checkpoint, "--dataset", root, "--out", out)
    assert rc == 2 and "results.partial.csv" in err and "--overwrite" in err


def test_predict_names_the_objects_it_does_not_know_and_writes_the_datasets_ids(checkpoint, tmp_path, capsys,
                                                                                  monkeypatch):
    from sdt6d_warp.train.predict import Predictor

    # one detection of each of the checkpoint's objects, so the ids written follow from the rules alone
    poses = np.tile(np.eye(4), (3, 1, 1))
    poses[:, 2, 3] = [0.10, 0.11, 0.12]
    fixed = {"obj_ids": np.array([4, 1, 5]), "scores": np.array([0.9, 0.8, 0.7]), "poses": poses}
    monkeypatch.setattr(Predictor, "detect", lambda self, scenes: ([dict(fixed) for _ in scenes], 0.01, None))
    root = tmp_path / "ds"
    write_dataset(root, ["hex_nut", "u_bolt"], scenes=1)  # ids 4 and 6; the checkpoint knows 4, 1, 5
    out = tmp_path / "results.csv"
    rc, printed, err = run_cli(capsys, "predict", "--checkpoint", checkpoint, "--dataset", root, "--out", out,
                               "--no-progress")
    assert rc == 0, err
    assert "does not know the dataset's objects [6]: their ground truth will score 0" in printed
    assert "the dataset has no objects [1, 5] of the checkpoint" in printed
    assert [(e.obj_id, e.score) for e in read_bop_results(out)] == [(4, 0.9)]
    rc, printed, err = run_cli(capsys, "predict", "--checkpoint", checkpoint, "--dataset", root, "--out", out,
                               "--overwrite", "--object-map", "4=6,1=4", "--no-progress")
    assert rc == 0, err
    assert "does not know" not in printed and "the dataset has no objects [5]" in printed
    assert [(e.obj_id, e.score) for e in read_bop_results(out)] == [(6, 0.9), (4, 0.8)]


def test_predict_with_a_checkpoint_of_a_bop_dataset(tmp_path, capsys, monkeypatch):
    from sdt6d_warp.train.predict import Predictor

    monkeypatch.setattr(Predictor, "detect", lambda self, scenes: ([{"obj_ids": np.array([4]), "scores": np.array([0.5]),
                                                                    "poses": np.eye(4)[None]}], 0.01, None))
    root = tmp_path / "ds"
    write_dataset(root, ["hex_nut", "spur_gear"], scenes=1)  # ids 4 and 5
    for name, sets in (("here", [f"data.root={root}"]), ("elsewhere", ["data.root=/nonexistent/train",
                                                                       "data.obj_ids=[4, 5]"])):
        config = load_config("tiny.yaml", ["data.source=bop", "model.num_classes=2", *sets])
        path = tmp_path / f"{name}.pt"
        save_checkpoint(path, {"model": SDT6D(config.model).state_dict(), "config": config.to_dict()})
        out = tmp_path / f"{name}.csv"
        rc, printed, err = run_cli(capsys, "predict", "--checkpoint", path, "--dataset", root, "--out", out,
                                   "--no-progress")
        assert rc == 0, err
        # trained on this dataset: its models are compared; trained elsewhere: ids only, and said so
        assert ("matched by id only" in printed) == (name == "elsewhere"), printed
        assert [e.obj_id for e in read_bop_results(out)] == [4]


def test_match_objects_compares_models_and_checks_a_map():
    from sdt6d_warp.train.object_match import match_objects, parse_object_map

    nut = {"diameter": 30.0, "min_x": -15.0, "size_x": 30.0}
    gear = {"diameter": 52.0, "min_x": -26.0, "size_x": 52.0}
    match = match_objects({1: nut, 2: gear}, {1: dict(nut, diameter=30.004), 2: dict(gear, size_x=51.0), 3: nut})
    assert match.mapping == {1: 1} and match.differing == [2]  # within 0.01 mm the same; 1 mm off another model
    assert match.unknown_to_model == [2, 3] and match.unused_model_ids == [2] and match.models_compared
    by_id = match_objects({1: None, 5: None}, {1: nut, 2: gear})
    assert by_id.mapping == {1: 1} and not by_id.models_compared
    assert match_objects({1: nut, 2: gear}, {7: nut, 8: gear}, parse_object_map("1=8, 2=7")).mapping == {1: 8, 2: 7}
    for text, message in (("1=9", "does not have"), ("1=7,2=7", "one dataset object"), ("3=7", "does not know")):
        with pytest.raises(ValueError, match=message):
            match_objects({1: nut, 2: gear}, {7: nut, 8: gear}, parse_object_map(text))
    with pytest.raises(ValueError, match="twice"):
        parse_object_map("1=7,1=8")


def test_map_objects_renames_and_leaves_out_the_unmapped():
    poses = np.tile(np.eye(4), (3, 1, 1))
    poses[:, 0, 3] = [1.0, 2.0, 3.0]
    mapped = map_objects({"obj_ids": np.array([4, 1, 5]), "scores": np.array([0.9, 0.8, 0.7]), "poses": poses},
                         {4: 6, 5: 4})
    np.testing.assert_array_equal(mapped["obj_ids"], [6, 4])
    np.testing.assert_array_equal(mapped["scores"], [0.9, 0.7])
    np.testing.assert_array_equal(mapped["poses"][:, 0, 3], [1.0, 3.0])


def test_train_overwrite_leaves_nothing_of_the_earlier_run(tmp_path, capsys):
    run = tmp_path / "run"
    (run / "tb").mkdir(parents=True)
    (run / "tb" / "events.out.tfevents.earlier").write_bytes(b"old events")
    for name in ("best.pt", "last.pt", "validation.png"):
        (run / name).write_bytes(b"an earlier run of another architecture")
    (run / "notes.txt").write_text("mine")
    rc, printed, err = run_cli(capsys, "train", "--config", "tiny.yaml", "--out", run, "--overwrite", "--max-steps", 1,
                               "--set", "data.val_scenes=0", "--no-progress")
    assert rc == 0, err
    assert "removing the earlier run's last.pt, best.pt, validation.png, tb" in printed
    assert not (run / "best.pt").exists() and not (run / "validation.png").exists()
    assert [p.name for p in (run / "tb").iterdir() if "earlier" in p.name] == []
    assert torch.load(run / "last.pt", weights_only=True)["global_step"] == 1
    assert (run / "notes.txt").read_text() == "mine"  # not a run file: kept


def test_synth_reproduces_a_rig_and_overwrite_replaces_the_scenes(checkpoint, tmp_path, capsys):
    out = tmp_path / "bins"
    small = ["--image-size", 64, 48, "--objects", 2, "--no-progress", "--no-contact-sheet", "--seed", 77]
    rc, printed, err = run_cli(capsys, "synth", "--out", out, "--like", "tiny.yaml", "--scenes", 2, *small)
    assert rc == 0, err
    assert sorted(p.name for p in out.glob("camera_*.json")) == ["camera_cam0.json", "camera_cam1.json"]  # 2 cameras
    assert json.loads((out / "camera_cam0.json").read_text())["width"] == 64  # --image-size overrides --like
    assert sorted(int(k) for k in json.loads((out / "models" / "models_info.json").read_text())) == [1, 4, 5]
    assert json.loads((out / "synth_info.json").read_text())["complete"] is True
    assert sorted(p.name for p in (out / "train").iterdir()) == ["000000", "000001"]
    # a checkpoint's rig, one camera, replacing the earlier dataset: its scenes and cameras go first
    rc, printed, err = run_cli(capsys, "synth", "--out", out, "--like", checkpoint, "--cameras", 1, "--scenes", 1,
                               "--overwrite", *small)
    assert rc == 0, err
    assert sorted(p.name for p in out.glob("camera_*.json")) == ["camera_cam0.json"]
    assert sorted(p.name for p in (out / "train").iterdir()) == ["000000"]
    assert sorted(p.name for p in (out / "train" / "000000").glob("depth_*")) == ["depth_cam0"]


def test_eval_ignore_unknown_skips_the_rows_the_dataset_lacks(tmp_path, capsys):
    root = tmp_path / "ds"
    samples = write_dataset(root, ["hex_nut", "spur_gear"], scenes=1)
    s = samples[0]
    T = s.T_w2c[s.reference_view] @ s.poses_m2w[0]  # the first GT exactly, in the reference camera
    exact = PoseEstimate(0, 0, int(s.obj_ids[0]), 0.9, T[:3, :3], T[:3, 3])
    write_bop_results(tmp_path / "res.csv", [exact, PoseEstimate(5, 0, int(s.obj_ids[0]), 0.9, T[:3, :3], T[:3, 3])])
    rc, printed, err = run_cli(capsys, "eval", "--dataset", root, "--results", tmp_path / "res.csv",
                               "--ignore-unknown")
    assert rc == 0, err
    scores = json.loads((tmp_path / "res_scores.json").read_text())
    assert scores["num_estimates_unknown"] == 1 and scores["num_estimates"] == 1
    assert "1 rows of what the dataset lacks skipped" in printed
    other = sorted({int(o) for o in s.obj_ids} - {int(s.obj_ids[0])})
    assert scores["objects_without_estimates"] == other and f"objects {other}: they score 0" in printed


def test_the_parser_loads_no_heavy_library():
    code = ("import sys; from sdt6d_warp.commands import build_parser; build_parser(); "
            "print(sorted({'torch', 'warp', 'numpy'} & set(sys.modules)))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "[]"


def test_python_m_train_is_the_train_command(tmp_path):
    proc = subprocess.run([sys.executable, "-m", "sdt6d_warp.train", "--config", str(tmp_path / "absent.yaml")],
                          capture_output=True, text=True)
    lines = [line for line in proc.stderr.splitlines() if not line.startswith("Warp CUDA warning")]
    assert proc.returncode == 2 and len(lines) == 1, proc.stderr
    assert lines[0].startswith("sdt6d train: ") and "absent.yaml" in lines[0]


def test_no_module_outside_the_commands_package_parses_arguments():
    # the developers' tools (benchmarks/) parse their own arguments; the library and training do not
    for folder in ("sdt6d_warp", "train", "kernels"):
        for path in (REPO / folder).rglob("*.py"):
            if "commands" in path.relative_to(REPO).parts:
                continue
            for node in ast.walk(ast.parse(path.read_text())):
                names = [a.name for a in node.names] if isinstance(node, ast.Import) else \
                    [node.module] if isinstance(node, ast.ImportFrom) else []
                assert "argparse" not in names, f"{path.relative_to(REPO)} imports argparse"
