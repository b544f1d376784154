"""Data-parallel training on the CPU: two processes with the gloo backend train the tiny config for a
few steps. Their weights stay identical (the gradient all-reduce works and nothing else diverges),
each rank's first loss equals a single-process run's on the same scene, the run's losses follow a
single-process run over the same scene pairs (batch 2) within tolerance, validation figures are the
same on both ranks, and rank 0 alone writes the usual single-GPU checkpoint. An epoch is one pass
over the same scenes on one or two ranks, and a non-finite loss on one rank stops both ranks with
that rank's message (no rank is left waiting in the all-reduce)."""
import os
import socket
import time

import pytest
import torch
import torch.multiprocessing as mp

from sdt6d_warp.train.config import load_config
from sdt6d_warp.train.loop import Trainer

# steps_per_epoch counts single-process steps: 6 scenes an epoch, 3 steps on each of two ranks
OVERRIDES = ["train.epochs=2", "train.steps_per_epoch=6", "train.validate_every=1", "data.val_scenes=2",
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
    # the ranks saw different scenes (shards of one seeded order), together one epoch's scenes ...
    assert set(r0["order"]).isdisjoint(r1["order"])
    single_epoch = Trainer(load_config("tiny.yaml", OVERRIDES), str(tmp_path / "one"), "cpu", progress=False,
                           tensorboard=False).epoch_order(0)
    assert sorted(r0["order"] + r1["order"]) == sorted(single_epoch) and len(single_epoch) == 6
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
    pairs = Trainer(load_config("tiny.yaml", OVERRIDES + ["train.batch_size=2", "train.steps_per_epoch=3"]),
                    str(tmp_path / "pairs"), "cpu", progress=False, tensorboard=False)
    assert pairs.epoch_order(0)[0::2] == r0["order"] and pairs.epoch_order(0)[1::2] == r1["order"]
    pair_losses = [r.loss for r in pairs.fit()]
    ddp_mean = [(a + b) / 2 for a, b in zip(r0["losses"], r1["losses"])]
    for a, b in zip(ddp_mean, pair_losses):
        assert a == pytest.approx(b, rel=0.35), (ddp_mean, pair_losses)


def _rank_poisoned(rank: int, world: int, port: int, out: str) -> None:
    """Rank 1's third loss is NaN; each rank records what stopped it."""
    os.environ.update(MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port), RANK=str(rank), WORLD_SIZE=str(world),
                      LOCAL_RANK=str(rank))
    from sdt6d_warp.model import criterion as criterion_module
    from sdt6d_warp.train.distributed import cleanup, setup
    from sdt6d_warp.train.loop import NonFiniteLoss

    real = criterion_module.SDT6DCriterion.__call__
    calls = []

    def poisoned(self, *args, **kwargs):
        terms, stats = real(self, *args, **kwargs)
        calls.append(1)
        if rank == 1 and len(calls) == 3:
            terms["roi"] = terms["roi"] * float("nan")  # the one term of the RoI warm-up epoch
        return terms, stats

    criterion_module.SDT6DCriterion.__call__ = poisoned
    ctx, device = setup("cpu")
    trainer = Trainer(load_config("tiny.yaml", OVERRIDES + ["data.val_scenes=0"]), out, device, progress=False,
                      tensorboard=False, dist_ctx=ctx)
    try:
        trainer.fit()
        message = "finished"
    except NonFiniteLoss as exc:
        message = str(exc)
    with open(os.path.join(out, f"rank{rank}.txt"), "w") as f:
        f.write(f"{len(calls)}\n{message}")
    cleanup()


@pytest.mark.slow
def test_a_nan_on_one_rank_stops_every_rank_with_its_message(tmp_path):
    out = str(tmp_path / "nan")
    os.makedirs(out)
    context = mp.spawn(_rank_poisoned, args=(2, _free_port(), out), nprocs=2, join=False)
    # a hang (one rank waiting in the all-reduce) fails here instead of stalling CI; join returns
    # False each time one process ends while another still runs
    deadline = time.monotonic() + 300
    while not context.join(timeout=max(deadline - time.monotonic(), 0.1)):
        if time.monotonic() > deadline:
            for p in context.processes:
                p.kill()
            pytest.fail("the ranks did not stop together within 300 s")
    results = []
    for rank in (0, 1):
        with open(os.path.join(out, f"rank{rank}.txt")) as f:
            calls, message = f.read().split("\n", 1)
        results.append((int(calls), message))
    assert results[0][1] == results[1][1], results
    assert "rank 1: loss term 'roi' is nan at step 2" in results[0][1], results
    assert results[0][0] == results[1][0] == 3  # both stopped at the step that failed
