"""Parity with spconv 2.3.8 (its CPU build, the Native algorithm): one state_dict loaded into both.

spconv's CPU convolutions are only correct with one torch thread, and their backward asks
torch.cuda for a stream even on the CPU; both are handled here (see the fixture). Sites are
compared as sets (rows sorted by (batch, x, y, z)) because spconv orders strided outputs by
discovery, this engine lexicographically.
"""
import pytest
import torch
from _references import reference

spconv = reference("spconv.pytorch")

from sdt6d_warp import sparse  # noqa: E402
from sdt6d_warp.sparse import (SparseConv3d, SparseInverseConv3d, SparseSequential, SparseTensor,  # noqa: E402
                               SubMConv3d, load_spconv_state_dict, spconv_state_dict)

TOL = 1e-5


@pytest.fixture
def spconv_cpu(monkeypatch):
    """spconv on the CPU: one torch thread, and a stream getter that does not need CUDA."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    if not torch.cuda.is_available():
        import spconv.pytorch.cppcore as cppcore
        import spconv.pytorch.ops as ops
        monkeypatch.setattr(cppcore, "get_current_stream", lambda: 0)
        monkeypatch.setattr(ops, "get_current_stream", lambda: 0)
    yield spconv
    torch.set_num_threads(threads)


def _scene(seed=0, shape=(12, 10, 9), batch=2, density=0.25, channels=5):
    g = torch.Generator().manual_seed(seed)
    occ = torch.rand(batch, *shape, generator=g) < density
    # a full boundary face so that padding and the grid edges matter
    occ[0, -1, :, :3] = True
    indices = occ.nonzero().int()
    indices = indices[torch.randperm(len(indices), generator=g)].contiguous()
    features = torch.randn(len(indices), channels, generator=g)
    return features, indices, list(shape), batch


def _sorted(indices, features):
    b, x, y, z = indices.long().unbind(1)
    key = ((b * 1024 + x) * 1024 + y) * 1024 + z
    order = torch.argsort(key)
    return indices[order], features[order]


def _run_both(ours, theirs, features, indices, shape, batch):
    theirs.load_state_dict(ours.state_dict(), strict=True)
    ours.load_state_dict(theirs.state_dict(), strict=True)
    xa = features.clone().requires_grad_(True)
    xb = features.clone().requires_grad_(True)
    ya = ours(SparseTensor(xa, indices, shape, batch))
    yb = theirs(spconv.SparseConvTensor(xb, indices, shape, batch))
    return xa, xb, ya, yb


def _assert_same_sites(ya, yb):
    ia, fa = _sorted(ya.indices, ya.features.detach())
    ib, fb = _sorted(yb.indices, yb.features.detach())
    assert list(ya.spatial_shape) == list(yb.spatial_shape)
    assert torch.equal(ia, ib.int())
    torch.testing.assert_close(fa, fb, atol=TOL, rtol=TOL)


def _assert_same_grads(ours, theirs, xa, xb, ya, yb):
    # one upstream gradient per site, matched through the site keys
    g = torch.Generator().manual_seed(7)
    ia, _ = _sorted(ya.indices, ya.features)
    grad_sorted = torch.randn(len(ia), ya.features.shape[1], generator=g)

    def scatter_grad(y):
        order = _sorted_order(y.indices)
        grad = torch.empty_like(grad_sorted)
        grad[order] = grad_sorted
        return grad

    (ya.features * scatter_grad(ya)).sum().backward()
    (yb.features * scatter_grad(yb)).sum().backward()
    torch.testing.assert_close(xa.grad, xb.grad, atol=TOL, rtol=TOL)
    for (name, pa), (_, pb) in zip(ours.named_parameters(), theirs.named_parameters()):
        torch.testing.assert_close(pa.grad, pb.grad, atol=1e-4, rtol=TOL, msg=name)


def _sorted_order(indices):
    b, x, y, z = indices.long().unbind(1)
    return torch.argsort(((b * 1024 + x) * 1024 + y) * 1024 + z)


def test_submconv_matches_spconv(spconv_cpu):
    features, indices, shape, batch = _scene(channels=5)
    ours = SubMConv3d(5, 7, 3, indice_key="s1")
    theirs = spconv_cpu.SubMConv3d(5, 7, 3, indice_key="s1")
    xa, xb, ya, yb = _run_both(ours, theirs, features, indices, shape, batch)
    # submanifold outputs keep the input rows in order on both sides
    assert torch.equal(ya.indices, yb.indices)
    torch.testing.assert_close(ya.features, yb.features, atol=TOL, rtol=TOL)
    _assert_same_grads(ours, theirs, xa, xb, ya, yb)


@pytest.mark.parametrize("kernel_size,stride,padding", [(3, 2, 1), (2, 2, 0)])
def test_sparseconv_matches_spconv(spconv_cpu, kernel_size, stride, padding):
    features, indices, shape, batch = _scene(seed=kernel_size, channels=4)
    ours = SparseConv3d(4, 6, kernel_size, stride, padding, indice_key="down")
    theirs = spconv_cpu.SparseConv3d(4, 6, kernel_size, stride, padding, indice_key="down")
    xa, xb, ya, yb = _run_both(ours, theirs, features, indices, shape, batch)
    _assert_same_sites(ya, yb)
    _assert_same_grads(ours, theirs, xa, xb, ya, yb)


def test_inverse_conv_matches_spconv(spconv_cpu):
    features, indices, shape, batch = _scene(seed=3, channels=4)
    ours = SparseSequential(SparseConv3d(4, 6, 3, 2, 1, indice_key="d1"), torch.nn.ReLU(),
                            SparseInverseConv3d(6, 3, 3, indice_key="d1"))
    theirs = spconv_cpu.SparseSequential(spconv_cpu.SparseConv3d(4, 6, 3, 2, 1, indice_key="d1"), torch.nn.ReLU(),
                                         spconv_cpu.SparseInverseConv3d(6, 3, 3, indice_key="d1"))
    xa, xb, ya, yb = _run_both(ours, theirs, features, indices, shape, batch)
    # the inverse conv restores the strided conv's input sites in their original order
    assert torch.equal(ya.indices, indices)
    assert list(ya.spatial_shape) == shape
    _assert_same_sites(ya, yb)
    _assert_same_grads(ours, theirs, xa, xb, ya, yb)


def test_kernel1_follows_the_convolution_not_spconvs_reinterpretation(spconv_cpu):
    features, indices, shape, batch = _scene(seed=5, channels=3)
    ours = SubMConv3d(3, 5, 1)
    theirs = spconv_cpu.SubMConv3d(3, 5, 1)
    _, _, ya, yb = _run_both(ours, theirs, features, indices, shape, batch)
    w = ours.weight.detach()
    dense = features @ w.reshape(5, 3).t() + ours.bias.detach()
    torch.testing.assert_close(ya.features, dense, atol=TOL, rtol=TOL)
    # spconv 2.3.8 reads the KRSC weight of a 1x1 conv as a (Cin, Cout) matrix
    torch.testing.assert_close(yb.features, features @ w.reshape(3, 5) + ours.bias.detach(), atol=TOL, rtol=TOL)
    # the documented conversion reproduces spconv's outputs with this engine
    converted = SubMConv3d(3, 5, 1)
    load_spconv_state_dict(converted, theirs.state_dict())
    yc = converted(SparseTensor(features, indices, shape, batch))
    torch.testing.assert_close(yc.features, yb.features, atol=TOL, rtol=TOL)


def _mixed_net(lib, bn_seed=None):
    """3x3x3 and 1x1x1 layers of every kind spconv runs as a matrix product (SubM k=1, regular
    k=1 s=1), between BatchNorm and a strided / inverse pair."""
    net = lib.SparseSequential(
        lib.SubMConv3d(4, 6, 3, indice_key="s1"), torch.nn.BatchNorm1d(6), torch.nn.ReLU(),
        lib.SubMConv3d(6, 5, 1),
        lib.SparseConv3d(5, 7, 1),
        lib.SparseConv3d(7, 8, 3, 2, 1, indice_key="d1"), torch.nn.ReLU(),
        lib.SparseInverseConv3d(8, 3, 3, indice_key="d1"),
        lib.SubMConv3d(3, 2, 1, bias=False),
    )
    if bn_seed is not None:  # running statistics that matter in eval mode
        g = torch.Generator().manual_seed(bn_seed)
        net[1].running_mean.copy_(torch.randn(6, generator=g))
        net[1].running_var.copy_(torch.rand(6, generator=g) + 0.5)
    # BatchNorm in eval mode; the convs stay in training mode, since spconv's CPU build cannot
    # fuse the bias as its inference path does ("cpu don't support act and bias")
    net[1].eval()
    return net


def test_spconv_state_dict_loads_to_the_same_function(spconv_cpu):
    features, indices, shape, batch = _scene(seed=11, channels=4)
    theirs = _mixed_net(spconv_cpu, bn_seed=1)
    with torch.no_grad():
        yb = theirs(spconv_cpu.SparseConvTensor(features, indices, shape, batch))
        ours = _mixed_net(sparse)
        load_spconv_state_dict(ours, theirs.state_dict())
        ya = ours(SparseTensor(features, indices, shape, batch))
        _assert_same_sites(ya, yb)
        # the trap the conversion removes: loaded as-is, the 1x1 layers compute another function
        plain = _mixed_net(sparse)
        plain.load_state_dict(theirs.state_dict(), strict=True)
        yp = plain(SparseTensor(features, indices, shape, batch))
        _, fp = _sorted(yp.indices, yp.features)
        _, fb = _sorted(yb.indices, yb.features)
        assert (fp - fb).abs().max() > 1e-2
        # and back: this engine's weights, exported, compute the same in spconv
        mine = _mixed_net(sparse, bn_seed=2)
        ym = mine(SparseTensor(features, indices, shape, batch))
        exported = _mixed_net(spconv_cpu)
        exported.load_state_dict(spconv_state_dict(mine), strict=True)
        ye = exported(spconv_cpu.SparseConvTensor(features, indices, shape, batch))
        _assert_same_sites(ym, ye)
        # 3x3x3 weights and everything else pass through unchanged
        converted = spconv_state_dict(mine)
        for key, value in mine.state_dict().items():
            if key not in ("3.weight", "4.weight", "8.weight"):
                assert torch.equal(converted[key], value), key
