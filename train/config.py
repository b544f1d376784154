"""The experiment config: model, targets, decoding, data and optimisation, as one YAML file.

    model:   ModelConfig    (sdt6d_warp.model.config)
    targets: TargetConfig
    decode:  DecodeConfig
    data:    DataConfig     (below: where scenes come from, augmentation)
    train:   TrainConfig    (below: epochs, optimiser, schedule, precision, checkpoints)

`load_config(path)` validates everything on load: an unknown key or a wrong type is a ConfigError
naming the key path and the file. A key may be left out (its default holds). `--set key=value`
overrides on the command line use the same paths (e.g. train.epochs=2). Shipped configs live in
train/configs/ and are found by bare name (e.g. "tiny.yaml").
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml

from sdt6d_warp.data.parts import PART_NAMES
from sdt6d_warp.model.config import (ConfigError, DecodeConfig, ModelConfig, TargetConfig, from_dict, to_dict)

CONFIG_DIR = Path(__file__).resolve().parent / "configs"
SOURCES = ("synthetic", "bop", "mvycb")
PRECISIONS = ("fp32", "bf16", "fp16")


def _check(cond: bool, message: str) -> None:
    if not cond:
        raise ConfigError(message)


@dataclass
class DataConfig:
    """Scenes for training and validation.

    source "synthetic": scenes generated on the fly (sdt6d_warp.data.synth.SceneGenerator) from
    `train_seed` (scene indices 0..train_scenes-1) and `val_seed` (never the same seed); parts
    (PartLibrary names, None = all), num_objects (min, max) per bin, cameras, image_size (W, H).
    source "bop": BopDataset(root, train_split / val_split, sensors); obj_ids the objects the model
    knows (None = every object in models_info.json); val_scenes: the first that many groups of
    the validation split (0: no validation).
    source "mvycb": MV-YCB SymMovCam under root (splits "train" / "val" of image_sets/), the
    views `frames` of each sequence, model points from models_dir (YCB-Video layout).

    Augmentation (training only; the same transform moves the input and the GT): a rotation of
    the world about the gravity axis (z) by a uniform angle, a tilt up to tilt_deg about a random
    horizontal axis, view dropout keeping a random subset of at least min_views views (the
    reference view always stays), additive Gaussian depth noise of depth_noise metres.
    cache_dir: fused inputs cached as .npz keyed by scene, views, voxel size and representation
    (only where neither view dropout nor depth noise changes the fusion).
    """

    source: str = "synthetic"
    parts: list[str] | None = None
    num_objects: tuple[int, ...] = (8, 20)
    cameras: int = 4
    image_size: tuple[int, ...] = (640, 512)
    train_seed: int = 0
    train_scenes: int = 1000
    val_seed: int = 1000
    val_scenes: int = 20
    root: str | None = None
    train_split: str = "train_pbr"
    val_split: str = "val"
    sensors: list[str] | None = None
    obj_ids: list[int] | None = None
    exclude_obj_ids: list[int] = field(default_factory=list)
    models_dir: str | None = None
    frames: list[int] = field(default_factory=lambda: [50, 51, 52])
    rotate_z: bool = True
    tilt_deg: float = 5.0
    view_dropout: float = 0.0  # probability of dropping each non-reference view
    min_views: int = 2
    depth_noise: float = 0.0
    num_workers: int = 0
    cache_dir: str | None = None

    def __post_init__(self):
        _check(self.source in SOURCES, f"source must be one of {list(SOURCES)}, got {self.source!r}")
        if self.parts is not None:
            unknown = [p for p in self.parts if p not in PART_NAMES]
            _check(not unknown, f"parts: unknown part name(s) {unknown}; known: {list(PART_NAMES)}")
            _check(len(self.parts) >= 1 and len(set(self.parts)) == len(self.parts),
                   f"parts must name at least one part, each once, got {self.parts}")
        if self.obj_ids is not None:
            _check(len(self.obj_ids) >= 1 and len(set(self.obj_ids)) == len(self.obj_ids),
                   f"obj_ids must list at least one object id, each once, got {self.obj_ids}")
        _check(len(self.num_objects) == 2 and 1 <= self.num_objects[0] <= self.num_objects[1],
               f"num_objects must be [min, max] with 1 <= min <= max, got {list(self.num_objects)}")
        _check(self.cameras >= 1, f"cameras must be >= 1, got {self.cameras}")
        _check(len(self.image_size) == 2 and min(self.image_size) >= 8,
               f"image_size must be [W, H] of at least 8 pixels, got {list(self.image_size)}")
        _check(self.train_scenes >= 1 and self.val_scenes >= 0, "train_scenes must be >= 1 and val_scenes >= 0")
        _check(self.source != "synthetic" or self.train_seed != self.val_seed,
               f"val_seed must differ from train_seed ({self.train_seed}) so validation scenes are never trained on")
        _check(self.source == "synthetic" or self.root is not None, f"source {self.source!r} needs root (the dataset folder)")
        _check(self.source != "mvycb" or self.models_dir is not None, "source 'mvycb' needs models_dir (YCB-Video models)")
        _check(0 <= self.tilt_deg <= 45, f"tilt_deg must be in [0, 45], got {self.tilt_deg}")
        _check(0 <= self.view_dropout < 1, f"view_dropout must be in [0, 1), got {self.view_dropout}")
        _check(self.min_views >= 1, f"min_views must be >= 1, got {self.min_views}")
        _check(self.depth_noise >= 0, f"depth_noise must be >= 0, got {self.depth_noise}")
        _check(self.num_workers >= 0, f"num_workers must be >= 0, got {self.num_workers}")


@dataclass
class TrainConfig:
    """Optimisation (paper Sec. 4.2 where it speaks: 1 RoI warm-up epoch, then joint training).

    steps_per_epoch: batches per epoch (None: train_scenes / batch_size). AdamW (lr, weight_decay,
    betas) with a linear warm-up of warmup_steps and a cosine decay to min_lr_ratio x lr over
    all steps. force_gt_epochs: epochs (after the warm-up) in which top-K also keeps the GT object
    voxels it missed. precision: fp32, or bf16 / fp16 autocast on CUDA (fp16 with a GradScaler).
    deterministic: the sparse engine's fixed-order sums are always on; this also asks torch for
    deterministic algorithms during fit(), which an exact resume on a multi-threaded CPU needs
    (torch's backward of an indexed gather otherwise adds in thread order). checkpoint_every:
    steps between mid-epoch checkpoints (0: epoch ends only). validate_every: epochs between
    validations (0: never).
    """

    epochs: int = 20
    roi_warmup_epochs: int = 1
    force_gt_epochs: int = 3
    batch_size: int = 1
    steps_per_epoch: int | None = None
    lr: float = 1e-3
    min_lr_ratio: float = 0.05
    weight_decay: float = 1e-4
    betas: tuple[float, ...] = (0.9, 0.999)
    warmup_steps: int = 100
    grad_clip: float = 10.0
    precision: str = "bf16"
    seed: int = 0
    deterministic: bool = False
    checkpoint_every: int = 0
    validate_every: int = 1
    log_every: int = 10
    best_metric: str = "AP"
    cpu_threads: int = 1  # torch threads on the CPU: the sparse layers' small matmuls gain little from
    # more, and spinning threads slowed a CPU step from 0.5 s to 5-19 s on two shared cores (measured)

    def __post_init__(self):
        _check(self.cpu_threads >= 1, f"cpu_threads must be >= 1, got {self.cpu_threads}")
        _check(self.epochs >= 1, f"epochs must be >= 1, got {self.epochs}")
        _check(0 <= self.roi_warmup_epochs < self.epochs or self.epochs == self.roi_warmup_epochs == 1,
               f"roi_warmup_epochs must be below epochs ({self.epochs}), got {self.roi_warmup_epochs}")
        _check(self.force_gt_epochs >= 0, f"force_gt_epochs must be >= 0, got {self.force_gt_epochs}")
        _check(self.batch_size >= 1, f"batch_size must be >= 1, got {self.batch_size}")
        _check(self.steps_per_epoch is None or self.steps_per_epoch >= 1, "steps_per_epoch must be >= 1 or null")
        _check(self.lr > 0 and math.isfinite(self.lr), f"lr must be positive, got {self.lr}")
        _check(0 <= self.min_lr_ratio <= 1, f"min_lr_ratio must be in [0, 1], got {self.min_lr_ratio}")
        _check(len(self.betas) == 2 and all(0 <= b < 1 for b in self.betas), f"betas must be two values in [0, 1)")
        _check(self.warmup_steps >= 0 and self.grad_clip > 0, "warmup_steps must be >= 0 and grad_clip > 0")
        _check(self.precision in PRECISIONS, f"precision must be one of {list(PRECISIONS)}, got {self.precision!r}")
        _check(self.checkpoint_every >= 0 and self.validate_every >= 0 and self.log_every >= 1,
               "checkpoint_every and validate_every must be >= 0, log_every >= 1")


@dataclass
class ExperimentConfig:
    model: ModelConfig = field(default_factory=ModelConfig)
    targets: TargetConfig = field(default_factory=TargetConfig)
    decode: DecodeConfig = field(default_factory=DecodeConfig)
    data: DataConfig = field(default_factory=DataConfig)
    train: TrainConfig = field(default_factory=TrainConfig)

    def __post_init__(self):
        # the class head has one channel per object the data names; a mismatch would fail deep in
        # the loss (or silently leave channels untrained), so it is refused here
        known = self.known_object_count()
        _check(known is None or self.model.num_classes == known,
               f"model.num_classes is {self.model.num_classes} but the data names {known} objects "
               f"({self._object_source()}); they must agree")

    def known_object_count(self) -> int | None:
        """How many objects the data section names (None: only the dataset on disk knows)."""
        d = self.data
        if d.source == "synthetic":
            return len(d.parts) if d.parts is not None else len(PART_NAMES)
        return len(d.obj_ids) if d.obj_ids is not None else None

    def _object_source(self) -> str:
        d = self.data
        if d.source == "synthetic":
            return f"data.parts {d.parts}" if d.parts is not None else f"all {len(PART_NAMES)} parts (data.parts null)"
        return f"data.obj_ids {d.obj_ids}"

    def to_dict(self) -> dict:
        return to_dict(self)


def autocast_settings(device, precision: str) -> tuple[bool, "object"]:
    """(enabled, dtype) of torch.autocast for a precision: bf16 / fp16 on CUDA, none elsewhere."""
    import torch

    enabled = torch.device(device).type == "cuda" and precision != "fp32"
    return enabled, torch.bfloat16 if precision == "bf16" else torch.float16


def resolve_config_path(path: str | Path) -> Path:
    """A path as given, else a shipped config of that name in train/configs/."""
    p = Path(path)
    if p.is_file():
        return p
    shipped = CONFIG_DIR / p.name
    if p.parent == Path(".") and shipped.is_file():
        return shipped
    names = sorted(q.name for q in CONFIG_DIR.glob("*.yaml"))
    raise FileNotFoundError(f"config {path}: no such file (shipped configs: {', '.join(names)})")


def _set(mapping: dict, dotted: str, value: Any, where: str) -> None:
    keys = dotted.split(".")
    node = mapping
    for k in keys[:-1]:
        node = node.setdefault(k, {})
        if not isinstance(node, dict):
            raise ConfigError(f"{where}: {dotted}: {k} is not a section")
    node[keys[-1]] = value


def config_from_mapping(data: dict, where: str) -> ExperimentConfig:
    return from_dict(ExperimentConfig, data or {}, where)


def load_config(path: str | Path, overrides: list[str] | None = None) -> ExperimentConfig:
    """Read and validate a YAML config; overrides are "section.key=value" (value parsed as YAML)."""
    p = resolve_config_path(path)
    try:
        data = yaml.safe_load(p.read_text()) or {}
    except yaml.YAMLError as exc:
        raise ConfigError(f"{p}: not valid YAML ({' '.join(str(exc).split())})") from None
    if not isinstance(data, dict):
        raise ConfigError(f"{p}: expected a mapping of sections, got {type(data).__name__}")
    for item in overrides or []:
        if "=" not in item:
            raise ConfigError(f"override {item!r}: expected section.key=value")
        key, value = item.split("=", 1)
        try:
            parsed = yaml.safe_load(value)
        except yaml.YAMLError as exc:
            reason = " ".join(str(exc).split())
            raise ConfigError(f"override {item!r}: the value is not valid YAML ({reason})") from None
        _set(data, key.strip(), parsed, f"override {item!r}")
    # an error names the file and, where there are any, the overrides (the key may come from either)
    where = str(p) if not overrides else f"{p} with --set {' '.join(overrides)}"
    return config_from_mapping(data, where)


def dump_config(config: ExperimentConfig) -> str:
    return yaml.safe_dump(config.to_dict(), sort_keys=False)
