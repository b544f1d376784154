"""The training loop on the CPU (issue 11, "Tests (CPU, in CI)"): losses finite and falling, exact
resume, atomic checkpoints, the NaN stop.

Every run is train/configs/tiny.yaml made smaller with overrides (a few scenes, two or three steps
an epoch, no validation unless a test needs it); Warp kernels compile once per process.
"""
import io
import math
import os

import pytest
import torch

from sdt6d_warp.model import criterion as criterion_module
from sdt6d_warp.model.criterion import LOSS_TERMS
from sdt6d_warp.train import checkpoint as ckpt
from sdt6d_warp.train.config import load_config
from sdt6d_warp.train.data import Batcher
from sdt6d_warp.train.loop import NonFiniteLoss, Trainer


def tiny(*overrides: str):
    return load_config("tiny.yaml", list(overrides))


def trainer(out, *overrides: str, resume=None) -> Trainer:
    return Trainer(tiny(*overrides), out, progress=False, tensorboard=False, resume=resume)


def mean_loss(results) -> float:
    return sum(r.loss for r in results) / len(results)


def test_losses_finite_and_falling_when_overfitting_one_scene(tmp_path):
    # one scene, no augmentation, joint training from the first step: the network can memorise it
    t = trainer(tmp_path, "data.train_scenes=1", "data.val_scenes=0", "train.epochs=5", "train.steps_per_epoch=2",
                "train.roi_warmup_epochs=0", "train.lr=0.01", "data.rotate_z=false", "data.tilt_deg=0")
    results = t.fit()
    assert [r.step for r in results] == list(range(10))
    for r in results:
        assert set(r.terms) == set(LOSS_TERMS), r.step
        assert all(math.isfinite(v) for v in r.terms.values()), (r.step, r.terms)
    first, last = mean_loss(results[:3]), mean_loss(results[-3:])
    assert last < 0.75 * first, [round(r.loss, 2) for r in results]
    assert (tmp_path / "last.pt").is_file() and (tmp_path / "config.yaml").is_file()
    assert torch.load(tmp_path / "last.pt", weights_only=True)["global_step"] == 10
    # tiny.yaml asks for torch's deterministic algorithms: for the run only, not for the process
    assert t.config.train.deterministic and not torch.are_deterministic_algorithms_enabled()


# ------------------------------------------------------------------------------------------------
# exact resume: 3 epochs of 2 steps (epoch 0 the RoI warm-up), validation on one scene after each
# joint epoch, so `best` and the epoch-end path are part of what must carry over
RESUME = ("train.epochs=3", "train.steps_per_epoch=2", "data.train_scenes=3", "data.val_scenes=1")


@pytest.fixture(scope="module")
def uninterrupted(tmp_path_factory):
    t = trainer(tmp_path_factory.mktemp("full"), *RESUME)
    results = t.fit()
    return t, results, torch.get_rng_state()


def _plain(history):
    # validation records carry their wall time; everything else must match
    return [{k: v for k, v in h.items() if k != "seconds_per_scene"} for h in history]


@pytest.mark.parametrize("k, where", [(1, (0, 1)), (3, (1, 1)), (4, (2, 0))],
                         ids=["mid-warmup-epoch", "mid-epoch", "epoch-boundary"])
def test_resume_reproduces_the_uninterrupted_run(tmp_path, uninterrupted, k, where):
    full, full_results, full_rng = uninterrupted
    assert [r.step for r in full_results] == list(range(6))
    assert all(set(r.terms) == {"roi"} for r in full_results[:2])  # the warm-up epoch trains the RoI head alone
    assert all(set(r.terms) == set(LOSS_TERMS) for r in full_results[2:])

    first = trainer(tmp_path / "a", *RESUME)
    head = first.fit(max_steps=k)
    assert [r.terms for r in head] == [r.terms for r in full_results[:k]]
    saved = torch.load(tmp_path / "a" / "last.pt", weights_only=True)
    assert (saved["epoch"], saved["step_in_epoch"], saved["global_step"]) == (*where, k)

    resumed = trainer(tmp_path / "b", *RESUME, resume=tmp_path / "a" / "last.pt")
    tail = resumed.fit()
    assert [r.step for r in tail] == list(range(k, 6))
    for a, b in zip(full_results[k:], tail):
        assert b.terms == a.terms, f"step {a.step}: {b.terms} != {a.terms}"  # exactly: the engine is deterministic
    # the state the run ends in is the same too: weights, optimiser moments, schedule, RNG, record
    sd_full, sd_res = full.model.state_dict(), resumed.model.state_dict()
    assert all(torch.equal(sd_full[n], sd_res[n]) for n in sd_full)
    m_full, m_res = full.optimizer.state_dict()["state"], resumed.optimizer.state_dict()["state"]
    assert all(torch.equal(m_full[i]["exp_avg_sq"], m_res[i]["exp_avg_sq"]) for i in m_full)
    assert resumed.scheduler.get_last_lr() == full.scheduler.get_last_lr()
    assert torch.equal(torch.get_rng_state(), full_rng)  # nothing drew from the global generator in between
    assert (resumed.epoch, resumed.global_step, resumed.best) == (full.epoch, full.global_step, full.best)
    assert _plain(resumed.history) == _plain(full.history)


# ------------------------------------------------------------------------------------------------
# kill-and-resume: a crash while the checkpoint is written
SHORT = ("train.epochs=1", "train.steps_per_epoch=3", "data.train_scenes=3", "data.val_scenes=0",
         "train.checkpoint_every=1")  # RoI-only steps, a checkpoint after each


def _crash_partial_write(monkeypatch, exc):
    real = torch.save

    def partial(obj, f, *args, **kwargs):
        buf = io.BytesIO()
        real(obj, buf, *args, **kwargs)
        f.write(buf.getvalue()[: len(buf.getvalue()) // 2])
        f.flush()
        raise exc

    monkeypatch.setattr(ckpt.torch, "save", partial)


def _crash_rename(monkeypatch, exc):
    def fail(src, dst):
        raise exc

    monkeypatch.setattr(ckpt.os, "replace", fail)


@pytest.mark.parametrize("crash, exc", [(_crash_partial_write, OSError(28, "No space left on device")),
                                        (_crash_partial_write, KeyboardInterrupt()),
                                        (_crash_rename, OSError(5, "Input/output error"))],
                         ids=["disk-full-mid-write", "interrupt-mid-write", "rename-fails"])
def test_crash_while_writing_a_checkpoint_keeps_the_previous_one(tmp_path, monkeypatch, crash, exc):
    t = trainer(tmp_path, *SHORT)
    t.fit(max_steps=1)  # last.pt at step 1
    before = (tmp_path / "last.pt").read_bytes()
    crash(monkeypatch, exc)
    with pytest.raises(type(exc)):
        t.fit(max_steps=1)  # the second step trains, then its checkpoint fails
    monkeypatch.undo()
    assert (tmp_path / "last.pt").read_bytes() == before
    state = torch.load(tmp_path / "last.pt", weights_only=True)
    assert state["global_step"] == 1
    leftovers = sorted(p.name for p in tmp_path.iterdir() if p.name not in ("last.pt", "config.yaml"))
    assert leftovers == [], leftovers
    # and the run goes on from it
    again = trainer(tmp_path / "again", *SHORT, resume=tmp_path / "last.pt")
    assert [r.step for r in again.fit()] == [1, 2]


@pytest.mark.cuda
def test_resume_on_cuda(cuda_device, tmp_path):
    # the checkpoint's RNG states go back into the CPU generators whatever device the run is on
    first = Trainer(tiny(*SHORT), tmp_path / "a", cuda_device, progress=False, tensorboard=False)
    first.fit(max_steps=1)
    resumed = Trainer(tiny(*SHORT), tmp_path / "b", cuda_device, progress=False, tensorboard=False,
                      resume=tmp_path / "a" / "last.pt")
    assert [r.step for r in resumed.fit()] == [1, 2]


def test_checkpoint_file_gets_the_permissions_of_a_plain_open(tmp_path):
    mask = os.umask(0)
    os.umask(mask)
    ckpt.save_checkpoint(tmp_path / "x.pt", {"step": 1})
    assert (tmp_path / "x.pt").stat().st_mode & 0o777 == 0o666 & ~mask


# ------------------------------------------------------------------------------------------------
# the NaN stop
@pytest.mark.parametrize("bad_step, term, value", [(3, "cls", float("nan")), (1, "roi", float("inf"))],
                         ids=["nan-cls-joint", "inf-roi-warmup"])
def test_non_finite_loss_stops_naming_term_step_and_scenes(tmp_path, monkeypatch, bad_step, term, value):
    t = trainer(tmp_path, "train.epochs=2", "train.steps_per_epoch=2", "data.train_scenes=3", "data.val_scenes=0",
                "train.checkpoint_every=1")
    real_criterion, real_batcher = criterion_module.SDT6DCriterion.__call__, Batcher.__call__
    calls, keys = [], []

    def poisoned(self, *args, **kwargs):
        terms, stats = real_criterion(self, *args, **kwargs)
        calls.append(len(calls))
        if calls[-1] == bad_step:
            terms[term] = terms[term] * value
        return terms, stats

    def recording(self, scenes, *args, **kwargs):
        batch = real_batcher(self, scenes, *args, **kwargs)
        keys.append(batch.keys)
        return batch

    monkeypatch.setattr(criterion_module.SDT6DCriterion, "__call__", poisoned)
    monkeypatch.setattr(Batcher, "__call__", recording)
    with pytest.raises(NonFiniteLoss) as info:
        t.fit()
    message = str(info.value)
    assert f"'{term}'" in message and f"step {bad_step}" in message, message
    assert all(k in message for k in keys[bad_step]), (message, keys[bad_step])
    assert len(calls) == bad_step + 1  # it stopped at once
    # the last good checkpoint stays: written after the step before, with the weights the run holds
    state = torch.load(tmp_path / "last.pt", weights_only=True)
    assert state["global_step"] == bad_step
    params = dict(t.model.named_parameters())  # (BatchNorm statistics move in any training forward)
    assert all(torch.equal(state["model"][n], p.detach()) for n, p in params.items())  # no update from the bad step
    assert all(torch.isfinite(v).all() for v in state["model"].values() if v.is_floating_point())


def test_non_finite_gradient_stops_before_the_update_naming_the_parameter(tmp_path):
    # finite losses, but one weight's gradient turns NaN at the third step: the step must not
    # write NaN weights (fp32 has no GradScaler to skip it), and no checkpoint may hold them
    t = trainer(tmp_path, "train.epochs=2", "train.steps_per_epoch=2", "data.train_scenes=3", "data.val_scenes=0",
                "train.checkpoint_every=1", "train.roi_warmup_epochs=0")
    name, param = next((n, p) for n, p in t.model.named_parameters() if n.startswith("pose."))
    seen = []

    def poison(grad):
        seen.append(1)
        return grad * float("nan") if len(seen) == 3 else grad

    param.register_hook(poison)
    with pytest.raises(NonFiniteLoss) as info:
        t.fit()
    message = str(info.value)
    assert "gradient is non-finite at step 2" in message and f"'{name}'" in message, message
    assert torch.isfinite(param).all()  # the bad step did not update
    state = torch.load(tmp_path / "last.pt", weights_only=True)
    assert state["global_step"] == 2
    assert all(torch.isfinite(v).all() for v in state["model"].values() if v.is_floating_point())


def test_validation_leaves_scenes_without_objects_out_of_the_roi_recall(tmp_path):
    from dataclasses import replace

    from sdt6d_warp.train.data import TrainScene
    from sdt6d_warp.train.predict import Predictor

    t = trainer(tmp_path, "data.train_scenes=1", "data.val_scenes=1")
    scene = t.val_set[0]
    s = scene.sample
    empty = TrainScene(replace(s, poses_m2w=s.poses_m2w[:0], obj_ids=s.obj_ids[:0], visib_fract=s.visib_fract[:0],
                               instance_masks=None), scene.classes[:0], scene.key + "-empty")
    predictor = Predictor(t.model, t.objects, t.config, t.device, batcher=t.batcher)
    alone = predictor.collect([scene], progress=False)
    both = predictor.collect([scene, empty], progress=False)
    assert len(alone["roi_recalls"]) == 1 and 0 < alone["roi_recalls"][0] <= 1
    assert both["roi_recalls"] == alone["roi_recalls"]  # the empty scene is not a recall of 0
    assert len(both["roi_drops"]) == 2
