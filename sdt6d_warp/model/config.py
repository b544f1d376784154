"""Every hyperparameter of the SDT-6D network, its targets, losses and decoding, as validated data.

Configs are plain dataclasses (the PyTorch Lightning / torchvision habit: configs are data, not
code) read from and written to YAML mappings by `from_dict` / `to_dict`. Loading checks every key
and every type and names the offending key and the file, so a typo never falls back to a default.

Where the paper (Sec. 3.3-3.6) gives a number it is the default here (theta' = 10 theta, sigma_c = 6,
sigma_b = 4, loss weights 1, 3, 2, 3, 1); where it is silent the default is this project's choice,
noted beside the field. `ModelConfig` shapes the network, `TargetConfig` the ground truth and the
losses, `DecodeConfig` the votes -> poses step. Figures that chose a default are in the docstring of
the field's class and in benchmarks/RESULTS.md.
"""
from __future__ import annotations

import dataclasses
import math
import types
import typing
from dataclasses import dataclass, field
from typing import Any, Mapping

REPRESENTATIONS = ("tsdf", "pc")
TSDF_FEATURES = ("phi", "phi_weight")
NORMS = ("batch", "layer")
SIGMA_UNITS = ("mm", "fine", "coarse")
WINDOW_BRANCHES = ("small", "medium")
CLASS_WEIGHTINGS = ("none", "inverse_log")
ROPE_MIN_HEAD_DIM = 6  # one rotated pair of dims per axis x, y, z (model/attention.py, rope_frequencies)


class ConfigError(ValueError):
    """A config mapping with an unknown key, a wrong type or a value out of range."""


# ----------------------------------------------------------------------------------------------
# generic dataclass <-> mapping
# ----------------------------------------------------------------------------------------------
def _type_name(tp) -> str:
    return getattr(tp, "__name__", str(tp).replace("typing.", ""))


def _convert(value: Any, tp, where: str):
    """value checked against the annotation tp (bool, int, float, str, tuples, lists, Optional,
    dicts of str -> float, nested dataclasses); ints are accepted for floats, nothing else is cast."""
    origin = typing.get_origin(tp)
    args = typing.get_args(tp)
    if origin is typing.Union or origin is types.UnionType:
        if value is None and type(None) in args:
            return None
        others = [a for a in args if a is not type(None)]
        return _convert(value, others[0], where)
    if dataclasses.is_dataclass(tp):
        if isinstance(value, tp):
            return value
        if not isinstance(value, Mapping):
            raise ConfigError(f"{where}: expected a mapping for {tp.__name__}, got {type(value).__name__}")
        return from_dict(tp, value, where)
    if tp is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{where}: expected true/false, got {value!r}")
        return value
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{where}: expected an integer, got {value!r}")
        return value
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"{where}: expected a number, got {value!r}")
        return float(value)
    if tp is str:
        if not isinstance(value, str):
            raise ConfigError(f"{where}: expected a string, got {value!r}")
        return value
    if origin in (tuple, list):
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f"{where}: expected a list, got {value!r}")
        item = args[0] if args else Any
        items = [_convert(v, item, f"{where}[{i}]") if item is not Any else v for i, v in enumerate(value)]
        return tuple(items) if origin is tuple else items
    if origin is dict:
        if not isinstance(value, Mapping):
            raise ConfigError(f"{where}: expected a mapping, got {value!r}")
        kt, vt = args
        return {_convert(k, kt, f"{where} key"): _convert(v, vt, f"{where}.{k}") for k, v in value.items()}
    raise ConfigError(f"{where}: unsupported field type {_type_name(tp)}")


def from_dict(cls, data: Mapping, where: str = "config"):
    """An instance of dataclass `cls` from a mapping; unknown keys and wrong types raise ConfigError
    naming `where` (a file name and the key path)."""
    if not isinstance(data, Mapping):
        raise ConfigError(f"{where}: expected a mapping, got {type(data).__name__}")
    hints = typing.get_type_hints(cls)
    names = {f.name for f in dataclasses.fields(cls) if f.init}
    unknown = sorted(set(map(str, data)) - names)
    if unknown:
        raise ConfigError(f"{where}: unknown key(s) {unknown}; known keys: {sorted(names)}")
    kwargs = {k: _convert(v, hints[k], f"{where}: {k}") for k, v in data.items()}
    try:
        return cls(**kwargs)
    except ConfigError as exc:
        raise ConfigError(f"{where}: {exc}") from None


def to_dict(obj) -> dict:
    """A YAML-friendly mapping of a config dataclass (tuples become lists)."""
    def plain(v):
        if dataclasses.is_dataclass(v):
            return {f.name: plain(getattr(v, f.name)) for f in dataclasses.fields(v)}
        if isinstance(v, (tuple, list)):
            return [plain(x) for x in v]
        if isinstance(v, dict):
            return {k: plain(x) for k, x in v.items()}
        return v
    return plain(obj)


def differences(a, b, prefix: str = "") -> list[str]:
    """Dotted names of the fields where two configs of one class differ (for checkpoint checks)."""
    out = []
    for f in dataclasses.fields(a):
        va, vb = getattr(a, f.name), getattr(b, f.name)
        name = f"{prefix}{f.name}"
        if dataclasses.is_dataclass(va) and dataclasses.is_dataclass(vb):
            out += differences(va, vb, name + ".")
        elif va != vb:
            out.append(f"{name} ({va!r} vs {vb!r})")
    return out


def _check(cond: bool, message: str) -> None:
    if not cond:
        raise ConfigError(message)


def _positive(name: str, value) -> None:
    _check(value > 0 and math.isfinite(value), f"{name} must be positive, got {value!r}")


def _choice(name: str, value, choices) -> None:
    _check(value in choices, f"{name} must be one of {list(choices)}, got {value!r}")


# ----------------------------------------------------------------------------------------------
# the network
# ----------------------------------------------------------------------------------------------
@dataclass
class ModelConfig:
    """Shape of the network (paper Sec. 3.3-3.6).

    Input: `representation` "tsdf" (the sparse TSDF read-out P_sdf: the voxels' positions, and as
    features `tsdf_features`: "phi" alone or "phi_weight", phi and log(1 + observation weight);
    measured at 4 mm, 600 CPU steps, 20 held-out scenes: phi AP 0.488, phi_weight 0.071) or
    "pc" (the fused point cloud, features log(1 + count) + centroid offset, 4 channels),
    voxelised at `voxel_size` metres. `tsdf_max_abs_phi` keeps only TSDF voxels with
    |phi| <= it (1.0 keeps the whole band, as the paper).

    Stages: a stem of `stem_blocks` residual SubM blocks at theta; the RoI U-Net on the
    `coarse_factor` x coarser grid (`roi_channels` per level, a strided conv between levels,
    `roi_blocks` residual blocks per level); soft assignment a = sigmoid(roi_beta (h - roi_eps))
    of Eq. 5, coarse voxels with a > roi_kappa kept and their features scaled by a; the objectness
    and conditioned class heads on the lifted set I; adaptive top-K with
    K = clamp(count(p_obj > topk_tau), topk_min, topk_max) per scene, so K follows the scene;
    topk_max is a memory bound, not a typical K: generated bins (4 cameras 640x512, TSDF) hold
    27k / 55k / 71k object voxels at 10 / 25 / 40 parts at 2 mm and 199k / 243k at 25 / 40 parts
    at 1.25 mm (benchmarks/measure_topk.py), all under the default 2^18; the pose head's SubM
    workspace is bounded (ConvConfig) and its attention runs per window, so its memory grows
    linearly with K. The pose head of `pose_stages` x (residual SubM block, dual-window
    transformer block) runs on I'.
    """

    representation: str = "tsdf"
    voxel_size: float = 0.002
    tsdf_max_abs_phi: float = 1.0
    tsdf_features: str = "phi"
    num_classes: int = 8  # object classes; logits have num_classes + 1 channels, channel 0 background
    stem_channels: int = 32
    stem_blocks: int = 1
    coarse_factor: int = 10
    roi_channels: tuple[int, ...] = (32, 64, 96)
    roi_blocks: int = 1
    roi_beta: float = 10.0
    roi_eps: float = 0.02
    roi_kappa: float = 0.5
    obj_channels: int = 64
    obj_blocks: int = 2
    cls_hidden: int = 64
    topk_tau: float = 0.3
    topk_min: int = 256
    topk_max: int = 262144
    pose_channels: int = 64
    pose_stages: int = 2
    attn_heads: int = 4
    small_window: float = 0.016
    medium_window: float = 0.064
    window_branches: tuple[str, ...] = ("small", "medium")
    ffn_ratio: float = 2.0
    offset_unit: float = 0.01  # the translation head predicts offsets in units of this many metres
    norm: str = "batch"

    def __post_init__(self):
        _choice("representation", self.representation, REPRESENTATIONS)
        _positive("voxel_size", self.voxel_size)
        _choice("tsdf_features", self.tsdf_features, TSDF_FEATURES)
        _check(0 < self.tsdf_max_abs_phi <= 1, f"tsdf_max_abs_phi must be in (0, 1], got {self.tsdf_max_abs_phi}")
        for name in ("num_classes", "stem_channels", "coarse_factor", "obj_channels", "cls_hidden", "pose_channels",
                     "attn_heads", "topk_max"):
            _check(getattr(self, name) >= 1, f"{name} must be >= 1, got {getattr(self, name)}")
        for name in ("stem_blocks", "roi_blocks", "obj_blocks", "pose_stages", "topk_min"):
            _check(getattr(self, name) >= 0, f"{name} must be >= 0, got {getattr(self, name)}")
        _check(len(self.roi_channels) >= 1 and min(self.roi_channels) >= 1,
               f"roi_channels must list at least one positive width, got {self.roi_channels}")
        _check(self.topk_min <= self.topk_max, f"topk_min ({self.topk_min}) exceeds topk_max ({self.topk_max})")
        _positive("roi_beta", self.roi_beta)
        _check(0 <= self.roi_kappa < 1, f"roi_kappa must be in [0, 1), got {self.roi_kappa}")
        _check(0 <= self.topk_tau <= 1, f"topk_tau must be in [0, 1], got {self.topk_tau}")
        _check(self.pose_channels % self.attn_heads == 0,
               f"pose_channels ({self.pose_channels}) must be a multiple of attn_heads ({self.attn_heads})")
        # the pose head's 3-D rotary encoding rotates one pair of a head's dims per axis at least
        # (attention.rope_frequencies), so each head needs ROPE_MIN_HEAD_DIM channels
        head_dim = self.pose_channels // self.attn_heads
        _check(head_dim >= ROPE_MIN_HEAD_DIM,
               f"attn_heads ({self.attn_heads}) leaves pose_channels / attn_heads = {head_dim} channels a head; "
               f"the 3-D rotary encoding needs at least {ROPE_MIN_HEAD_DIM} (fewer heads or more pose_channels)")
        _positive("small_window", self.small_window)
        _positive("medium_window", self.medium_window)
        _check(len(self.window_branches) >= 1 and all(b in WINDOW_BRANCHES for b in self.window_branches)
               and len(set(self.window_branches)) == len(self.window_branches),
               f"window_branches must be distinct names of {list(WINDOW_BRANCHES)}, got {self.window_branches}")
        _positive("ffn_ratio", self.ffn_ratio)
        _positive("offset_unit", self.offset_unit)
        _choice("norm", self.norm, NORMS)

    @property
    def coarse_voxel_size(self) -> float:
        return self.voxel_size * self.coarse_factor

    @property
    def in_channels(self) -> int:
        if self.representation == "tsdf":
            return {"phi": 1, "phi_weight": 2}[self.tsdf_features]
        return 4


# ----------------------------------------------------------------------------------------------
# targets and losses
# ----------------------------------------------------------------------------------------------
def _default_loss_weights() -> dict:
    return {"roi": 1.0, "obj": 3.0, "cls": 2.0, "t": 3.0, "rot": 1.0}  # Eq. 9


@dataclass
class TargetConfig:
    """Ground truth and losses (paper Eq. 3, 4, 6, 9).

    object_distance: a fine voxel belongs to the instance whose posed model surface is nearest if
    it lies within this many metres (None: max(1.5 theta, 3 mm)).
    roi_sigma_center / roi_sigma_boundary: sigma_c, sigma_b of Eq. 3 in `roi_sigma_unit`
    ("mm", "fine" voxels or "coarse" voxels; the paper gives no unit). Measured with an exact RoI
    head (eps 0.02, see ModelConfig): fine voxels (12 / 8 mm at 2 mm) keep 99.8 % of the object
    voxels and drop 77 % of the background; mm (6 / 4 mm) keep only 78 %; coarse voxels (120 /
    80 mm) keep everything and drop nothing. Hence "fine".
    roi_focal_alpha / roi_focal_gamma: alpha and gamma of Eq. 4 (CornerNet's beta 4 and alpha 2).
    obj_focal_alpha / obj_focal_gamma: the objectness focal loss (RetinaNet 0.25, 2).
    class_weighting: "inverse_log" (ENet: w_c = 1 / ln(1.02 + f_c), f_c the class frequency over
    the batch's voxels of I) or "none".
    offset_beta: smooth-L1 transition in metres for the translation offsets.
    rot_points: model points per object in the Chamfer rotation loss; rot_max_voxels: object
    voxels of I' per batch that enter it (a uniform random subset when there are more).
    loss_weights: lambda of Eq. 9 per named loss term.
    """

    object_distance: float | None = None
    model_points: int = 2048  # surface samples per model for the nearest-surface assignment
    roi_sigma_center: float = 6.0
    roi_sigma_boundary: float = 4.0
    roi_sigma_unit: str = "fine"
    roi_focal_alpha: float = 4.0
    roi_focal_gamma: float = 2.0
    obj_focal_alpha: float = 0.25
    obj_focal_gamma: float = 2.0
    class_weighting: str = "inverse_log"
    offset_beta: float = 0.002
    rot_points: int = 256
    rot_max_voxels: int = 4096
    # "chamfer" (the paper's) or "symmetric" (nearest BOP symmetric equivalent). Measured with
    # cpu-small.yaml, 2,400 CPU steps, 20 held-out scenes: Chamfer AP 0.753 / AP25mm 0.643,
    # symmetric 0.760 / 0.663 at the same step (0.706 vs 0.634 validation AP at step 900). The
    # shipped training configs choose "symmetric"; the default stays the paper's.
    rot_loss: str = "chamfer"
    loss_weights: dict[str, float] = field(default_factory=_default_loss_weights)

    def __post_init__(self):
        if self.object_distance is not None:
            _positive("object_distance", self.object_distance)
        _check(self.model_points >= 16, f"model_points must be >= 16, got {self.model_points}")
        _positive("roi_sigma_center", self.roi_sigma_center)
        _positive("roi_sigma_boundary", self.roi_sigma_boundary)
        _choice("roi_sigma_unit", self.roi_sigma_unit, SIGMA_UNITS)
        _choice("class_weighting", self.class_weighting, CLASS_WEIGHTINGS)
        _positive("offset_beta", self.offset_beta)
        _check(self.rot_points >= 4, f"rot_points must be >= 4, got {self.rot_points}")
        _check(self.rot_loss in ("chamfer", "symmetric"), f"rot_loss must be 'chamfer' or 'symmetric', got {self.rot_loss!r}")
        _check(self.rot_max_voxels >= 1, f"rot_max_voxels must be >= 1, got {self.rot_max_voxels}")
        known = set(_default_loss_weights())
        _check(set(self.loss_weights) == known,
               f"loss_weights must name exactly {sorted(known)}, got {sorted(self.loss_weights)}")
        _check(all(w >= 0 for w in self.loss_weights.values()), "loss_weights must be >= 0")

    def object_distance_for(self, voxel_size: float) -> float:
        return self.object_distance if self.object_distance is not None else max(1.5 * voxel_size, 0.003)

    def sigma_metres(self, voxel_size: float, coarse_voxel_size: float) -> tuple[float, float]:
        unit = {"mm": 1e-3, "fine": voxel_size, "coarse": coarse_voxel_size}[self.roi_sigma_unit]
        return self.roi_sigma_center * unit, self.roi_sigma_boundary * unit


# ----------------------------------------------------------------------------------------------
# decoding
# ----------------------------------------------------------------------------------------------
@dataclass
class DecodeConfig:
    """Votes -> poses (paper Sec. 3.6): voxels of I' with p_obj > vote_tau vote for their object's
    centre; DBSCAN (eps = dbscan_eps_rel x the smallest object diameter, min_samples) groups the
    votes per scene; per cluster the top_fraction most confident voxels (p_obj x class
    probability, at least top_min) give the translation (mean vote) and the rotation (chordal
    mean); score = their mean confidence x (1 - exp(-cluster size / score_size_scale)).
    Refinement: icp_iterations of batched point-to-point ICP against the scene points within
    icp_radius_rel x diameter of the centre, correspondences up to icp_distance_rel x diameter."""

    vote_tau: float = 0.5
    dbscan_eps_rel: float = 0.1
    dbscan_min_samples: int = 5
    top_fraction: float = 0.5
    top_min: int = 3
    score_size_scale: float = 20.0
    max_per_scene: int = 100
    icp_iterations: int = 30
    icp_radius_rel: float = 0.75
    icp_distance_rel: float = 0.1

    def __post_init__(self):
        _check(0 <= self.vote_tau < 1, f"vote_tau must be in [0, 1), got {self.vote_tau}")
        _positive("dbscan_eps_rel", self.dbscan_eps_rel)
        _check(self.dbscan_min_samples >= 1, f"dbscan_min_samples must be >= 1, got {self.dbscan_min_samples}")
        _check(0 < self.top_fraction <= 1, f"top_fraction must be in (0, 1], got {self.top_fraction}")
        _check(self.top_min >= 1, f"top_min must be >= 1, got {self.top_min}")
        _positive("score_size_scale", self.score_size_scale)
        _check(self.max_per_scene >= 1, f"max_per_scene must be >= 1, got {self.max_per_scene}")
        _check(self.icp_iterations >= 0, f"icp_iterations must be >= 0, got {self.icp_iterations}")
        _positive("icp_radius_rel", self.icp_radius_rel)
        _positive("icp_distance_rel", self.icp_distance_rel)
