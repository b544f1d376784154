"""Data-parallel training on the CPU: two processes with the gloo backend train the tiny config for a
few steps. Their weights stay identical (the gradient all-reduce works and nothing else diverges),
each rank's first loss equals a single-process run's on the same scene, the run's losses follow a
single-process run over the same scene pairs (batch 2) within tolerance, validation figures are the
same on both ranks, and rank 0 alone writes the usual single-GPU checkpoint."""
import os
import socket

import pytest
import torch
import torch.multiprocessing as mp

from sdt6d_warp.train.config import load_config
from sdt6d_warp.train.loop import Trainer

OVERRIDES = ["train.epochs=2", "train.steps_per_epoch=3", "train.validate_every=1", "data.val_scenes=2",
             "train.warmup_steps=1", "data.train_scenes=12"]


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _rank(rank: int, world: int, port: int, out: str) -> None:
    os.environ.update(MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port), RANK=str(rank), WORLD_SIZE=str(world),
                      LOCAL_RANK=str(rank))
    from sdt6d_warp.train.distributed import cleanup, setup

    ctx, device = setup("cpu")
    trainer = Trainer(load_config("tiny.yaml", OVERRIDES), out, device, progress=False, tensorboard=False,
                      dist_ctx=ctx)
    results = trainer.fit()
    torch.save({"model": trainer.model.state_dict(), "losses": [r.loss for r in results],
                "terms": [r.terms for r in results], "history": trainer.history,
                "order": trainer.epoch_order(0)}, os.path.join(out, f"rank{rank}.pt"))
    cleanup()


@pytest.mark.slow
def test_two_gloo_ranks_train_like_one_process(tmp_path):
    out = str(tmp_path / "ddp")
    os.makedirs(out)
    mp.spawn(_rank, args=(2, _free_port(), out), nprocs=2, join=True)
    r0 = torch.load(os.path.join(out, "rank0.pt"), weights_only=True)
    r1 = torch.load(os.path.join(out, "rank1.pt"), weights_only=True)
    for k, v in r0["model"].items():
        assert torch.equal(v, r1["model"][k]), k
    assert len(r0["losses"]) == len(r1["losses"]) == 6
    # the ranks saw different scenes (shards of one seeded order) ...
    assert set(r0["order"]).isdisjoint(r1["order"])
    # ... and agree on validation, which rank 0 scored over both shards
    assert r0["history"] == r1["history"] and "AP" in r0["history"][-1]
    # rank 0 wrote the single-GPU checkpoint, which a one-process run resumes
    assert os.path.isfile(os.path.join(out, "last.pt"))
    resumed = Trainer(load_config("tiny.yaml", OVERRIDES), str(tmp_path / "resumed"), "cpu",
                      resume=os.path.join(out, "last.pt"), progress=False, tensorboard=False)
    for k, v in resumed.model.state_dict().items():
        assert torch.equal(v, r0["model"][k]), k

    # first step: same initial weights, so each rank's loss is that of its scene alone
    for rank, saved in ((0, r0), (1, r1)):
        single = Trainer(load_config("tiny.yaml", OVERRIDES), str(tmp_path / f"single{rank}"), "cpu",
                         progress=False, tensorboard=False)
        step = single.train_step([single.train_set[saved["order"][0]]], epoch=0)
        assert step.loss == pytest.approx(saved["losses"][0], rel=1e-6)

    # the whole run against one process taking the same scene pairs as batches of two
    pairs = Trainer(load_config("tiny.yaml", OVERRIDES + ["train.batch_size=2"]), str(tmp_path / "pairs"), "cpu",
                    progress=False, tensorboard=False)
    assert pairs.epoch_order(0)[0::2] == r0["order"] and pairs.epoch_order(0)[1::2] == r1["order"]
    pair_losses = [r.loss for r in pairs.fit()]
    ddp_mean = [(a + b) / 2 for a, b in zip(r0["losses"], r1["losses"])]
    for a, b in zip(ddp_mean, pair_losses):
        assert a == pytest.approx(b, rel=0.35), (ddp_mean, pair_losses)
