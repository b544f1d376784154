"""Trainer: the SDT-6D training loop (paper Sec. 4.2) on one device.

One step: a batch of scenes is fused and voxelised (data.Batcher), the criterion assigns every
input voxel to its GT instance, the network runs (RoI head only during the warm-up epochs,
all stages after; top-K also keeps the GT object voxels it missed for force_gt_epochs), the
criterion gives the named loss terms, and their weighted sum (Eq. 9) is back-propagated under
the configured precision, clipped and stepped with AdamW on a warm-up + cosine schedule.

Reproducibility: the epoch's scene order (and the DataLoader's seed) comes from a generator
seeded by (seed, epoch), the augmentation of a scene from (seed, epoch, scene), the Chamfer subset
from (seed, step); nothing draws from the global generators. The sparse engine sums in a fixed
order, but torch's CPU backward of an indexed gather (index_put_ with accumulate) does not when it
runs on several threads: with train.deterministic, fit() asks torch for its deterministic
algorithms (for the run only; the process's setting is restored after). Then a run resumed from a
checkpoint at step s computes the same losses after s as the uninterrupted run, and the
checkpoint records where it stood.

A loss term that is NaN or infinite stops the run (NonFiniteLoss) naming the term, the step and
the scenes of the batch, on every rank at once under data parallelism; so do non-finite gradients
(outside fp16, whose GradScaler skips such steps), and no checkpoint is ever written with a
non-finite weight: the last checkpoint written stays the last good one. Rank, sampler and
logging decisions sit in this class alone (is_main, the order of an epoch), so data-parallel
training can wrap it without rework.
"""
from __future__ import annotations

import contextlib
import math
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from sdt6d_warp._io import atomic_write_text
from sdt6d_warp.model.criterion import SDT6DCriterion
from sdt6d_warp.model.losses import total_loss
from sdt6d_warp.model.objects import ObjectSet
from sdt6d_warp.model.sdt6d import SDT6D

from . import checkpoint as ckpt
from .config import ExperimentConfig, autocast_settings, dump_config
from .distributed import (DistributedContext, broadcast_from_main, first_failure, gather_to_main, shard,
                          steps_per_rank)
from .data import Batcher, BopScenes, SyntheticScenes, collate_scenes, environment_workers, part_library


class NonFiniteLoss(RuntimeError):
    """A loss term, a gradient or a weight became NaN or infinite."""


def first_non_finite(model: torch.nn.Module, grad: bool = False) -> str | None:
    """The name of the first parameter (or of its gradient) holding NaN or inf, else None."""
    named = [(n, p.grad if grad else p) for n, p in model.named_parameters()]
    named = [(n, t) for n, t in named if t is not None]
    if not named:
        return None
    finite = torch.stack([torch.isfinite(t).all() for _, t in named]).tolist()  # one host read
    return next((n for (n, _), ok in zip(named, finite) if not ok), None)


def build_objects(config: ExperimentConfig, split: str | None = None) -> tuple[ObjectSet, object]:
    """(ObjectSet in the class order the model is trained with, the source of eval models: a
    PartLibrary, YCB model points or a BopDataset). `split`: the BOP split whose dataset gives the
    models (default the training split; the models are the dataset's, whichever split)."""
    d, t = config.data, config.targets
    if d.source == "synthetic":
        library = part_library(d)
        return ObjectSet.from_part_library(library, t.model_points, t.rot_points), library
    if d.source == "mvycb":
        from .mvycb import load_models, objects_from_models

        models = load_models(d.root, d.models_dir)
        return objects_from_models(models, d.obj_ids, t.model_points, t.rot_points), models
    from sdt6d_warp.data.bop import BopDataset

    dataset = BopDataset(d.root, split=split or d.train_split, sensors=d.sensors)
    return ObjectSet.from_bop(dataset, d.obj_ids, t.model_points, t.rot_points), dataset


def build_datasets(config: ExperimentConfig, objects: ObjectSet, device: str, library=None):
    d = config.data
    if d.source == "synthetic":
        gen_device = device if str(device).startswith("cuda") else "cpu"
        train = SyntheticScenes(d, d.train_seed, d.train_scenes, gen_device, library)
        val = SyntheticScenes(d, d.val_seed, d.val_scenes, gen_device, train.library) if d.val_scenes else None
        return train, val
    from torch.utils.data import Subset

    if d.source == "mvycb":
        from .mvycb import MvYcbScenes

        train, val = MvYcbScenes(d, d.train_split, objects), MvYcbScenes(d, d.val_split, objects)
    else:
        train, val = BopScenes(d, d.train_split, objects), BopScenes(d, d.val_split, objects)
    if not d.val_scenes:
        return train, None
    return train, Subset(val, range(min(d.val_scenes, len(val))))


@contextlib.contextmanager
def deterministic_algorithms(enabled: bool):
    """torch's deterministic algorithms inside the block when `enabled`; the process's setting after."""
    if not enabled:
        yield
        return
    before = torch.are_deterministic_algorithms_enabled()
    warn_only = torch.is_deterministic_algorithms_warn_only_enabled()
    torch.use_deterministic_algorithms(True, warn_only=True)
    try:
        yield
    finally:
        torch.use_deterministic_algorithms(before, warn_only=warn_only)


def lr_lambda(step: int, warmup: int, total: int, min_ratio: float) -> float:
    if warmup and step < warmup:
        return (step + 1) / warmup
    span = max(total - warmup, 1)
    progress = min(max(step - warmup, 0) / span, 1.0)
    return min_ratio + (1 - min_ratio) * 0.5 * (1 + math.cos(math.pi * progress))


@dataclass
class StepResult:
    step: int
    epoch: int
    terms: dict
    loss: float
    stats: dict = field(default_factory=dict)
    seconds: float = 0.0


class Trainer:
    def __init__(self, config: ExperimentConfig, out_dir: str | Path, device: str = "cpu",
                 resume: str | Path | None = None, progress: bool = True, tensorboard: bool = True,
                 dist_ctx: DistributedContext | None = None):
        self.config = config
        self.out_dir = Path(out_dir)
        self.device = torch.device(device)
        self.progress = progress
        self.dist = dist_ctx or DistributedContext()
        self.is_main = self.dist.is_main
        tc = config.train
        if self.device.type == "cpu":
            torch.set_num_threads(tc.cpu_threads)
        torch.manual_seed(tc.seed)
        np.random.seed(tc.seed % 2**32)
        self.objects, self.model_source = build_objects(config)
        self.objects = self.objects.to(self.device)
        self.model = SDT6D(config.model).to(self.device)
        # what the step calls: the model itself, or its DDP wrapper (gradient all-reduce only; the
        # pose head is unused during the RoI warm-up)
        self.net = self.model
        if self.dist.enabled:
            from torch.nn.parallel import DistributedDataParallel

            self.net = DistributedDataParallel(self.model, device_ids=[self.device.index] if self.device.type == "cuda"
                                               else None, find_unused_parameters=True)
        self.criterion = SDT6DCriterion(config.model, config.targets, self.objects)
        library = self.model_source if config.data.source == "synthetic" else None
        self.train_set, self.val_set = build_datasets(config, self.objects, str(self.device), library)
        self.batcher = Batcher(config.model, config.data, self.device, tc.seed)
        # steps_per_epoch counts single-process steps: N ranks share one epoch's scenes
        scenes_per_epoch = (tc.steps_per_epoch or max(len(self.train_set) // tc.batch_size, 1)) * tc.batch_size
        self.steps_per_epoch = steps_per_rank(scenes_per_epoch, tc.batch_size, self.dist.world_size)
        self.total_steps = tc.epochs * self.steps_per_epoch
        self.optimizer = torch.optim.AdamW(self.model.parameters(), lr=tc.lr, betas=tuple(tc.betas),
                                           weight_decay=tc.weight_decay)
        self.scheduler = torch.optim.lr_scheduler.LambdaLR(
            self.optimizer, lambda s: lr_lambda(s, tc.warmup_steps, self.total_steps, tc.min_lr_ratio))
        self.use_autocast, self.autocast_dtype = autocast_settings(self.device, tc.precision)
        self.scaler = torch.amp.GradScaler("cuda", enabled=self.device.type == "cuda" and tc.precision == "fp16")
        self.epoch, self.step_in_epoch, self.global_step = 0, 0, 0
        self.best = -math.inf
        self.history: list = []
        if resume is not None:
            self._restore(resume)
        self.writer = None
        if tensorboard and self.is_main:
            from torch.utils.tensorboard import SummaryWriter

            self.writer = SummaryWriter(str(self.out_dir / "tb"))
        if self.is_main:
            self.out_dir.mkdir(parents=True, exist_ok=True)
            atomic_write_text(self.out_dir / "config.yaml", dump_config(config))

    # ------------------------------------------------------------------------------------------
    # state
    def state(self) -> dict:
        return {
            "model": self.model.state_dict(), "optimizer": self.optimizer.state_dict(),
            "scheduler": self.scheduler.state_dict(), "scaler": self.scaler.state_dict(),
            "rng": ckpt.rng_state(), "epoch": self.epoch, "step_in_epoch": self.step_in_epoch,
            "global_step": self.global_step, "best": self.best, "history": self.history,
            "config": self.config.to_dict(),
        }

    def save(self, name: str = "last.pt") -> Path:
        path = self.out_dir / name
        if self.is_main:
            bad = first_non_finite(self.model)
            if bad is not None:  # the step checks make this unreachable; a checkpoint must never hold it
                raise NonFiniteLoss(f"weight '{bad}' is non-finite at step {self.global_step}; {path} not written")
            ckpt.save_checkpoint(path, self.state())
        return path

    def _restore(self, path) -> None:
        state = ckpt.load_resumable(path, self.config)  # on the CPU: load_state_dict moves tensors to the device
        self.model.load_state_dict(state["model"])
        self.optimizer.load_state_dict(state["optimizer"])
        self.scheduler.load_state_dict(state["scheduler"])
        self.scaler.load_state_dict(state["scaler"])
        ckpt.set_rng_state(state["rng"])
        self.epoch, self.step_in_epoch = int(state["epoch"]), int(state["step_in_epoch"])
        self.global_step, self.best = int(state["global_step"]), float(state["best"])
        self.history = list(state["history"])

    # ------------------------------------------------------------------------------------------
    # one step
    def epoch_generator(self, epoch: int) -> torch.Generator:
        return torch.Generator().manual_seed(self.config.train.seed * 1_000_003 + epoch)

    def epoch_order(self, epoch: int) -> list[int]:
        """This process's scenes of the epoch, in order: the seeded order of all ranks' scenes,
        every world_size-th from this rank's offset (one rank: all of it)."""
        g = self.epoch_generator(epoch)
        n = len(self.train_set)
        need = self.steps_per_epoch * self.config.train.batch_size * self.dist.world_size
        reps = -(-need // n)
        return shard(torch.cat([torch.randperm(n, generator=g) for _ in range(reps)])[:need].tolist(), self.dist)

    def stage(self, epoch: int) -> str:
        return "roi" if epoch < self.config.train.roi_warmup_epochs else "all"

    def train_step(self, scenes, epoch: int) -> StepResult:
        tc = self.config.train
        start = time.perf_counter()
        self.model.train()
        batch = self.batcher(scenes, epoch=epoch, train=True)
        stage = self.stage(epoch)
        instance = self.criterion.assign(batch.x, batch.gt)
        force = (instance >= 0) if epoch < tc.roi_warmup_epochs + tc.force_gt_epochs else None
        gen = torch.Generator(device="cpu").manual_seed(tc.seed * 7_919 + self.global_step)
        with torch.autocast(self.device.type, dtype=self.autocast_dtype, enabled=self.use_autocast):
            out = self.net(batch.x, force_keep=force, stages=stage)
        terms, stats = self.criterion(batch.x, out, batch.gt, instance, gen)
        values = torch.stack([v.detach().float() for v in terms.values()]).tolist()  # one host read per step
        failure = next((f"loss term '{name}' is {value} at step {self.global_step} (epoch {epoch}); "
                        f"scenes of the batch: {', '.join(batch.keys)}"
                        for name, value in zip(terms, values) if not math.isfinite(value)), None)
        failure = first_failure(failure, self.dist, self.device)  # every rank stops, or none
        if failure is not None:
            raise NonFiniteLoss(failure)
        loss = total_loss(terms, self.config.targets.loss_weights)
        self.optimizer.zero_grad(set_to_none=True)
        self.scaler.scale(loss).backward()
        self.scaler.unscale_(self.optimizer)
        params = [p for p in self.model.parameters() if p.grad is not None]
        grad_norm = torch.nn.utils.get_total_norm([p.grad for p in params])
        # fp16's GradScaler skips a step with non-finite gradients and lowers its scale; in fp32 and
        # bf16 such a step would write NaN weights: stop before clipping spreads the NaN to every
        # gradient (they are all-reduced, so every rank sees the same norm and stops together)
        if not self.scaler.is_enabled() and not math.isfinite(float(grad_norm)):
            raise NonFiniteLoss(f"gradient is non-finite at step {self.global_step} (epoch {epoch}), first in "
                                f"'{first_non_finite(self.model, grad=True)}'; scenes of the batch: "
                                f"{', '.join(batch.keys)}")
        torch.nn.utils.clip_grads_with_norm_(params, tc.grad_clip, grad_norm)
        self.scaler.step(self.optimizer)
        self.scaler.update()
        self.scheduler.step()
        term_values = dict(zip(terms, values))
        weighted = sum(self.config.targets.loss_weights[k] * v for k, v in term_values.items())
        return StepResult(self.global_step, epoch, term_values, weighted, stats, time.perf_counter() - start)

    # ------------------------------------------------------------------------------------------
    # the run
    def _log_step(self, r: StepResult) -> None:
        if self.writer is None or r.step % self.config.train.log_every:
            return
        for k, v in r.terms.items():
            self.writer.add_scalar(f"loss/{k}", v, r.step)
        self.writer.add_scalar("loss/total", r.loss, r.step)
        self.writer.add_scalar("lr", self.scheduler.get_last_lr()[0], r.step)
        for k, v in r.stats.items():
            self.writer.add_scalar(f"stats/{k}", float(v), r.step)
        if self.device.type == "cuda":
            self.writer.add_scalar("memory/peak_gb", torch.cuda.max_memory_allocated(self.device) / 2**30, r.step)

    def _log_line(self, r: StepResult) -> str:
        terms = " ".join(f"{k} {v:.4g}" for k, v in r.terms.items())
        mem = ""
        if self.device.type == "cuda":
            mem = f" peak {torch.cuda.max_memory_allocated(self.device) / 2**30:.2f} GiB"
        return (f"step {r.step} epoch {r.epoch} loss {r.loss:.4g} ({terms}) lr {self.scheduler.get_last_lr()[0]:.3g} "
                f"{self.config.train.batch_size / max(r.seconds, 1e-9):.2f} scenes/s{mem}")

    def fit(self, max_steps: int | None = None, time_limit: float | None = None) -> list[StepResult]:
        """Train until the configured epochs end, or `max_steps` more steps, or `time_limit`
        seconds have passed (a checkpoint is written when it stops early)."""
        with deterministic_algorithms(self.config.train.deterministic):
            return self._fit(max_steps, time_limit)

    def _fit(self, max_steps: int | None, time_limit: float | None) -> list[StepResult]:
        from torch.utils.data import DataLoader
        from tqdm import tqdm

        tc = self.config.train
        results: list[StepResult] = []
        began = time.perf_counter()
        workers = environment_workers(self.config.data.num_workers)
        if self.config.data.source == "synthetic" and self.device.type == "cuda":
            workers = 0  # the generator runs on the GPU in this process
        bar = tqdm(total=self.total_steps, initial=self.global_step, disable=not (self.progress and self.is_main),
                   desc="train", unit="step", dynamic_ncols=True)
        stopped = False
        while self.epoch < tc.epochs and not stopped:
            order = self.epoch_order(self.epoch)[self.step_in_epoch * tc.batch_size:]
            # the loader's own generator: its base seed must not come from the global one, which
            # a resumed run would then leave in another state than the uninterrupted run
            loader = DataLoader(self.train_set, batch_size=tc.batch_size, sampler=order, collate_fn=collate_scenes,
                                num_workers=workers, generator=self.epoch_generator(self.epoch))
            for scenes in loader:
                r = self.train_step(scenes, self.epoch)
                self.global_step += 1
                self.step_in_epoch += 1
                results.append(r)
                self._log_step(r)
                bar.update(1)
                if bar.disable and self.is_main and r.step % tc.log_every == 0:
                    print(self._log_line(r), flush=True)
                bar.set_postfix({**{k: f"{v:.3g}" for k, v in r.terms.items()},
                                 "scenes/s": f"{tc.batch_size / max(r.seconds, 1e-9):.2f}"}, refresh=False)
                if tc.checkpoint_every and self.global_step % tc.checkpoint_every == 0:
                    self.save()
                over = time_limit is not None and time.perf_counter() - began > time_limit
                if time_limit is not None and self.dist.enabled:  # every rank stops at rank 0's step
                    over = broadcast_from_main(over, self.dist)
                if (max_steps is not None and len(results) >= max_steps) or over:
                    stopped = True
                    break
            if stopped and self.step_in_epoch < self.steps_per_epoch:
                break
            self._end_epoch()
        bar.close()
        self.sync_buffers()
        self.save()
        return results

    def _plot(self) -> None:
        from .plot import plot_history

        if self.is_main:
            plot_history(self.history, self.out_dir / "validation.png",
                         title=f"validation on {len(self.val_set) if self.val_set is not None else 0} held-out scenes")

    def _end_epoch(self) -> None:
        tc = self.config.train
        finished = self.epoch
        self.epoch += 1
        self.step_in_epoch = 0
        record = {"epoch": finished, "step": self.global_step}
        if self.val_set is not None and tc.validate_every and (finished + 1) % tc.validate_every == 0 \
                and self.stage(finished) == "all":
            metrics = self.validate()
            record.update({k: v for k, v in metrics.items() if k != "per_threshold"})
            if self.is_main:
                print(f"validation after epoch {finished} (step {self.global_step}): " + ", ".join(
                    f"{k} {metrics[k]:.3f}" for k in ("AP", "AP25", "AP25mm", "roi_recall", "seconds_per_scene")
                    if k in metrics), flush=True)
            if self.writer is not None:
                for k in ("AP", "AP25", "AP25mm", "roi_recall"):
                    if k in metrics and metrics[k] == metrics[k]:
                        self.writer.add_scalar(f"val/{k}", metrics[k], self.global_step)
            value = metrics.get(tc.best_metric, float("nan"))
            if value == value and value > self.best:
                self.best = value
                self.history.append(record)
                self.save("best.pt")
                self.save()
                self._plot()
                return
        self.history.append(record)
        self.save()
        self._plot()

    def sync_buffers(self) -> None:
        """Rank 0's buffers (BatchNorm statistics) to every rank. DDP sends them at the start of
        each forward, so after a step each rank holds its own batch's update; validation and the
        end of a run must see one model."""
        if self.dist.enabled:
            import torch.distributed as dist

            for b in self.model.buffers():
                dist.broadcast(b, src=0)

    def validate(self) -> dict:
        """Validation figures, the same on every rank: each rank detects on its shard of the
        validation scenes, rank 0 scores them all and broadcasts the result."""
        from .predict import Predictor

        self.sync_buffers()
        predictor = Predictor(self.model, self.objects, self.config, self.device, batcher=self.batcher)
        indices = shard(list(range(len(self.val_set))), self.dist)
        part = predictor.collect(self.val_set, indices, progress=self.progress and self.is_main)
        parts = gather_to_main(part, self.dist)
        metrics = predictor.score(parts, self.model_source) if self.is_main else None
        return broadcast_from_main(metrics, self.dist)
