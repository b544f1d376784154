"""WindowAttention and DualWindowBlock against a dense per-window reference written out here:
windows grouped with Python dicts, q, k, v from the module's weights, RoPE from its formula,
softmax(q k^T / sqrt(d)) v per window and head in explicit loops, on every device."""
import math
from collections import defaultdict

import numpy as np
import pytest
import torch

from sdt6d_warp.model import attention as A
from sdt6d_warp.model.attention import DualWindowBlock, WindowAttention, apply_rope, rope_frequencies
from sdt6d_warp.sparse import SparseTensor

VOXEL = 0.002


def window_scene(rng, counts_per_batch, window=4, grid_windows=5, channels=24, dtype=torch.float64, device="cpu"):
    """Voxels in windows of `window` voxels: batch b gets one window per count in
    counts_per_batch[b] (distinct windows of a grid_windows^3 window grid, distinct sites)."""
    sites = []
    for b, counts in enumerate(counts_per_batch):
        cells = rng.choice(grid_windows**3, size=len(counts), replace=False)
        for cell, n in zip(cells, counts):
            corner = np.array(np.unravel_index(cell, (grid_windows,) * 3)) * window
            local = rng.choice(window**3, size=n, replace=False)
            xyz = corner + np.stack(np.unravel_index(local, (window,) * 3), 1)
            sites.append(np.concatenate([np.full((n, 1), b), xyz], 1))
    sites = np.concatenate(sites)[rng.permutation(sum(map(sum, counts_per_batch)))]
    features = torch.tensor(rng.normal(size=(len(sites), channels)), dtype=dtype, device=device)
    return SparseTensor(features, torch.tensor(sites, dtype=torch.int32, device=device),
                        [grid_windows * window] * 3, len(counts_per_batch), voxel_size=VOXEL, origin=(0.0, 0.0, 0.0))


def rotate_pairs(x, pos, base):
    """RoPE from its formula: head_dim // 2 pairs, split over x, y, z as evenly as possible (x
    first); pair i of an axis with m pairs turns by pos[axis] * base**(-i / m)."""
    pairs = x.shape[1] // 2
    out = x.copy()
    p = 0
    for axis in range(3):
        m = pairs // 3 + (1 if axis < pairs % 3 else 0)
        for i in range(m):
            angle = pos[:, axis] * base ** (-i / m)
            c, s = np.cos(angle), np.sin(angle)
            out[:, 2 * p] = x[:, 2 * p] * c - x[:, 2 * p + 1] * s
            out[:, 2 * p + 1] = x[:, 2 * p] * s + x[:, 2 * p + 1] * c
            p += 1
    return out


def reference(module: WindowAttention, x: SparseTensor, window: int, shift=0, base=10000.0):
    """Per-window dense attention with explicit loops; RoPE on absolute voxel positions (the
    scores depend on offsets only, so window-local positions must give the same)."""
    sites = x.indices.cpu().numpy().astype(np.int64)
    f = x.features.detach().cpu().double().numpy()
    w_qkv, b_qkv = (t.detach().cpu().double().numpy() for t in (module.qkv.weight, module.qkv.bias))
    w_out, b_out = (t.detach().cpu().double().numpy() for t in (module.proj.weight, module.proj.bias))
    c, h = module.channels, module.num_heads
    d = c // h
    groups = defaultdict(list)
    for row, site in enumerate(sites):
        groups[(site[0], *np.floor((site[1:] + shift) / window).astype(np.int64))].append(row)
    out = np.zeros_like(f)
    for rows in groups.values():
        qkv = f[rows] @ w_qkv.T + b_qkv
        pos = sites[rows, 1:].astype(np.float64)
        z = np.zeros((len(rows), c))
        for head in range(h):
            q, k, v = (qkv[:, part * c + head * d: part * c + (head + 1) * d] for part in range(3))
            if module.pos_encoding == "rope":
                q, k = rotate_pairs(q, pos, base), rotate_pairs(k, pos, base)
            scores = q @ k.T / math.sqrt(d)
            attn = np.exp(scores - scores.max(1, keepdims=True))
            z[:, head * d:(head + 1) * d] = (attn / attn.sum(1, keepdims=True)) @ v
        out[rows] = z @ w_out.T + b_out
    return out


MIXED_COUNTS = [[1, 1, 64, 7, 2, 33, 1, 12], [5, 1, 64, 64, 3], [17, 1, 40]]


@pytest.mark.parametrize("channels, heads, pos_encoding, dtype, shift, budget", [
    (24, 2, "rope", torch.float64, 0, A.DEFAULT_SCORE_BUDGET_BYTES),
    (28, 4, "rope", torch.float32, 0, A.DEFAULT_SCORE_BUDGET_BYTES),  # head_dim 7: last dim unrotated
    (24, 3, "rope", torch.float64, 2, 1),  # shifted windows; budget 1 byte: one window per SDPA call
    (24, 3, "none", torch.float64, 0, A.DEFAULT_SCORE_BUDGET_BYTES),
])
def test_window_attention_matches_per_window_reference(device, channels, heads, pos_encoding, dtype, shift, budget):
    torch.manual_seed(0)
    x = window_scene(np.random.default_rng(3), MIXED_COUNTS, channels=channels, dtype=dtype, device=device)
    attn = WindowAttention(channels, heads, 4 * VOXEL, pos_encoding=pos_encoding, shift=shift,
                           score_budget_bytes=budget).to(device=device, dtype=dtype)
    got = attn(x)
    assert got.shape == (len(x), channels) and got.dtype == dtype
    np.testing.assert_allclose(got.detach().cpu().double().numpy(), reference(attn, x, 4, shift), atol=1e-5, rtol=0)


def test_window_attention_gradients_match_finite_differences(device):
    torch.manual_seed(5)
    x = window_scene(np.random.default_rng(9), [[1, 4, 2], [3]], channels=12, dtype=torch.float64, device=device)
    attn = WindowAttention(12, 2, 4 * VOXEL).to(device=device, dtype=torch.float64)
    features = x.features.clone().requires_grad_(True)
    plan = attn.plan(x)  # the partition has no gradient: plan once, differentiate the rest
    torch.testing.assert_close(attn.proj(attn.attend(attn.project(x, plan), plan)), attn(x), atol=0, rtol=0)
    assert torch.autograd.gradcheck(lambda f: attn.proj(attn.attend(attn.project(x.replace_feature(f), plan), plan)),
                                    (features,))


def test_rope_scores_depend_only_on_offsets():
    rng = np.random.default_rng(0)
    axis, freq = rope_frequencies(16, 10000.0)
    assert axis.tolist() == [0, 0, 0, 1, 1, 1, 2, 2] and freq[:3].tolist() == pytest.approx([1, 10000 ** (-1 / 3),
                                                                                              10000 ** (-2 / 3)])
    q, k = (torch.tensor(rng.normal(size=(30, 2, 16))) for _ in range(2))
    pos = torch.tensor(rng.uniform(-20, 20, size=(30, 3)))

    def scores(pq, pk, qq=q, kk=k):
        rq = apply_rope(qq, pq[:, axis] * freq)
        rk = apply_rope(kk, pk[:, axis] * freq)
        return torch.einsum("ihd,jhd->hij", rq, rk)

    s = scores(pos, pos)
    shifted = pos + torch.tensor([3.7, -11.2, 0.45], dtype=torch.float64)
    torch.testing.assert_close(scores(shifted, shifted), s, atol=1e-10, rtol=0)
    # q_i rotated by the offset p_i - p_j alone, k_j not rotated: the same score for every pair
    for j in range(0, 30, 7):
        offset = pos - pos[j]
        torch.testing.assert_close(scores(offset, torch.zeros_like(pos), kk=k[j:j + 1].expand_as(k))[:, :, 0],
                                   s[:, :, j], atol=1e-10, rtol=0)
    assert not torch.allclose(s, torch.einsum("ihd,jhd->hij", q, k))  # it does rotate


def test_translation_by_whole_windows_leaves_outputs_unchanged(device):
    torch.manual_seed(1)
    x = window_scene(np.random.default_rng(4), MIXED_COUNTS, channels=24, dtype=torch.float32, device=device)
    attn = WindowAttention(24, 2, 4 * VOXEL).to(device)
    moved_indices = x.indices + torch.tensor([0, 8, 4, 12], dtype=torch.int32, device=device)
    moved = SparseTensor(x.features, moved_indices, [32, 28, 36], x.batch_size, voxel_size=VOXEL)
    torch.testing.assert_close(attn(moved), attn(x), atol=1e-6, rtol=0)
    # a shift by part of a window regroups the voxels: outputs change
    half = SparseTensor(x.features, x.indices + torch.tensor([0, 2, 0, 0], dtype=torch.int32, device=device),
                        [24, 20, 20], x.batch_size, voxel_size=VOXEL)
    assert not torch.allclose(attn(half), attn(x), atol=1e-3)


def test_windows_never_mix_batch_elements(device):
    torch.manual_seed(2)
    x = window_scene(np.random.default_rng(5), [[9, 1, 30, 64]], dtype=torch.float64, device=device)
    attn = WindowAttention(24, 2, 4 * VOXEL).to(device=device, dtype=torch.float64)
    alone = attn(x)
    other = window_scene(np.random.default_rng(10), [[64, 64, 3, 2, 50]], dtype=torch.float64, device=device)
    for sites1 in (x.indices, other.indices):  # sample 1 on sample 0's very sites, then on others
        sites1 = sites1.clone()
        sites1[:, 0] = 1
        features = torch.cat([x.features, 3 * torch.randn(len(sites1), 24, dtype=torch.float64, device=device)])
        indices = torch.cat([x.indices, sites1])
        shuffle = torch.randperm(len(indices), device=device)  # the two samples' rows interleaved
        both = SparseTensor(features[shuffle], indices[shuffle], x.spatial_shape, 2, voxel_size=VOXEL)
        out = torch.empty_like(features)
        out[shuffle] = attn(both)
        torch.testing.assert_close(out[: len(x)], alone, atol=1e-12, rtol=0)


def test_memory_is_per_bucket_not_global_padding(device, monkeypatch):
    """One big window among many small ones: each window padded to its bucket's length, not to the largest."""
    rng = np.random.default_rng(6)
    counts = [[900] + [1] * 150 + [2] * 60 + [3] * 40 + [5] * 20 + [70] * 3]
    x = window_scene(rng, counts, window=16, grid_windows=7, channels=16, dtype=torch.float32, device=device)
    heads = 2
    attn = WindowAttention(16, heads, 16 * VOXEL).to(device)
    plan = attn.plan(x)

    n = np.array(counts[0])
    # half-octave lengths 1, 2, 3, 4, 6, 8, 12, ...: the smallest one holding the window
    lengths = np.unique([2**e for e in range(12)] + [3 * 2**e for e in range(11)])
    length = lengths[np.searchsorted(lengths, n)]
    assert plan.padded_score_elements == int((length**2).sum())
    assert plan.exact_score_elements == int((n**2).sum())
    assert {b.length: b.windows for b in plan.buckets} == dict(zip(*np.unique(length, return_counts=True)))
    assert plan.padded_score_elements <= 2.25 * int((n**2).sum())  # L < 1.5 n
    assert plan.padded_score_elements * 3 < len(n) * n.max() ** 2  # global padding: windows x max n^2

    calls = []
    sdpa = A.F.scaled_dot_product_attention

    def recording_sdpa(q, k, v, **kw):
        calls.append(tuple(q.shape))
        return sdpa(q, k, v, **kw)

    monkeypatch.setattr(A.F, "scaled_dot_product_attention", recording_sdpa)
    attn(x)
    assert len(calls) == plan.sdpa_calls == len(plan.buckets)  # one call per bucket: no loop over windows
    assert sum(w * heads * l * l for w, _, l, _ in calls) == heads * plan.padded_score_elements

    if torch.device(device).type == "cpu":  # chunks of windows under the byte budget
        budget = 4 * heads * 70**2 * 4
        calls.clear()
        chunked = WindowAttention(16, heads, 16 * VOXEL, score_budget_bytes=budget).to(device)
        chunked.load_state_dict(attn.state_dict())
        chunked(x)
        assert len(calls) == chunked.plan(x).sdpa_calls > len(plan.buckets)
        assert all(w == 1 or w * heads * l * l * 4 <= budget for w, _, l, _ in calls)


def test_window_size_in_voxels_and_missing_voxel_size():
    assert A.window_size_in_voxels(0.016, 0.002) == 8
    assert A.window_size_in_voxels(0.064, 0.002) == 32
    assert A.window_size_in_voxels(0.016, 0.005) == 3
    assert A.window_size_in_voxels(0.0001, 0.002) == 1
    x = SparseTensor(torch.randn(3, 24), torch.zeros(3, 4, dtype=torch.int32), [4, 4, 4], 1)
    with pytest.raises(ValueError, match="voxel_size"):
        WindowAttention(24, 2, 0.016)(x)
    with pytest.raises(ValueError, match="head_dim of at least 6"):
        WindowAttention(16, 4, 0.016)
    with pytest.raises(ValueError, match="multiple of num_heads"):
        WindowAttention(24, 5, 0.016)


def block_scene(device, dtype=torch.float32, channels=32):
    """Two samples on a 32^3 grid at 2 mm: small windows (8 voxels) of 1 to 300 voxels, one or
    two medium windows (32 voxels) per sample."""
    return window_scene(np.random.default_rng(7), [[1, 300, 40, 6, 100], [2, 250, 1, 64]], window=8,
                        grid_windows=4, channels=channels, dtype=dtype, device=device)


def test_dual_window_block_shapes_gradients_and_cache(device):
    torch.manual_seed(3)
    x = block_scene(device)
    x.indice_dict["subm1"] = "a kernel map"
    x.features.requires_grad_(True)
    block = DualWindowBlock(32, num_heads=4).to(device)
    y = block(x)
    assert y.features.shape == (len(x), 32) and y.indices is x.indices and y.indice_dict is x.indice_dict
    assert block.fuse.in_features == 64
    (y.features ** 2).sum().backward()
    for name, p in block.named_parameters():
        assert p.grad is not None and torch.isfinite(p.grad).all() and p.grad.abs().sum() > 0, name
    assert torch.isfinite(x.features.grad).all() and x.features.grad.abs().sum() > 0


@pytest.mark.parametrize("branches", [("small",), ("medium",)])
def test_single_branch_block(device, branches):
    x = block_scene(device)
    block = DualWindowBlock(32, branches=branches).to(device)
    assert list(block.attentions) == list(branches) and isinstance(block.fuse, torch.nn.Identity)
    y = block(x)
    y.features.sum().backward()
    assert torch.isfinite(y.features).all()
    assert all(p.grad is not None for p in block.parameters())


def test_block_rejects_unknown_branches():
    with pytest.raises(ValueError, match="branches"):
        DualWindowBlock(32, branches=("large",))
    with pytest.raises(ValueError, match="branches"):
        DualWindowBlock(32, branches=())


def test_empty_input(device):
    x = SparseTensor(torch.zeros(0, 32, device=device, requires_grad=True),
                     torch.zeros(0, 4, dtype=torch.int32, device=device), [8, 8, 8], 1, voxel_size=VOXEL)
    block = DualWindowBlock(32).to(device)
    y = block(x)
    assert y.features.shape == (0, 32)
    y.features.sum().backward()
    assert WindowAttention(32, 4, 0.016).to(device)(x).shape == (0, 32)


def test_single_voxel_windows_return_the_projected_value(device):
    # a window of one voxel attends to itself only: output = proj(v), whatever the position
    x = window_scene(np.random.default_rng(8), [[1] * 12], channels=24, dtype=torch.float64, device=device)
    attn = WindowAttention(24, 2, 4 * VOXEL).to(device=device, dtype=torch.float64)
    v = attn.qkv(x.features)[:, 48:]
    torch.testing.assert_close(attn(x), attn.proj(v), atol=1e-12, rtol=0)


def test_autocast_bf16_close_to_float32(device):
    torch.manual_seed(4)
    x = block_scene(device)
    block = DualWindowBlock(32).to(device)
    want = block(x).features
    x.features.requires_grad_(True)
    with torch.autocast(device_type=torch.device(device).type, dtype=torch.bfloat16):
        got = block(x).features
    got.float().sum().backward()
    assert torch.isfinite(got).all() and torch.isfinite(x.features.grad).all()
    assert (got.float() - want).abs().max() < 0.1 * want.abs().max()
