"""Kernel maps against a brute-force map (Python dict over sites) and the dense occupancy conv."""
import itertools

import pytest
import torch
import torch.nn.functional as F

from sdt6d_warp.sparse.kernel_map import build_conv_map, build_subm_map, conv_output_shape


def _sites(seed, shape=(7, 6, 5), batch=2, density=0.3):
    g = torch.Generator().manual_seed(seed)
    occ = torch.rand(batch, *shape, generator=g) < density
    occ[1, 0, 0, 0] = True  # a corner and a far face: boundary sites
    occ[0, -1, :, -1] = True
    idx = occ.nonzero().int()
    return occ, idx[torch.randperm(len(idx), generator=g)].contiguous()


def _brute_map(idx, out_idx, ks, st, pad, dil):
    """nbr_out[o, k] = row of the input at o*s - p + k*d, by a dict of the sites."""
    rows = {tuple(r): i for i, r in enumerate(idx.tolist())}
    table = []
    for b, x, y, z in out_idx.tolist():
        table.append([rows.get((b, x * st[0] - pad[0] + a * dil[0], y * st[1] - pad[1] + c * dil[1],
                                z * st[2] - pad[2] + e * dil[2]), -1)
                      for a, c, e in itertools.product(range(ks[0]), range(ks[1]), range(ks[2]))])
    return torch.tensor(table, dtype=torch.int32).reshape(len(out_idx), ks[0] * ks[1] * ks[2])


def _transpose(nbr_out, n_in):
    nbr_in = torch.full((n_in, nbr_out.shape[1]), -1, dtype=torch.int32)
    o, k = (nbr_out >= 0).nonzero(as_tuple=True)
    nbr_in[nbr_out[o, k].long(), k] = o.int()
    return nbr_in


@pytest.mark.parametrize("ks,dil", [(3, 1), (3, 2), (1, 1), ((3, 1, 5), (1, 2, 1))])
def test_subm_map_matches_brute_force(device, ks, dil):
    _, idx = _sites(0)
    m = build_subm_map(idx.to(device), [7, 6, 5], 2, ks, dil)
    k3 = (ks,) * 3 if isinstance(ks, int) else ks
    d3 = (dil,) * 3 if isinstance(dil, int) else dil
    pad = tuple((k // 2) * d for k, d in zip(k3, d3))
    ref = _brute_map(idx, idx, k3, (1, 1, 1), pad, d3)
    assert torch.equal(m.nbr_out.cpu(), ref)
    assert torch.equal(m.nbr_in.cpu(), _transpose(ref, len(idx)))
    assert torch.equal(m.out_indices.cpu(), idx)
    # the centre offset is the identity
    centre = m.kernel_volume // 2
    assert torch.equal(m.nbr_out[:, centre].cpu(), torch.arange(len(idx), dtype=torch.int32))


@pytest.mark.parametrize("ks,st,pad,dil", [(3, 2, 1, 1), (2, 2, 0, 1), (3, 1, 0, 2), (3, 2, 0, 1),
                                           (2, 1, 1, 1), (1, 2, 0, 1), (3, 2, 1, 2)])
def test_conv_map_sites_and_pairs(device, ks, st, pad, dil):
    occ, idx = _sites(ks + 10 * st + 100 * pad)
    shape = [7, 6, 5]
    m = build_conv_map(idx.to(device), shape, 2, ks, st, pad, dil)
    dense = F.conv3d(occ.float()[:, None], torch.ones(1, 1, ks, ks, ks), stride=st, padding=pad, dilation=dil)
    assert m.out_spatial_shape == list(dense.shape[2:])
    # the exact spconv site set, in lexicographic (batch, x, y, z) order
    assert torch.equal(m.out_indices.cpu(), (dense[:, 0] > 0).nonzero().int())
    k3 = (ks,) * 3
    ref = _brute_map(idx, m.out_indices.cpu(), k3, (st,) * 3, (pad,) * 3, (dil,) * 3)
    assert torch.equal(m.nbr_out.cpu(), ref)
    assert torch.equal(m.nbr_in.cpu(), _transpose(ref, len(idx)))


def test_pair_lists_match_table(device):
    _, idx = _sites(4)
    m = build_conv_map(idx.to(device), [7, 6, 5], 2, 3, 2, 1, 1)
    pl = m.pairs(positions=True)
    nbr = m.nbr_out.cpu()
    o, k = (nbr.t() >= 0).nonzero(as_tuple=True)[1], (nbr.t() >= 0).nonzero(as_tuple=True)[0]
    # offset-major, ascending output within an offset
    assert torch.equal(pl.pair_out.cpu(), o.int())
    assert torch.equal(pl.pair_in.cpu(), nbr[o, k])
    counts = torch.bincount(k, minlength=m.kernel_volume)
    assert pl.offsets == [0] + torch.cumsum(counts, 0).tolist()
    p = torch.arange(len(o), dtype=torch.int32)
    pos_out = torch.full_like(nbr, -1)
    pos_out[o, k] = p
    assert torch.equal(pl.pos_out.cpu(), pos_out)
    pos_in = torch.full((len(idx), m.kernel_volume), -1, dtype=torch.int32)
    pos_in[nbr[o, k].long(), k] = p
    assert torch.equal(pl.pos_in.cpu(), pos_in)
    bare = build_conv_map(idx.to(device), [7, 6, 5], 2, 3, 2, 1, 1).pairs()
    assert bare.pos_out is None and torch.equal(bare.pair_in, pl.pair_in) and bare.offsets == pl.offsets


def test_maps_are_deterministic(device):
    _, idx = _sites(5, shape=(16, 16, 16), density=0.2)
    a = build_conv_map(idx.to(device), [16, 16, 16], 2, 3, 2, 1)
    b = build_conv_map(idx.to(device), [16, 16, 16], 2, 3, 2, 1)
    assert torch.equal(a.out_indices, b.out_indices) and torch.equal(a.nbr_out, b.nbr_out)
    assert torch.equal(a.pairs().pair_in, b.pairs().pair_in)


def test_single_and_empty_inputs(device):
    one = torch.tensor([[0, 3, 0, 4]], dtype=torch.int32, device=device)
    m = build_subm_map(one, [5, 5, 5], 1, 3)
    assert m.nbr_out.cpu().tolist() == [[-1] * 13 + [0] + [-1] * 13]
    c = build_conv_map(one, [6, 6, 6], 1, 2, 2)
    assert c.out_indices.cpu().tolist() == [[0, 1, 0, 2]]
    # site (3, 0, 4) sits at position (1, 0, 0) of output (1, 0, 2)'s 2x2x2 window
    assert c.nbr_out.cpu().tolist() == [[-1, -1, -1, -1, 0, -1, -1, -1]]
    empty = torch.zeros((0, 4), dtype=torch.int32, device=device)
    e = build_conv_map(empty, [5, 5, 5], 1, 3, 2, 1)
    assert e.num_out == 0 and e.pairs().offsets == [0] * 28


def test_bad_inputs_raise(device):
    dup = torch.tensor([[0, 1, 1, 1], [0, 1, 1, 1]], dtype=torch.int32, device=device)
    with pytest.raises(ValueError, match="duplicate"):
        build_subm_map(dup, [4, 4, 4], 1, 3)
    off = torch.tensor([[0, 4, 1, 1]], dtype=torch.int32, device=device)
    with pytest.raises(ValueError, match="outside"):
        build_subm_map(off, [4, 4, 4], 1, 3)
    with pytest.raises(ValueError, match="outside"):
        build_conv_map(torch.tensor([[2, 0, 0, 0]], dtype=torch.int32, device=device), [4, 4, 4], 2, 3, 2)
    with pytest.raises(ValueError, match="odd"):
        build_subm_map(off, [8, 8, 8], 1, 2)
    with pytest.raises(ValueError, match="int32"):
        build_subm_map(off.long(), [8, 8, 8], 1, 3)
    with pytest.raises(ValueError, match="no output"):
        conv_output_shape([2, 2, 2], (3, 3, 3), (1, 1, 1), (0, 0, 0), (1, 1, 1))
