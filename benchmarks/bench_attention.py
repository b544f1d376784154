"""Benchmark of DualWindowBlock (sdt6d_warp.model.attention) against naive global padding.

Scene: about 30k voxels at 2 mm on surfaces like a bin scene's (a floor, tilted box faces,
spheres), one sample, C = 64, 4 heads, windows of 0.016 m (8 voxels) and 0.064 m (32 voxels).
Printed per branch: window count and the count histogram by bucket length. Timed, in
one run on one device: forward (no grad) and forward + backward of
  buckets  this project: windows padded to their half-octave bucket's length, one SDPA call
           per bucket (and chunk)
  padded   the anchor: the same block with every window padded to the largest count, one SDPA
           call per branch, where its (windows x heads x L_max^2) scores fit --naive-max-gb
The two outputs are compared (max abs difference). On CUDA the peak allocated memory of each
timed region is printed too; --amp runs both under bf16 autocast.

Usage: python benchmarks/bench_attention.py --device cpu|cuda:0 [--voxels N] [--repeats R] [--threads T] [--amp]
Both rows run the same torch ops on the same --threads CPU threads (default 1); CUDA regions
are synchronised.
"""
from __future__ import annotations

import argparse
import copy
import statistics
import time
from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F

from sdt6d_warp.model.attention import DualWindowBlock, WindowAttention
from sdt6d_warp.sparse import SparseTensor, WindowPartition, window_partition
from _common import device_name  # noqa: E402

VOXEL = 0.002


def surface_scene(target_voxels: int, seed: int = 0) -> np.ndarray:
    """(N, 3) int sites at 2 mm of a floor patch, box faces and spheres, about target_voxels of them."""
    rng = np.random.default_rng(seed)
    parts = []
    # floor patch, slightly tilted
    uv = rng.uniform(-0.09, 0.09, (400_000, 2))
    parts.append(np.stack([uv[:, 0], uv[:, 1], 0.03 * uv[:, 0] - 0.12], 1))
    for _ in range(5):  # boxes in random orientations: six faces each
        q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
        half = rng.uniform(0.01, 0.035, 3)
        p = rng.uniform(-1, 1, (60_000, 3)) * half
        face = rng.integers(0, 3, len(p))
        p[np.arange(len(p)), face] = rng.choice([-1, 1], len(p)) * half[face]
        parts.append(p @ q.T + rng.uniform([-0.07, -0.07, -0.1], [0.07, 0.07, -0.05]))
    for _ in range(4):
        d = rng.normal(size=(60_000, 3))
        radius = rng.uniform(0.01, 0.03)
        parts.append(radius * d / np.linalg.norm(d, axis=1, keepdims=True)
                     + rng.uniform([-0.07, -0.07, -0.1], [0.07, 0.07, -0.05]))
    sites = np.unique(np.floor(np.concatenate(parts) / VOXEL).astype(np.int64), axis=0)
    sites = sites[rng.permutation(len(sites))[:target_voxels]]
    return sites - sites.min(0)


@dataclass
class _PartitionOnly:
    partition: WindowPartition


class PaddedWindowAttention(WindowAttention):
    """The anchor: every window padded to the largest count, one SDPA call for all windows."""

    def plan(self, x):
        return _PartitionOnly(window_partition(x, self.window_voxels(x), self.shift))

    def attend(self, qkv, plan):
        index = plan.partition.padded_index()  # (W, L_max), -1 past each window's count
        valid = index >= 0
        q, k, v = qkv[index.clamp(min=0)].permute(2, 0, 3, 1, 4)
        out = F.scaled_dot_product_attention(q, k, v, attn_mask=valid[:, None, None, :], scale=self.head_dim**-0.5)
        z = out.new_empty(qkv.shape[0], self.channels)
        z[index[valid]] = out.transpose(1, 2)[valid].flatten(1)
        return z


def padded_copy(block: DualWindowBlock) -> DualWindowBlock:
    naive = copy.deepcopy(block)
    for name, attn in block.attentions.items():
        padded = PaddedWindowAttention(attn.channels, attn.num_heads, attn.window_size, attn.pos_encoding).to(
            next(attn.parameters()).device)
        padded.load_state_dict(attn.state_dict())
        naive.attentions[name] = padded
    return naive


def timed(fn, device: str, repeats: int) -> tuple[float, float, float | None]:
    """Medians after one warm-up: (wall ms, process CPU ms), and the peak CUDA MiB allocated
    during the calls (None on the CPU)."""
    cuda = device.startswith("cuda")
    sync = (lambda: torch.cuda.synchronize(torch.device(device))) if cuda else (lambda: None)
    fn()
    sync()
    if cuda:
        torch.cuda.reset_peak_memory_stats(torch.device(device))
    wall, cpu = [], []
    for _ in range(repeats):
        sync()
        t0, c0 = time.perf_counter(), time.process_time()
        fn()
        sync()
        wall.append((time.perf_counter() - t0) * 1e3)
        cpu.append((time.process_time() - c0) * 1e3)
    peak = torch.cuda.max_memory_allocated(torch.device(device)) / 2**20 if cuda else None
    return statistics.median(wall), statistics.median(cpu), peak


def describe_windows(block: DualWindowBlock, x: SparseTensor) -> dict[str, float]:
    """Print each branch's windows and count histogram; return its padded score size (GiB) for the anchor."""
    naive_gib = {}
    for name, attn in block.attentions.items():
        plan = attn.plan(x)
        counts = plan.window_counts
        largest = int(counts.max())
        print(f"branch {name}: window {attn.window_voxels(x)} voxels, {len(counts)} windows, counts "
              f"min {int(counts.min())} median {int(counts.median())} max {largest}")
        histogram = "  ".join(f"{b.length}:{b.windows}/{b.voxels}" for b in plan.buckets)
        print(f"  bucket L : windows / voxels   {histogram}")
        print(f"  score elements per head: exact sum n^2 {plan.exact_score_elements:,}, buckets "
              f"{plan.padded_score_elements:,}, global padding {len(counts) * largest**2:,}; "
              f"SDPA calls {plan.sdpa_calls}")
        naive_gib[name] = len(counts) * attn.num_heads * largest**2 * 4 / 2**30
    return naive_gib


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--voxels", type=int, default=30_000)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--threads", type=int, default=1,
                        help="torch CPU threads (0: torch's default); 1 keeps figures steady on a shared machine")
    parser.add_argument("--amp", action="store_true", help="bf16 autocast")
    parser.add_argument("--naive-max-gb", type=float, default=8.0,
                        help="skip the padded anchor when its fp32 score tensor would pass this")
    args = parser.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    device = args.device
    torch.manual_seed(0)
    sites = surface_scene(args.voxels)
    indices = torch.tensor(np.concatenate([np.zeros((len(sites), 1)), sites], 1), dtype=torch.int32, device=device)
    features = torch.randn(len(sites), 64, device=device)
    x = SparseTensor(features, indices, (sites.max(0) + 1).tolist(), 1, voxel_size=VOXEL, origin=(0.0, 0.0, 0.0))
    block = DualWindowBlock(64, num_heads=4).to(device)
    print(f"device: {device_name(device)}; torch {torch.__version__}, {torch.get_num_threads()} CPU threads; "
          f"{len(x)} voxels at {VOXEL * 1e3:.0f} mm, C=64, 4 heads, {'bf16 autocast' if args.amp else 'fp32'}")
    naive_gib = describe_windows(block, x)

    amp = torch.autocast(device_type=torch.device(device).type, dtype=torch.bfloat16, enabled=args.amp)
    grad_features = features.clone().requires_grad_(True)

    def forward(model):
        with torch.no_grad(), amp:
            return model(x).features

    def forward_backward(model):
        with amp:
            out = model(x.replace_feature(grad_features)).features
        out.float().square().mean().backward()

    rows = [("buckets", block)]
    if max(naive_gib.values()) <= args.naive_max_gb:
        naive = padded_copy(block)
        diff = (forward(block).float() - forward(naive).float()).abs().max().item()
        rows.append(("padded", naive))
        print(f"padded anchor: largest score tensor {max(naive_gib.values()):.2f} GiB; outputs differ by {diff:.2e}")
    else:
        print(f"padded anchor skipped: its score tensor would take {max(naive_gib.values()):.1f} GiB "
              f"(> --naive-max-gb {args.naive_max_gb})")
    cuda = device.startswith("cuda")
    print(f"{'row':<10}{'fwd ms':>10}{'fwd+bwd ms':>12}" + (f"{'fwd MiB':>10}{'fwd+bwd MiB':>13}" if cuda else
                                                          f"{'fwd cpu ms':>12}{'fwd+bwd cpu ms':>16}"))
    for name, model in rows:
        fwd_ms, fwd_cpu, fwd_peak = timed(lambda: forward(model), device, args.repeats)
        train_ms, train_cpu, train_peak = timed(lambda: forward_backward(model), device, args.repeats)
        extra = f"{fwd_peak:>10.0f}{train_peak:>13.0f}" if cuda else f"{fwd_cpu:>12.1f}{train_cpu:>16.1f}"
        print(f"{name:<10}{fwd_ms:>10.1f}{train_ms:>12.1f}{extra}")


if __name__ == "__main__":
    main()
