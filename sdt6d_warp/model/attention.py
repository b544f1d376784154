"""Dual-window sparse transformer block of the SDT-6D pose head (paper Sec. 3.5, Eq. 7-8).

The pose head interleaves sparse convolutions with DualWindowBlock: self-attention inside
non-overlapping cubic windows (SphereFormer style), in two branches, small windows for fine
geometry and medium windows for neighbourhood context, fused by a linear layer (2C -> C).

How the pieces fit:
  window_partition (sdt6d_warp.sparse) numbers the windows of a SparseTensor (never across
      batch elements) and sorts its voxels by window.
  bucket_windows   groups the windows by voxel count into half-octave buckets: a window of n
      voxels is padded to the smallest L in 1, 2, 3, 4, 6, 8, 12, 16, 24, ... (2**k and 3 * 2**k)
      with L >= n, so L < 1.5 n and the padded score elements, sum over buckets of windows * L^2,
      stay under 2.25 * sum_w n_w^2 (plain powers of two: 4x; on the benchmark's scene 1.6x
      instead of 2.2x for the medium windows, for 16 SDPA calls instead of 9 in the small
      branch). One global padding to the largest window costs windows * max n^2 (4.3x there).
      The voxels are laid out bucket by bucket ("slots"), each bucket one contiguous run; one
      host read fetches the bucket sizes.
  WindowAttention  projects q, k, v for all voxels at once, rotates q and k by the voxels'
      positions (RoPE), gathers each bucket into (windows, heads, L, head_dim) with padding at
      the end of each window and calls scaled_dot_product_attention with a boolean key mask
      (None where every window of the bucket is full). SDPA calls: one per bucket and chunk,
      O(log max n); no Python loop over windows or voxels. On the CPU a bucket is cut into
      chunks of windows whose (windows x heads x L x L) score tensor stays under a byte budget
      (in case SDPA takes its math path, which materialises the scores); on CUDA chunks only
      keep the batch under the flash / memory-efficient kernels' grid limits.
  DualWindowBlock  pre-norm residual block: x + fuse([attn_small(LN x), attn_medium(LN x)]),
      then x + FFN(LN x) (GELU, ratio 2).

Choices where the paper is silent:
  * Scaling: Eq. 8 writes softmax(q k^T); we use the standard softmax(q k^T / sqrt(head_dim)).
  * Position encoding: 3-D rotary embedding (RoPE). Each head's dims are split into three
    groups of pairs (x, y, z, as even as possible, x first); pair i of an axis group of m pairs
    is rotated by p_axis * base**(-i / m) (the standard RoPE frequencies base**(-2i / d_axis)),
    p being the voxel's position in voxels inside its window. A rotation by p_i on q and p_j on
    k makes q.k depend on p_i - p_j only, i.e. a relative position encoding like
    SphereFormer's contextual RPE, but with no per-pair bias table, so SDPA's flash kernels
    stay usable. Window-local positions (0..window-1) keep the angles small in float32/bf16;
    they give the same scores as absolute ones. pos_encoding="none" turns it off.
  * Windows are not shifted by default (the paper names none); `shift` allows Swin-style shifts.
  * With a single branch (the paper's ablation) there is no fusion layer.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn

from ..sparse.modules import SparseModule
from ..sparse.ops import WindowPartition, window_partition
from ..sparse.tensor import SparseTensor

POS_ENCODINGS = ("rope", "none")
BRANCHES = ("small", "medium")
# default byte budget of one SDPA call's (windows x heads x L x L) score tensor on the CPU
DEFAULT_SCORE_BUDGET_BYTES = 64 << 20
# window counts are below 2**31: bucket keys 2e (L = 2**e) and 2e - 1 (L = 3 * 2**(e - 2)), e <= 31
_MAX_BUCKETS = 64
# CUDA flash / memory-efficient SDPA: batch in a grid dimension (< 2**16), and flash's backward
# indexes batch * heads * round_up(L, 128) * max(head_dim, 32) elements with int32
_CUDA_MAX_BATCH = 65535
_CUDA_MAX_ELEMENTS = 2**31 - 1


def window_size_in_voxels(window_size: float, voxel_size: float | None) -> int:
    """max(1, round(window_size / voxel_size)); both in metres."""
    if voxel_size is None:
        raise ValueError("window attention needs x.voxel_size (metres) to turn window sizes in metres into "
                         "voxels; voxelize() sets it")
    return max(1, int(round(float(window_size) / float(voxel_size))))


def rope_frequencies(head_dim: int, base: float = 10000.0) -> tuple[torch.Tensor, torch.Tensor]:
    """(axis, frequency) of each rotated pair of a head's dims: head_dim // 2 pairs shared out
    over x, y, z (x first); pair i of an axis with m pairs turns at base**(-i / m) rad/voxel.
    An odd last dim is left unrotated."""
    pairs = head_dim // 2
    if pairs < 3:
        raise ValueError(f"3-D RoPE needs a head_dim of at least 6 (one pair per axis), got {head_dim}")
    per_axis = [pairs // 3 + (a < pairs % 3) for a in range(3)]
    axis = torch.cat([torch.full((m,), a, dtype=torch.long) for a, m in enumerate(per_axis)])
    freq = torch.cat([base ** (-torch.arange(m, dtype=torch.float64) / m) for m in per_axis])
    return axis, freq


def apply_rope(x: torch.Tensor, angles: torch.Tensor) -> torch.Tensor:
    """Rotate dim pairs (2i, 2i + 1) of x (N, H, D) by angles (N, P), P <= D // 2; computed in at
    least float32 and returned in x's dtype."""
    pairs = angles.shape[1]
    dtype = torch.promote_types(x.dtype, torch.float32)
    even, odd = x[..., : 2 * pairs].to(dtype).unflatten(-1, (pairs, 2)).unbind(-1)
    cos, sin = angles.to(dtype).cos()[:, None], angles.to(dtype).sin()[:, None]
    rotated = torch.stack((even * cos - odd * sin, even * sin + odd * cos), -1).flatten(-2)
    return torch.cat((rotated.to(x.dtype), x[..., 2 * pairs:]), -1)


@dataclass
class Bucket:
    """Windows padded to one length: windows window_start.. of the bucket order, slots
    slot_start.. (their voxels), attended `windows_per_call` windows per SDPA call."""

    length: int
    window_start: int
    windows: int
    slot_start: int
    voxels: int
    full: bool  # every window holds `length` voxels: no key mask needed
    windows_per_call: int

    @property
    def sdpa_calls(self) -> int:
        return math.ceil(self.windows / self.windows_per_call)


@dataclass
class WindowBuckets:
    """Windows of a partition regrouped by padded length (see the module docstring).

    Windows are re-ordered by (bucket, window id); their voxels take consecutive "slots" in that
    order. Tensors on the partition's device: window_counts / window_first_slot (W,) per window
    in bucket order; slot_window (N,) that window's bucket-order index for each slot, slot_rank
    (N,) the voxel's position in it, slot_row (N,) its input row; row_slot = inverse of slot_row.
    """

    partition: WindowPartition
    buckets: list[Bucket]
    window_counts: torch.Tensor
    window_first_slot: torch.Tensor
    slot_window: torch.Tensor
    slot_rank: torch.Tensor
    slot_row: torch.Tensor
    row_slot: torch.Tensor

    @property
    def padded_score_elements(self) -> int:
        """Score entries per head over all buckets: sum of windows * L^2."""
        return sum(b.windows * b.length**2 for b in self.buckets)

    @property
    def exact_score_elements(self) -> int:
        """sum over windows of n_w^2 (one host read)."""
        return int((self.window_counts**2).sum().item())

    @property
    def sdpa_calls(self) -> int:
        return sum(b.sdpa_calls for b in self.buckets)


def _windows_per_call(length: int, num_heads: int, head_dim: int, device: torch.device, score_bytes: int,
                      budget_bytes: int) -> int:
    if device.type == "cuda":
        per_window = num_heads * (-(-length // 128) * 128) * max(head_dim, 32)
        return max(1, min(_CUDA_MAX_BATCH, _CUDA_MAX_ELEMENTS // per_window))
    return max(1, budget_bytes // (num_heads * length * length * score_bytes))


def bucket_lengths(counts: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """(key, L) per window count n >= 1: L the smallest of 2**e, 3 * 2**(e - 2) that holds n; key
    2e or 2e - 1 respectively, ascending with L."""
    # frexp(n - 1) = m * 2**e with 0.5 <= m < 1: 2**e is the smallest power of two >= n (e = 0 for n = 1)
    exponent = torch.frexp((counts - 1).double()).exponent.long()
    three_quarters = (exponent >= 2) & (counts <= 3 << (exponent - 2).clamp(min=0))
    length = torch.where(three_quarters, 3 << (exponent - 2).clamp(min=0), 1 << exponent)
    return 2 * exponent - three_quarters.long(), length


def bucket_windows(partition: WindowPartition, num_heads: int, head_dim: int, score_bytes: int = 4,
                   budget_bytes: int = DEFAULT_SCORE_BUDGET_BYTES) -> WindowBuckets:
    """Group the windows of `partition` into half-octave buckets (one host read)."""
    counts = partition.counts
    device = counts.device
    num_voxels = partition.order.shape[0]
    key, length = bucket_lengths(counts)
    window_order = torch.sort(key, stable=True).indices
    window_counts = counts[window_order]
    window_first_slot = torch.cumsum(window_counts, 0) - window_counts
    slot_window = torch.repeat_interleave(torch.arange(len(counts), device=device), window_counts,
                                          output_size=num_voxels)
    slot_rank = torch.arange(num_voxels, device=device) - window_first_slot[slot_window]
    slot_row = partition.order[partition.offsets[window_order[slot_window]] + slot_rank]
    row_slot = torch.empty_like(slot_row)
    row_slot[slot_row] = torch.arange(num_voxels, device=device)

    stats = torch.zeros((3, _MAX_BUCKETS), dtype=torch.long, device=device)
    stats[0].scatter_add_(0, key, torch.ones_like(counts))
    stats[1].scatter_add_(0, key, counts)
    stats[2].scatter_add_(0, key, (counts == length).long())
    windows, voxels, full = stats.tolist()  # the one host read
    buckets, window_start, slot_start = [], 0, 0
    for k in range(_MAX_BUCKETS):  # over the <= 64 bucket lengths, not over windows
        if windows[k]:
            padded = 1 << (k // 2) if k % 2 == 0 else 3 << ((k + 1) // 2 - 2)
            per_call = _windows_per_call(padded, num_heads, head_dim, device, score_bytes, budget_bytes)
            buckets.append(Bucket(padded, window_start, windows[k], slot_start, voxels[k], full[k] == windows[k],
                                  per_call))
            window_start += windows[k]
            slot_start += voxels[k]
    return WindowBuckets(partition, buckets, window_counts, window_first_slot, slot_window, slot_rank, slot_row,
                         row_slot)


class WindowAttention(nn.Module):
    """Multi-head self-attention within non-overlapping cubic windows of one size (metres).

    forward(x: SparseTensor) -> (N, C) tensor, rows in x's order. The stages are public for
    introspection and for the benchmark's padded anchor: plan(x) -> WindowBuckets,
    project(x, plan) -> rotated q, k, v packed (N, 3, H, D), attend(qkv, plan) -> (N, C).
    """

    def __init__(self, channels: int, num_heads: int, window_size: float, pos_encoding: str = "rope",
                 attn_dropout: float = 0.0, shift: int = 0, rope_base: float = 10000.0,
                 score_budget_bytes: int = DEFAULT_SCORE_BUDGET_BYTES, bias: bool = True):
        super().__init__()
        if channels <= 0 or num_heads <= 0 or channels % num_heads:
            raise ValueError(f"channels ({channels}) must be a positive multiple of num_heads ({num_heads})")
        if pos_encoding not in POS_ENCODINGS:
            raise ValueError(f"pos_encoding must be one of {POS_ENCODINGS}, got {pos_encoding!r}")
        if not window_size > 0:
            raise ValueError(f"window_size must be positive (metres), got {window_size}")
        if not 0.0 <= attn_dropout < 1.0:
            raise ValueError(f"attn_dropout must be in [0, 1), got {attn_dropout}")
        self.channels, self.num_heads, self.head_dim = channels, num_heads, channels // num_heads
        self.window_size, self.shift, self.pos_encoding = float(window_size), shift, pos_encoding
        self.attn_dropout = float(attn_dropout)
        self.score_budget_bytes = int(score_budget_bytes)
        self.qkv = nn.Linear(channels, 3 * channels, bias=bias)
        self.proj = nn.Linear(channels, channels, bias=bias)
        if pos_encoding == "rope":
            axis, freq = rope_frequencies(self.head_dim, rope_base)
            self.register_buffer("rope_axis", axis, persistent=False)
            self.register_buffer("rope_freq", freq, persistent=False)

    def extra_repr(self) -> str:
        return (f"channels={self.channels}, num_heads={self.num_heads}, window_size={self.window_size}, "
                f"pos_encoding={self.pos_encoding!r}, shift={self.shift}")

    def window_voxels(self, x: SparseTensor) -> int:
        return window_size_in_voxels(self.window_size, x.voxel_size)

    def plan(self, x: SparseTensor) -> WindowBuckets:
        partition = window_partition(x, self.window_voxels(x), self.shift)
        score_bytes = max(4, x.features.element_size())
        return bucket_windows(partition, self.num_heads, self.head_dim, score_bytes, self.score_budget_bytes)

    def project(self, x: SparseTensor, plan: WindowBuckets) -> torch.Tensor:
        qkv = self.qkv(x.features).unflatten(-1, (3, self.num_heads, self.head_dim))
        if self.pos_encoding == "none":
            return qkv
        part = plan.partition
        size = torch.tensor(part.window_size, device=x.device)
        shift = torch.tensor(part.shift, device=x.device)
        local = x.indices[:, 1:].long() + shift - part.window_coords[part.window_id, 1:].long() * size
        dtype = torch.promote_types(x.features.dtype, torch.float32)
        angles = local.to(dtype)[:, self.rope_axis] * self.rope_freq.to(dtype)
        q, k, v = qkv.unbind(1)
        return torch.stack((apply_rope(q, angles), apply_rope(k, angles), v), 1)

    def attend(self, qkv: torch.Tensor, plan: WindowBuckets) -> torch.Tensor:
        dropout = self.attn_dropout if self.training else 0.0
        scale = self.head_dim**-0.5
        rows, valids = [], []
        for b in plan.buckets:
            windows = slice(b.window_start, b.window_start + b.windows)
            first = plan.window_first_slot[windows, None]
            position = torch.arange(b.length, device=qkv.device)
            valid = position < plan.window_counts[windows, None]
            # padding at each window's end reads the window's first voxel (finite, masked out as a key)
            rows.append(plan.slot_row[torch.where(valid, first + position, first)].flatten())
            valids.append(valid)
        # one gather for all buckets: its backward scatters into one (N, 3, H, D) buffer, not one per bucket
        padded = qkv[torch.cat(rows)].split([r.numel() for r in rows])
        pieces = []
        for b, gathered, valid in zip(plan.buckets, padded, valids):
            q, k, v = gathered.unflatten(0, (b.windows, b.length)).permute(2, 0, 3, 1, 4)  # (windows, H, L, D)
            mask = None if b.full else valid[:, None, None, :]
            out = []
            for start in range(0, b.windows, b.windows_per_call):  # over chunks, not windows
                chunk = slice(start, start + b.windows_per_call)
                out.append(F.scaled_dot_product_attention(
                    q[chunk], k[chunk], v[chunk], attn_mask=None if mask is None else mask[chunk],
                    dropout_p=dropout, scale=scale))
            out = out[0] if len(out) == 1 else torch.cat(out)
            out = out.transpose(1, 2).reshape(b.windows * b.length, self.channels)
            slots = slice(b.slot_start, b.slot_start + b.voxels)
            pieces.append(out[(plan.slot_window[slots] - b.window_start) * b.length + plan.slot_rank[slots]])
        return torch.cat(pieces)[plan.row_slot]

    def forward(self, x: SparseTensor) -> torch.Tensor:
        _check_input(self, x, self.channels)
        self.window_voxels(x)  # a missing voxel_size raises, also for an empty input
        if len(x) == 0:  # still through qkv, so every parameter gets its (zero) gradient
            v = self.qkv(x.features).unflatten(-1, (3, self.channels))[:, 2]
            return self.proj(v)
        plan = self.plan(x)
        return self.proj(self.attend(self.project(x, plan), plan))


class DualWindowBlock(SparseModule):
    """Pre-norm transformer block with small- and medium-window attention branches.

    f = f + fuse(concat_b WindowAttention_b(LayerNorm_b(f)))  (2C -> C linear: the paper's final MLP)
    f = f + FFN(LayerNorm(f)),  FFN = Linear(C, ffn_ratio C), GELU, Linear(ffn_ratio C, C)
    Returns x.replace_feature(f): same sites, kernel-map cache kept. branches=("small",) or
    ("medium",) runs one branch with no fusion layer (the paper's ablation).
    """

    def __init__(self, channels: int, num_heads: int = 4, small_window: float = 0.016,
                 medium_window: float = 0.064, ffn_ratio: float = 2.0, dropout: float = 0.0,
                 pos_encoding: str = "rope", branches=BRANCHES, attn_dropout: float = 0.0,
                 rope_base: float = 10000.0, score_budget_bytes: int = DEFAULT_SCORE_BUDGET_BYTES):
        super().__init__()
        branches = tuple(branches)
        if not branches or len(set(branches)) != len(branches) or not set(branches) <= set(BRANCHES):
            raise ValueError(f"branches must be distinct names from {BRANCHES}, got {branches}")
        if not ffn_ratio > 0:
            raise ValueError(f"ffn_ratio must be positive, got {ffn_ratio}")
        sizes = {"small": small_window, "medium": medium_window}
        self.channels, self.branches = channels, branches
        self.norms = nn.ModuleDict({b: nn.LayerNorm(channels) for b in branches})
        self.attentions = nn.ModuleDict({
            b: WindowAttention(channels, num_heads, sizes[b], pos_encoding, attn_dropout, rope_base=rope_base,
                               score_budget_bytes=score_budget_bytes)
            for b in branches})
        self.fuse = nn.Linear(len(branches) * channels, channels) if len(branches) > 1 else nn.Identity()
        self.drop = nn.Dropout(dropout)
        hidden = max(1, int(round(channels * ffn_ratio)))
        self.ffn_norm = nn.LayerNorm(channels)
        self.ffn = nn.Sequential(nn.Linear(channels, hidden), nn.GELU(), nn.Dropout(dropout),
                                 nn.Linear(hidden, channels), nn.Dropout(dropout))

    def forward(self, x: SparseTensor) -> SparseTensor:
        _check_input(self, x, self.channels)
        f = x.features
        z = torch.cat([self.attentions[b](x.replace_feature(self.norms[b](f))) for b in self.branches], 1)
        f = f + self.drop(self.fuse(z))
        f = f + self.ffn(self.ffn_norm(f))
        return x.replace_feature(f)


def _check_input(module: nn.Module, x, channels: int) -> None:
    if not isinstance(x, SparseTensor):
        raise TypeError(f"{type(module).__name__} expects a SparseTensor, got {type(x).__name__}")
    if x.features.shape[1] != channels:
        raise ValueError(f"{type(module).__name__}: input has {x.features.shape[1]} channels, expected {channels}")
