"""Submanifold maps of sites in ascending (batch, x, y, z) order, which take the kernel that reads
z neighbours from the rows beside a hit, against the brute-force map and against the general
kernel on the same sites shuffled."""
import pytest
import torch

from sdt6d_warp.sparse.kernel_map import build_subm_map
from test_kernel_map import _brute_map, _sites, _transpose


def _ascending(idx):
    key = ((idx[:, 0].long() * 64 + idx[:, 1]) * 64 + idx[:, 2]) * 64 + idx[:, 3]
    return idx[torch.argsort(key)].contiguous()


@pytest.mark.parametrize("ks,dil,density", [(3, 1, 0.3), (3, 1, 0.9), ((1, 1, 3), 1, 0.5),
                                            ((5, 3, 3), (2, 1, 1), 0.4), (3, 2, 0.5)])
def test_ascending_sites_match_brute_force(device, ks, dil, density):
    _, shuffled = _sites(3, density=density)
    idx = _ascending(shuffled)
    k3 = (ks,) * 3 if isinstance(ks, int) else ks
    d3 = (dil,) * 3 if isinstance(dil, int) else dil
    pad = tuple((k // 2) * d for k, d in zip(k3, d3))
    ref = _brute_map(idx, idx, k3, (1, 1, 1), pad, d3)
    m = build_subm_map(idx.to(device), [7, 6, 5], 2, ks, dil)
    assert torch.equal(m.nbr_out.cpu(), ref)
    assert torch.equal(m.nbr_in.cpu(), _transpose(ref, len(idx)))
    # the shuffled sites (general kernel) give the same map up to the row permutation
    ms = build_subm_map(shuffled.to(device), [7, 6, 5], 2, ks, dil)
    rows = {tuple(r): i for i, r in enumerate(idx.tolist())}
    perm = torch.tensor([rows[tuple(r)] for r in shuffled.tolist()], dtype=torch.long)
    inv = torch.empty_like(perm)
    inv[perm] = torch.arange(len(perm))
    mapped = torch.where(ms.nbr_out >= 0, perm[ms.nbr_out.cpu().clamp(min=0).long()].int(), -1)
    assert torch.equal(mapped[inv], ref)
    # pair lists grouped by offset, ascending output row inside each offset
    pl = m.pairs(positions=True)
    k, o = (ref.t() >= 0).nonzero(as_tuple=True)  # offset-major, rows ascending within an offset
    assert torch.equal(pl.pair_out.cpu(), o.int())
    assert torch.equal(pl.pair_in.cpu(), ref[o, k])
    assert pl.offsets == [0] + torch.cumsum((ref >= 0).sum(0), 0).tolist()


def test_single_column_ends(device):
    # a z column crossing batch and column boundaries: row o +- 1 must not be taken for z +- 1
    idx = torch.tensor([[0, 0, 0, 3], [0, 0, 1, 0], [0, 1, 0, 4], [1, 0, 0, 0], [1, 0, 0, 1], [1, 0, 0, 2]],
                       dtype=torch.int32)
    ref = _brute_map(idx, idx, (3, 3, 3), (1, 1, 1), (1, 1, 1), (1, 1, 1))
    m = build_subm_map(idx.to(device), [2, 2, 5], 2, 3)
    assert torch.equal(m.nbr_out.cpu(), ref)
    assert torch.equal(m.nbr_in.cpu(), _transpose(ref, len(idx)))
