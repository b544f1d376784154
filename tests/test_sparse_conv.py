"""Sparse convolution against dense torch convolutions on the densified grid.

Forward, dX and dW of every algorithm are compared with F.conv3d (submanifold and strided) and
F.conv_transpose3d (inverse) at the active sites, with Cin != Cout so that a transposed weight
cannot pass; plus gradcheck in float64, bitwise determinism, the modules and CPU/CUDA parity.
"""
import pytest
import torch
import torch.nn.functional as F

from sdt6d_warp.sparse import SparseConv3d, SparseInverseConv3d, SparseSequential, SparseTensor, SubMConv3d
from sdt6d_warp.sparse.functional import ALGORITHMS, sparse_conv
from sdt6d_warp.sparse.kernel_map import build_conv_map, build_subm_map

SHAPE = [7, 6, 5]
BATCH = 2
CIN, COUT = 3, 5


def _sites(seed, shape=SHAPE, density=0.3):
    g = torch.Generator().manual_seed(seed)
    occ = torch.rand(BATCH, *shape, generator=g) < density
    occ[1, 0, 0, 0] = True  # boundary sites: a corner and a far edge
    occ[0, -1, :, -1] = True
    idx = occ.nonzero().int()
    return idx[torch.randperm(len(idx), generator=g)].contiguous()


def _dense(features, indices, shape):
    out = features.new_zeros(BATCH, *shape, features.shape[1])
    b, x, y, z = indices.long().unbind(1)
    out[b, x, y, z] = features
    return out.permute(0, 4, 1, 2, 3)


def _at(dense, indices):
    b, x, y, z = indices.long().unbind(1)
    return dense.permute(0, 2, 3, 4, 1)[b, x, y, z]


def _grads(out, inputs, grad):
    return torch.autograd.grad(out, inputs, grad)


def _check_against_dense(device, algo, idx, kmap, conv_dense, inverse=False, cin=CIN, cout=COUT, seed=0,
                         dtype=torch.float64):
    g = torch.Generator().manual_seed(seed)
    n_in = kmap.num_out if inverse else kmap.num_in
    in_sites = kmap.out_indices if inverse else kmap.in_indices
    out_sites = kmap.in_indices if inverse else kmap.out_indices
    x = torch.randn(n_in, cin, generator=g, dtype=torch.float64)
    w = torch.randn(cout, *kmap.kernel_size, cin, generator=g, dtype=torch.float64)
    bias = torch.randn(cout, generator=g, dtype=torch.float64)
    x, w, bias = (t.requires_grad_(True) for t in (x, w, bias))
    y = sparse_conv(x.to(device, dtype), w.to(device, dtype), bias.to(device, dtype), kmap, inverse=inverse,
                    algo=algo)
    tol = 1e-10 if dtype == torch.float64 else 1e-4
    ref = _at(conv_dense(_dense(x, in_sites.cpu(), kmap.out_spatial_shape if inverse else kmap.in_spatial_shape),
                         w, bias), out_sites.cpu())
    torch.testing.assert_close(y.cpu().double(), ref, atol=tol, rtol=tol)
    grad = torch.randn(ref.shape, generator=g, dtype=torch.float64)
    got = _grads(y, (x, w, bias), grad.to(device, dtype))
    want = _grads(ref, (x, w, bias), grad)
    for name, a, b in zip(("dX", "dW", "dbias"), got, want):
        assert b.abs().max() > 0, name
        torch.testing.assert_close(a.cpu().double(), b, atol=tol * 10, rtol=tol, msg=name)


@pytest.mark.parametrize("algo", ALGORITHMS)
@pytest.mark.parametrize("ks,dil", [(1, 1), (3, 1), (3, 2)])
def test_subm_conv_matches_conv3d(device, algo, ks, dil):
    idx = _sites(ks * 10 + dil)
    kmap = build_subm_map(idx.to(device), SHAPE, BATCH, ks, dil)
    pad = (ks // 2) * dil
    _check_against_dense(device, algo, idx, kmap, lambda d, w, b: F.conv3d(
        d, w.permute(0, 4, 1, 2, 3), b, padding=pad, dilation=dil))


CONVS = [(3, 2, 1, 1), (2, 2, 0, 1), (3, 1, 0, 2), (2, 1, 1, 1), (3, 2, 1, 2), (1, 2, 0, 1)]


@pytest.mark.parametrize("algo", ALGORITHMS)
@pytest.mark.parametrize("ks,st,pad,dil", CONVS)
def test_strided_conv_matches_conv3d(device, algo, ks, st, pad, dil):
    idx = _sites(ks + 10 * st + 100 * pad + 1000 * dil)
    kmap = build_conv_map(idx.to(device), SHAPE, BATCH, ks, st, pad, dil)
    _check_against_dense(device, algo, idx, kmap, lambda d, w, b: F.conv3d(
        d, w.permute(0, 4, 1, 2, 3), b, stride=st, padding=pad, dilation=dil))


@pytest.mark.parametrize("algo", ALGORITHMS)
@pytest.mark.parametrize("ks,st,pad,dil", CONVS)
def test_inverse_conv_matches_conv_transpose3d(device, algo, ks, st, pad, dil):
    idx = _sites(ks + 10 * st + 100 * pad + 1000 * dil + 7)
    kmap = build_conv_map(idx.to(device), SHAPE, BATCH, ks, st, pad, dil)
    # output_padding makes conv_transpose3d land on the strided conv's input grid
    reach = [(o - 1) * st - 2 * pad + dil * (ks - 1) + 1 for o in kmap.out_spatial_shape]
    out_pad = [n - r for n, r in zip(SHAPE, reach)]
    _check_against_dense(device, algo, idx, kmap, lambda d, w, b: F.conv_transpose3d(
        d, w.permute(4, 0, 1, 2, 3), b, stride=st, padding=pad, dilation=dil, output_padding=out_pad),
        inverse=True)


@pytest.mark.parametrize("algo", ALGORITHMS)
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("cin,cout", [(16, 32), (4, 8), (32, 12)])
def test_channel_layouts(device, algo, dtype, cin, cout):
    # rows of 64 / 16 / 4 bytes take the vector paths of the gather, scatter and reduce kernels
    idx = _sites(cin + cout)
    kmap = build_subm_map(idx.to(device), SHAPE, BATCH, 3)
    _check_against_dense(device, algo, idx, kmap, lambda d, w, b: F.conv3d(d, w.permute(0, 4, 1, 2, 3), b, padding=1),
                         cin=cin, cout=cout, dtype=dtype)
    kmap = build_conv_map(idx.to(device), SHAPE, BATCH, 3, 2, 1)
    _check_against_dense(device, algo, idx, kmap, lambda d, w, b: F.conv_transpose3d(
        d, w.permute(4, 0, 1, 2, 3), b, stride=2, padding=1, output_padding=[0, 1, 0]), inverse=True,
        cin=cin, cout=cout, dtype=dtype)


@pytest.mark.parametrize("algo", ALGORITHMS)
def test_empty_offsets_and_single_voxel(device, algo):
    # sites on one x line: every offset that moves in y or z finds nothing
    line = torch.tensor([[0, x, 2, 2] for x in range(1, 6)] + [[1, 3, 0, 4]], dtype=torch.int32)
    kmap = build_subm_map(line.to(device), SHAPE, BATCH, 3)
    counts = torch.tensor(kmap.pairs().offsets).diff()
    assert (counts == 0).sum() == 24  # only the three x offsets have pairs
    _check_against_dense(device, algo, line, kmap, lambda d, w, b: F.conv3d(d, w.permute(0, 4, 1, 2, 3), b, padding=1))
    single = torch.tensor([[1, 6, 5, 4]], dtype=torch.int32)  # the far corner of the grid
    kmap = build_conv_map(single.to(device), SHAPE, BATCH, 3, 2, 1)
    _check_against_dense(device, algo, single, kmap, lambda d, w, b: F.conv3d(
        d, w.permute(0, 4, 1, 2, 3), b, stride=2, padding=1))


@pytest.mark.parametrize("algo", ALGORITHMS)
def test_unaligned_features(device, algo):
    # a view starting 4 bytes into its storage: CUDA must fall back from its aligned word paths,
    # the CPU takes its wide words on any element-aligned address
    idx = _sites(14).to(device)
    kmap = build_subm_map(idx, SHAPE, BATCH, 3)
    g = torch.Generator().manual_seed(5)
    flat = torch.randn(len(idx) * 16 + 1, generator=g).to(device)
    unaligned = flat[1:].view(len(idx), 16)
    assert unaligned.data_ptr() % 16 != 0
    w = torch.randn(8, 3, 3, 3, 16, generator=g).to(device)
    b = torch.randn(8, generator=g).to(device)
    # against the dense conv3d of the densified input, in float64 on the CPU
    x64, w64, b64 = unaligned.cpu().double(), w.cpu().double(), b.cpu().double()
    ref = _at(F.conv3d(_dense(x64, idx.cpu(), SHAPE), w64.permute(0, 4, 1, 2, 3), b64, padding=1), idx.cpu())
    torch.testing.assert_close(sparse_conv(unaligned, w, b, kmap, algo=algo).cpu().double(), ref, atol=1e-4, rtol=1e-4)


def _k3_map(device, strided, shape, seed, density):
    """Random sites, the map of a 3^3 conv over them (SubM, or stride 2 padding 1) and its dense
    reference conv."""
    idx = _sites(seed, shape=shape, density=density)
    if strided:
        kmap = build_conv_map(idx.to(device), shape, BATCH, 3, 2, 1)
        conv = lambda d, w, b: F.conv3d(d, w.permute(0, 4, 1, 2, 3), b, stride=2, padding=1)  # noqa: E731
    else:
        kmap = build_subm_map(idx.to(device), shape, BATCH, 3)
        conv = lambda d, w, b: F.conv3d(d, w.permute(0, 4, 1, 2, 3), b, padding=1)  # noqa: E731
    return idx, kmap, conv


@pytest.mark.parametrize("strided", [False, True])
def test_offset_loop_chunks_and_wide_rows(device, strided):
    # 16-row chunks: every offset is cut into many pieces (the CPU offset loop runs chunk by chunk);
    # 64 and 128 float32 channels take the 256-byte gather words and 64-lane scatter vectors
    from sdt6d_warp.sparse.conv_config import configured
    with configured(cpu_chunk_min_rows=16, cpu_chunk_bytes=16 * 128 * 4):
        _check_offset_loop_chunks(device, strided)


def _check_offset_loop_chunks(device, strided):
    idx, kmap, conv = _k3_map(device, strided, [12, 12, 12], seed=21, density=0.2)
    assert kmap.pairs().offsets[-1] > 20 * 16  # many chunks
    _check_against_dense(device, "offset_loop", idx, kmap, conv, cin=64, cout=128, dtype=torch.float32)
    _check_against_dense(device, "offset_loop", idx, kmap, conv, cin=128, cout=64, dtype=torch.float32)
    if device == "cpu":  # the pieces of 16-row chunks are the map's, in its explicit cache
        rows = {key[1] for key in kmap.cache if key[0] == "offset_loop"}
        assert rows == {16}


@pytest.mark.parametrize("workspace_pairs", [1, 7, 40, 10**6])
@pytest.mark.parametrize("strided", [False, True])
def test_gather_mm_pieces_match_dense_and_the_unchunked_result(device, strided, workspace_pairs):
    """A workspace of a few pairs runs the pair list in many pieces (offsets grouped, large offsets
    cut into runs): the result still equals the dense reference, and forward and dgrad equal the
    one-piece result bit for bit (wgrad to rounding: a cut offset adds its runs)."""
    from sdt6d_warp.sparse.conv_config import configured
    from sdt6d_warp.sparse.conv_gather_mm import pieces

    idx, kmap, conv = _k3_map(device, strided, [10, 9, 8], seed=33, density=0.25)
    cin, cout = 8, 12
    pair_bytes = (cin + cout) * 4
    offsets = kmap.pairs().offsets
    with configured(gather_mm_workspace_bytes=workspace_pairs * pair_bytes):
        plan = pieces(offsets, pair_bytes)
        # the pieces tile the pair list in order, each within the budget (an offset over budget is
        # cut into runs) and inside the offsets it names
        assert [p[2] for p in plan[1:]] == [p[3] for p in plan[:-1]] and plan[0][2] == 0 and plan[-1][3] == offsets[-1]
        assert all(0 < p1 - p0 <= workspace_pairs for _, _, p0, p1 in plan)
        assert all(offsets[k0] <= p0 and p1 <= offsets[k1] for k0, k1, p0, p1 in plan)
        _check_against_dense(device, "gather_mm", idx, kmap, conv, cin=cin, cout=cout, dtype=torch.float32)
        g = torch.Generator().manual_seed(5)
        x = torch.randn(kmap.num_in, cin, generator=g).to(device).requires_grad_(True)
        w = torch.randn(cout, 3, 3, 3, cin, generator=g).to(device).requires_grad_(True)
        b = torch.randn(cout, generator=g).to(device)
        grad = torch.randn(kmap.num_out, cout, generator=g).to(device)
        y = sparse_conv(x, w, b, kmap, algo="gather_mm")
        dx, dw = torch.autograd.grad(y, (x, w), grad)
    if workspace_pairs < offsets[-1]:
        assert len(plan) > 1
    y1 = sparse_conv(x, w, b, kmap, algo="gather_mm")  # the default workspace: one piece here
    dx1, dw1 = torch.autograd.grad(y1, (x, w), grad)
    assert torch.equal(y, y1) and torch.equal(dx, dx1)
    torch.testing.assert_close(dw, dw1, atol=1e-5, rtol=1e-5)


@pytest.mark.parametrize("algo", ALGORITHMS)
def test_empty_input(device, algo):
    empty = torch.zeros((0, 4), dtype=torch.int32, device=device)
    x = torch.zeros((0, CIN), device=device, requires_grad=True)
    w = torch.randn(COUT, 3, 3, 3, CIN, device=device, requires_grad=True)
    for kmap in (build_subm_map(empty, SHAPE, BATCH, 3), build_conv_map(empty, SHAPE, BATCH, 3, 2, 1)):
        y = sparse_conv(x, w, None, kmap, algo=algo)
        assert y.shape == (0, COUT)
        gx, gw = torch.autograd.grad(y.sum(), (x, w), allow_unused=True)
        assert gx.shape == (0, CIN) and bool((gw == 0).all())


@pytest.mark.parametrize("algo", ALGORITHMS)
def test_gradcheck(device, algo):
    idx = _sites(3, shape=[4, 4, 3], density=0.35)
    for kmap, inverse in ((build_subm_map(idx.to(device), [4, 4, 3], BATCH, 3), False),
                          (build_conv_map(idx.to(device), [4, 4, 3], BATCH, 3, 2, 1), False),
                          (build_conv_map(idx.to(device), [4, 4, 3], BATCH, 2, 2, 0), True)):
        n = kmap.num_out if inverse else kmap.num_in
        g = torch.Generator().manual_seed(1)
        x = torch.randn(n, 2, generator=g, dtype=torch.float64).to(device).requires_grad_(True)
        w = torch.randn(3, *kmap.kernel_size, 2, generator=g, dtype=torch.float64).to(device).requires_grad_(True)
        b = torch.randn(3, generator=g, dtype=torch.float64).to(device).requires_grad_(True)
        assert torch.autograd.gradcheck(lambda x, w, b: sparse_conv(x, w, b, kmap, inverse, algo), (x, w, b))


@pytest.mark.parametrize("algo", ALGORITHMS)
def test_bitwise_deterministic(device, algo):
    idx = _sites(9, shape=[16, 16, 16], density=0.15).to(device)
    g = torch.Generator().manual_seed(2)
    x = torch.randn(len(idx), 16, generator=g).to(device).requires_grad_(True)
    w = torch.randn(24, 3, 3, 3, 16, generator=g).to(device).requires_grad_(True)
    grad = torch.randn(len(idx), 24, generator=g).to(device)
    runs = []
    for _ in range(2):
        kmap = build_subm_map(idx, [16, 16, 16], BATCH, 3)
        y = sparse_conv(x, w, None, kmap, algo=algo)
        runs.append((y, *torch.autograd.grad(y, (x, w), grad)))
    for a, b in zip(*runs):
        assert torch.equal(a, b)


def test_modules_chain_and_key_reuse(device):
    idx = _sites(11, shape=[8, 8, 8]).to(device)
    g = torch.Generator().manual_seed(3)
    feats = torch.randn(len(idx), CIN, generator=g).to(device)
    x = SparseTensor(feats, idx, [8, 8, 8], BATCH, voxel_size=0.01, origin=(0.0, 0.0, 0.0))
    net = SparseSequential(
        SubMConv3d(CIN, 8, 3, indice_key="s0"), torch.nn.BatchNorm1d(8), torch.nn.ReLU(),
        SubMConv3d(8, 8, 3, indice_key="s0"),
        SparseConv3d(8, 16, 3, 2, 1, indice_key="d0"), torch.nn.ReLU(),
        SparseInverseConv3d(16, COUT, 3, indice_key="d0"),
    ).to(device)
    y = net(x)
    assert torch.equal(y.indices, idx) and y.spatial_shape == [8, 8, 8]
    assert y.voxel_size == 0.01 and y.origin == (0.0, 0.0, 0.0)
    assert set(y.indice_dict) == {"s0", "d0"} and not x.indice_dict
    # both SubM layers used the one map stored under "s0"
    h = net[0](x)
    assert h.indice_dict["s0"] is not None
    assert net[3](h.replace_feature(torch.zeros(len(idx), 8, device=device))).indice_dict["s0"] is h.indice_dict["s0"]
    # the chain equals the composition of the functional ops
    s = build_subm_map(idx, [8, 8, 8], BATCH, 3)
    d = build_conv_map(idx, [8, 8, 8], BATCH, 3, 2, 1)
    t = sparse_conv(feats, net[0].weight, net[0].bias, s)
    t = torch.relu(net[1](t))
    t = sparse_conv(t, net[3].weight, net[3].bias, s)
    t = torch.relu(sparse_conv(t, net[4].weight, net[4].bias, d))
    t = sparse_conv(t, net[6].weight, net[6].bias, d, inverse=True)
    torch.testing.assert_close(y.features, t)
    y.features.sum().backward()
    assert all(p.grad is not None for p in net.parameters())


def test_strided_conv_grid_frame(device):
    # output voxels are stride x larger and centred on their receptive fields
    idx = torch.tensor([[0, 3, 2, 6]], dtype=torch.int32, device=device)
    x = SparseTensor(torch.ones(1, 1, device=device), idx, [8, 8, 8], 1, voxel_size=0.01, origin=(0.1, 0.2, 0.3))
    y = SparseConv3d(1, 1, 2, 2, indice_key="a").to(device)(x)
    assert y.voxel_size == 0.02 and y.origin == (0.1, 0.2, 0.3)  # k = s = 2: the coarse grid of the fine one
    z = SparseConv3d(1, 1, 3, 2, 1, indice_key="b").to(device)(x)
    assert z.voxel_size == 0.02
    assert z.indices[:, 1:].tolist() == [[1, 1, 3], [2, 1, 3]]  # x = 3 lies in the windows of 1 and 2
    for row in z.indices[:, 1:].tolist():
        for axis, v in enumerate(row):
            # output v covers input sites 2v-1 .. 2v+1, centred on site 2v
            centre = z.origin[axis] + (v + 0.5) * 0.02
            assert abs(centre - (x.origin[axis] + (2 * v + 0.5) * 0.01)) < 1e-12


def test_module_errors(device):
    idx = _sites(12).to(device)
    x = SparseTensor(torch.randn(len(idx), CIN, device=device), idx, SHAPE, BATCH)
    with pytest.raises(ValueError, match="channels"):
        SubMConv3d(4, 4, 3)(x)
    with pytest.raises(ValueError, match="no kernel map"):
        SparseInverseConv3d(CIN, 4, 3, indice_key="missing")(x)
    with pytest.raises(ValueError, match="odd"):
        SubMConv3d(CIN, 4, 2)
    y = SparseConv3d(CIN, 4, 3, 2, 1, indice_key="k").to(device)(x)
    with pytest.raises(ValueError, match="kernel_size"):
        SparseInverseConv3d(4, CIN, 2, indice_key="k").to(device)(y)
    with pytest.raises(ValueError, match="strided"):
        SubMConv3d(4, 4, 3, indice_key="k").to(device)(y)
    with pytest.raises(ValueError, match="dtype"):
        sparse_conv(x.features.double(), torch.zeros(4, 3, 3, 3, CIN, device=device), None,
                    build_subm_map(idx, SHAPE, BATCH, 3))


@pytest.mark.parametrize("algo", ALGORITHMS)
def test_cpu_cuda_parity_and_half(cuda_device, algo):
    idx = _sites(13, shape=[16, 16, 16], density=0.2)
    g = torch.Generator().manual_seed(4)
    x = torch.randn(len(idx), 16, generator=g)
    w = torch.randn(32, 3, 3, 3, 16, generator=g) * 0.1
    b = torch.randn(32, generator=g)
    grad = torch.randn(len(idx), 32, generator=g)
    outs = {}
    tf32 = torch.backends.cuda.matmul.allow_tf32
    torch.backends.cuda.matmul.allow_tf32 = False  # IEEE float32 on both sides
    for dev in ("cpu", cuda_device):
        xd, wd, bd = (t.to(dev).requires_grad_(True) for t in (x, w, b))
        kmap = build_subm_map(idx.to(dev), [16, 16, 16], BATCH, 3)
        y = sparse_conv(xd, wd, bd, kmap, algo=algo)
        outs[dev] = [t.cpu() for t in (y, *torch.autograd.grad(y, (xd, wd, bd), grad.to(dev)))]
    torch.backends.cuda.matmul.allow_tf32 = tf32
    for a, c in zip(outs["cpu"], outs[cuda_device]):
        torch.testing.assert_close(a, c, atol=1e-4, rtol=1e-4)
    # float16 under autocast: same result to half precision, float16 out
    xd, wd, bd = (t.to(cuda_device).requires_grad_(True) for t in (x, w, b))
    kmap = build_subm_map(idx.to(cuda_device), [16, 16, 16], BATCH, 3)
    with torch.autocast("cuda", dtype=torch.float16):
        y = sparse_conv(xd, wd, bd, kmap, algo=algo)
    assert y.dtype == torch.float16
    gx, gw, gb = torch.autograd.grad(y, (xd, wd, bd), grad.to(cuda_device))
    assert gw.dtype == torch.float32
    torch.testing.assert_close(y.float().cpu(), outs["cpu"][0], atol=2e-2, rtol=2e-2)
    torch.testing.assert_close(gx.float().cpu(), outs["cpu"][1], atol=2e-2, rtol=2e-2)
    torch.testing.assert_close(gw.float().cpu(), outs["cpu"][2], atol=1e-1, rtol=2e-2)


def test_sequential_runs_every_module_on_empty_input(device):
    # an empty selection (after thresholding or top-K) must pass through every layer, dense ones
    # included, and come out with the last layer's channels: (0, C_out) features, (0, 4) indices
    empty = torch.zeros((0, 4), dtype=torch.int32, device=device)
    x = SparseTensor(torch.zeros((0, CIN), device=device, requires_grad=True), empty, [8, 8, 8], BATCH)
    net = SparseSequential(
        SubMConv3d(CIN, 8, 3, indice_key="s0"), torch.nn.Linear(8, 6), torch.nn.BatchNorm1d(6), torch.nn.ReLU(),
        SubMConv3d(6, 7, 3, indice_key="s1"),
        SparseConv3d(7, 16, 3, 2, 1, indice_key="d0"), torch.nn.Linear(16, 12),
        SparseInverseConv3d(12, COUT, 3, indice_key="d0"), torch.nn.Linear(COUT, 2),
    ).to(device).train()
    y = net(x)
    assert y.features.shape == (0, 2) and y.indices.shape == (0, 4) and y.spatial_shape == [8, 8, 8]
    # running statistics untouched by an empty batch (their initial values: mean 0, var 1)
    assert torch.equal(net[2].running_mean.cpu(), torch.zeros(6))
    assert torch.equal(net[2].running_var.cpu(), torch.ones(6))
    y.features.sum().backward()
    assert all(p.grad is not None and bool((p.grad == 0).all()) for p in net.parameters())


@pytest.mark.parametrize("bad_row,got", [([0, 7, 0, 0], "x 0..7"), ([0, 0, 6, 0], "y 0..6"), ([0, 0, 0, 5], "z 0..5"),
                                         ([0, 0, -1, 0], "y -1..5"), ([2, 0, 0, 0], "batch 0..2"),
                                         ([-1, 0, 0, 0], "batch -1..1")])
def test_sparse_tensor_rejects_sites_off_the_grid(device, bad_row, got):
    # SHAPE = [7, 6, 5], BATCH = 2: the bad row lies one step past the grid on one axis
    idx = torch.tensor([[0, 0, 0, 0], [1, 6, 5, 4], bad_row], dtype=torch.int32, device=device)
    feats = torch.zeros(3, CIN, device=device)
    with pytest.raises(ValueError, match=rf"indices: sites must lie in batch 0\.\.1 .*got .*{got}"):
        SparseTensor(feats, idx, SHAPE, BATCH)
    # the hot-loop escape: no check at construction, the kernel map still refuses the site
    x = SparseTensor(feats, idx, SHAPE, BATCH, check_indices=False)
    with pytest.raises(ValueError, match="outside"):
        SubMConv3d(CIN, 4, 3).to(device)(x)
    # the corners of the grid itself are accepted
    ok = SparseTensor(feats[:2], idx[:2], SHAPE, BATCH)
    assert len(ok) == 2



def test_conv_config_is_explicit_and_validated():
    from sdt6d_warp.sparse import conv_config
    from sdt6d_warp.sparse.functional import default_algo, set_default_algo

    cpu = torch.device("cpu")
    assert default_algo(cpu) == "offset_loop"
    with conv_config.configured(default_algo={"cpu": "im2col"}, tile_m=32) as cfg:
        assert default_algo(cpu) == "im2col" and cfg.tile_m == 32 and cfg.default_algo["cuda"] == "gather_mm"
    assert default_algo(cpu) == "offset_loop" and conv_config.current().tile_m == 64  # restored
    for bad in ({"cpu_chunk_bytes": 0}, {"tile_k_max": 24}, {"default_algo": {"cpu": "fast"}}, {"chunk": 1}):
        with pytest.raises(ValueError):
            conv_config.configure(**bad)
    assert conv_config.current() == conv_config.ConvConfig()  # a refused change changes nothing
    set_default_algo("gather_mm", "cpu")
    try:
        assert default_algo(cpu) == "gather_mm"
    finally:
        set_default_algo("offset_loop", "cpu")
