"""`sdt6d train / predict / eval` in-process on the CPU (issue 11, "Tests (CPU, in CI)"): the run
folder, checkpoints that load with weights_only=True, resume through the command, predict -> eval
on a small generated BOP dataset, the one-line errors, config validation.
"""
import math
import os

import numpy as np
import pytest
import torch
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

from sdt6d_warp.commands import main
from sdt6d_warp.data.parts import PartLibrary
from sdt6d_warp.data.synth import CameraRig, SceneGenerator, write_bop_dataset
from sdt6d_warp.metrics.results_io import read_bop_results
from sdt6d_warp.model import criterion as criterion_module
from sdt6d_warp.model.config import ConfigError
from sdt6d_warp.model.criterion import LOSS_TERMS
from sdt6d_warp.train.checkpoint import CheckpointMismatch, check_config, load_checkpoint
from sdt6d_warp.train.config import load_config

# tiny.yaml, one warm-up and one joint epoch of two steps, validation on one scene; decoding lets
# every selected voxel vote (vote_tau 0, clusters of one), so an untrained network still writes poses
TRAIN = ["--set", "train.steps_per_epoch=2", "--set", "data.val_scenes=1", "--set", "decode.vote_tau=0.0",
         "--set", "decode.dbscan_min_samples=1", "--set", "decode.max_per_scene=10"]


def run_cli(capsys, *argv):
    rc = main([str(a) for a in argv])
    out = capsys.readouterr()
    return rc, out.out, out.err


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    out = tmp_path_factory.mktemp("run")
    assert main(["train", "--config", "tiny.yaml", "--out", str(out), "--no-progress", *TRAIN]) == 0
    return out


def test_train_writes_checkpoints_config_and_tensorboard(run_dir):
    state = torch.load(run_dir / "last.pt", weights_only=True)
    assert (state["epoch"], state["step_in_epoch"], state["global_step"]) == (2, 0, 4)
    best = torch.load(run_dir / "best.pt", weights_only=True)  # the one validation (after the joint epoch)
    assert best["global_step"] == 4 and best["best"] == state["best"] >= 0
    assert state["history"][-1]["epoch"] == 1 and "AP" in state["history"][-1]
    # config.yaml is the run's config, overrides included, and loads as a config again
    written = load_config(run_dir / "config.yaml")
    assert written.to_dict() == state["config"]
    assert written.decode.vote_tau == 0.0 and written.train.steps_per_epoch == 2
    mask = os.umask(0)
    os.umask(mask)
    assert (run_dir / "last.pt").stat().st_mode & 0o777 == 0o666 & ~mask
    # TensorBoard: every step's loss terms (RoI alone in the warm-up), the learning rate, validation
    events = EventAccumulator(str(run_dir / "tb"))
    events.Reload()
    tags = set(events.Tags()["scalars"])
    assert {"loss/total", "lr", "val/AP"} | {f"loss/{k}" for k in LOSS_TERMS} <= tags, tags
    assert [e.step for e in events.Scalars("loss/total")] == [0, 1, 2, 3]
    assert [e.step for e in events.Scalars("loss/obj")] == [2, 3]
    assert all(math.isfinite(e.value) for t in tags if t.startswith("loss/") for e in events.Scalars(t))


def test_resume_through_the_command_continues(run_dir, tmp_path, capsys):
    # train.epochs may change on resume: one more epoch, stopped after one step of it
    rc, out, err = run_cli(capsys, "train", "--config", "tiny.yaml", "--out", tmp_path, "--no-progress", *TRAIN,
                           "--set", "train.epochs=3", "--resume", run_dir / "last.pt", "--max-steps", 1)
    assert rc == 0, err
    assert "trained to step 5 (epoch 2)" in out
    state = torch.load(tmp_path / "last.pt", weights_only=True)
    assert (state["epoch"], state["step_in_epoch"], state["global_step"]) == (2, 1, 5)


def test_checkpoint_of_another_config_names_the_field(run_dir, tmp_path, capsys):
    other = load_config("tiny.yaml", ["model.stem_channels=16"])
    with pytest.raises(CheckpointMismatch, match=r"model\.stem_channels \(8 vs 16\)"):
        check_config(load_checkpoint(run_dir / "last.pt"), other, run_dir / "last.pt")
    rc, out, err = run_cli(capsys, "train", "--config", "tiny.yaml", "--out", tmp_path, "--no-progress", *TRAIN,
                           "--set", "model.stem_channels=16", "--resume", run_dir / "last.pt")
    assert rc == 2
    assert len(err.strip().splitlines()) == 1 and "model.stem_channels" in err, err
    assert not (tmp_path / "last.pt").exists()


def test_damaged_checkpoint_to_resume_is_one_line(run_dir, tmp_path, capsys):
    broken = tmp_path / "broken.pt"
    broken.write_bytes((run_dir / "last.pt").read_bytes()[:5000])
    rc, out, err = run_cli(capsys, "train", "--config", "tiny.yaml", "--out", tmp_path / "run", "--no-progress",
                           *TRAIN, "--resume", broken)
    assert rc == 2
    assert len(err.strip().splitlines()) == 1 and "cannot be read" in err and str(broken) in err, err


def test_non_finite_loss_through_the_command(tmp_path, capsys, monkeypatch):
    real = criterion_module.SDT6DCriterion.__call__
    calls = []

    def poisoned(self, *args, **kwargs):
        terms, stats = real(self, *args, **kwargs)
        calls.append(None)
        if len(calls) == 2:
            terms["roi"] = terms["roi"] * float("nan")
        return terms, stats

    monkeypatch.setattr(criterion_module.SDT6DCriterion, "__call__", poisoned)
    rc, out, err = run_cli(capsys, "train", "--config", "tiny.yaml", "--out", tmp_path, "--no-progress",
                           "--set", "train.epochs=1", "--set", "data.val_scenes=0", "--set", "train.checkpoint_every=1")
    assert rc == 1
    assert len(err.strip().splitlines()) == 1, err
    assert "'roi'" in err and "step 1" in err and "synth-0-" in err and str(tmp_path / "last.pt") in err, err
    assert torch.load(tmp_path / "last.pt", weights_only=True)["global_step"] == 1


# ------------------------------------------------------------------------------------------------
# predict -> eval on a generated BOP dataset of tiny.yaml's parts and cameras
@pytest.fixture(scope="module")
def bop_dir(tmp_path_factory):
    data = load_config("tiny.yaml").data
    root = tmp_path_factory.mktemp("bop")
    gen = SceneGenerator(library=PartLibrary(data.parts), rig=CameraRig(num_cameras=data.cameras,
                                                                        image_sizes=(tuple(data.image_size),)),
                         num_objects=tuple(data.num_objects))
    samples = write_bop_dataset(gen, root, 2, seed=777, split="test", contact_sheet=False)
    return root, samples


def test_predict_then_eval_end_to_end(run_dir, bop_dir, tmp_path, capsys):
    root, samples = bop_dir
    results = tmp_path / "results.csv"
    rc, out, err = run_cli(capsys, "predict", "--checkpoint", run_dir / "last.pt", "--dataset", root,
                           "--split", "test", "--out", results, "--no-progress")
    assert rc == 0, err
    estimates = read_bop_results(results)
    assert f"wrote {len(estimates)} estimates for 2 groups" in out
    assert 0 < len(estimates) <= 2 * 10  # decode.max_per_scene of the checkpoint's config
    known = {p.obj_id for p in PartLibrary(load_config("tiny.yaml").data.parts).parts}
    for e in estimates:
        assert e.time >= 0 and 0 <= e.score <= 1
        assert e.obj_id in known and (e.scene_id, e.im_id) in {(s.scene_id, 0) for s in samples}
        assert np.allclose(e.R @ e.R.T, np.eye(3), atol=1e-6)
    rc, out, err = run_cli(capsys, "eval", "--dataset", root, "--results", results, "--split", "test")
    assert rc == 0, err
    assert "AP " in out and "AP25 " in out and "AP25mm " in out, out
    assert f"{len(estimates)} estimates" in out
    assert (tmp_path / "results_scores.json").is_file()


# ------------------------------------------------------------------------------------------------
# errors a user makes: one line on stderr, exit status 2
def _unknown_key_yaml(tmp_path):
    path = tmp_path / "typo.yaml"
    path.write_text("model:\n  representation: pc\n  stem_chanels: 8\n")
    return path


@pytest.mark.parametrize("case", ["missing-dataset", "missing-checkpoint", "unknown-set-key", "unknown-yaml-key",
                                  "bad-set-value", "missing-config", "missing-resume", "cuda-train", "cuda-predict"])
def test_user_errors_are_one_line_and_status_2(case, run_dir, tmp_path, capsys):
    if case.startswith("cuda") and torch.cuda.is_available():
        pytest.skip("torch sees a CUDA device here")
    ckpt = run_dir / "last.pt"
    train = ["train", "--config", "tiny.yaml", "--out", tmp_path / "run", "--no-progress"]
    argv, named = {
        "missing-dataset": (["predict", "--checkpoint", ckpt, "--dataset", tmp_path / "nope"], str(tmp_path / "nope")),
        "missing-checkpoint": (["predict", "--checkpoint", tmp_path / "no.pt", "--dataset", tmp_path], "no.pt"),
        "unknown-set-key": (train + ["--set", "model.nope=1"], "nope"),
        "unknown-yaml-key": (["train", "--config", _unknown_key_yaml(tmp_path), "--out", tmp_path / "run"],
                             "stem_chanels"),
        "bad-set-value": (train + ["--set", "model.roi_channels=[8,"], "model.roi_channels"),
        "missing-config": (["train", "--config", tmp_path / "absent.yaml"], "absent.yaml"),
        "missing-resume": (train + ["--resume", tmp_path / "gone.pt"], "gone.pt"),
        "cuda-train": (train + ["--device", "cuda:0"], "cuda:0"),
        "cuda-predict": (["predict", "--checkpoint", ckpt, "--dataset", tmp_path, "--device", "cuda:0"], "cuda:0"),
    }[case]
    rc, out, err = run_cli(capsys, *argv)
    assert rc == 2
    lines = err.strip().splitlines()
    assert len(lines) == 1 and named in lines[0] and "Traceback" not in err, err
    assert not (tmp_path / "run" / "last.pt").exists()


# ------------------------------------------------------------------------------------------------
# config validation on load
def test_unknown_key_in_a_yaml_file_names_the_key_and_the_file(tmp_path):
    path = _unknown_key_yaml(tmp_path)
    with pytest.raises(ConfigError) as info:
        load_config(path)
    message = str(info.value)
    assert str(path) in message and "model" in message and "'stem_chanels'" in message, message
    (tmp_path / "sections.yaml").write_text("trian:\n  epochs: 2\n")
    with pytest.raises(ConfigError, match=r"sections\.yaml.*unknown key\(s\) \['trian'\]"):
        load_config(tmp_path / "sections.yaml")


@pytest.mark.parametrize("text, key", [("train:\n  epochs: two\n", "epochs"),
                                       ("train:\n  lr: '1e-3'\n", "lr"),
                                       ("model:\n  roi_channels: [8, x]\n", "roi_channels[1]"),
                                       ("data:\n  rotate_z: 1\n", "rotate_z"),
                                       ("train: 5\n", "train")])
def test_wrong_type_names_the_key(tmp_path, text, key):
    path = tmp_path / "wrong.yaml"
    path.write_text(text)
    with pytest.raises(ConfigError) as info:
        load_config(path)
    assert key in str(info.value) and str(path) in str(info.value), str(info.value)


def test_an_override_error_names_the_override(tmp_path):
    with pytest.raises(ConfigError) as info:
        load_config("tiny.yaml", ["train.epochs=many"])
    assert "--set train.epochs=many" in str(info.value) and "epochs" in str(info.value)
    assert load_config("tiny.yaml", ["train.epochs=5", "data.parts=[hex_nut]", "model.num_classes=1"]).train.epochs == 5
