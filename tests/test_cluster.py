"""DBSCAN against scikit-learn's: same core partition and labels, same noise, valid borders."""
import numpy as np
import pytest
import torch
import warp as wp
from sklearn.cluster import DBSCAN
from sklearn.metrics import adjusted_rand_score

from sdt6d_warp.cluster import dbscan


def vote_like(n, rng, clusters=30, sigma=0.002, box=0.4, noise=0.1):
    """Per-voxel centre votes: tight Gaussian clusters in a bin-sized box plus uniform noise."""
    n_noise = int(round(n * noise))
    centres = rng.uniform(0.0, box, size=(clusters, 3))
    owner = rng.integers(0, clusters, size=n - n_noise)
    votes = centres[owner] + rng.normal(size=(n - n_noise, 3)) * sigma
    points = np.concatenate([votes, rng.uniform(0.0, box, size=(n_noise, 3))])
    return points[rng.permutation(n)].astype(np.float32)


def blobs(n, rng):
    centres = rng.uniform(-1.0, 1.0, size=(6, 3))
    owner = rng.integers(0, 6, size=n)
    spread = rng.uniform(0.03, 0.12, size=6)[owner, None]
    return (centres[owner] + rng.normal(size=(n, 3)) * spread).astype(np.float32)


def assert_matches_sklearn(points, labels, eps, min_samples):
    """Core points: exactly scikit-learn's labels (hence ARI 1); noise: the same set; border
    points: the label of some core point within eps."""
    ref = DBSCAN(eps=eps, min_samples=min_samples).fit(points.astype(np.float64))
    core = np.zeros(len(points), bool)
    core[ref.core_sample_indices_] = True
    assert core.any()
    assert adjusted_rand_score(ref.labels_[core], labels[core]) == 1.0
    assert np.array_equal(labels[core], ref.labels_[core])
    assert np.array_equal(labels == -1, ref.labels_ == -1)
    border = np.flatnonzero(~core & (ref.labels_ != -1))
    core_idx = np.flatnonzero(core)
    if len(border):
        d = torch.cdist(torch.as_tensor(points[border], dtype=torch.float64),
                        torch.as_tensor(points[core_idx], dtype=torch.float64)).numpy()
        allowed = [set(labels[core_idx[row <= eps]]) for row in d]
        assert all(labels[b] in ok for b, ok in zip(border, allowed))
    return ref, core, border


def test_blobs_match_sklearn(device):
    rng = np.random.default_rng(0)
    points = blobs(3000, rng)
    labels = dbscan(wp.array(points, dtype=wp.vec3, device=device), 0.05, 8).numpy()
    ref, core, border = assert_matches_sklearn(points, labels, 0.05, 8)
    assert labels.max() >= 3 and len(border) > 10 and (labels == -1).sum() > 10


def test_vote_like_data_matches_sklearn(device):
    rng = np.random.default_rng(1)
    points = vote_like(20000, rng)
    tdev = torch.device("cpu" if device == "cpu" else "cuda:0")
    labels = dbscan(torch.as_tensor(points, device=tdev), 0.004, 10)
    assert isinstance(labels, torch.Tensor) and labels.device.type == tdev.type
    labels = labels.cpu().numpy()
    ref, core, border = assert_matches_sklearn(points, labels, 0.004, 10)
    assert labels.max() == ref.labels_.max() and labels.max() >= 25


def test_neighbour_at_exactly_eps_counts(device):
    # dyadic coordinates: distances are exact, 0.25 apart on a line, eps = 0.25
    points = np.c_[np.arange(6) * 0.25, np.zeros(6), np.zeros(6)].astype(np.float32)
    pts = wp.array(points, dtype=wp.vec3, device=device)
    assert (dbscan(pts, 0.25, 3).numpy() == 0).all()
    ref = DBSCAN(eps=0.25, min_samples=3).fit(points.astype(np.float64)).labels_
    assert (ref == 0).all()
    assert (dbscan(pts, 0.2499, 2).numpy() == -1).all()


def test_empty_all_noise_and_single_point_clusters(device):
    empty = dbscan(wp.zeros(0, dtype=wp.vec3, device=device), 0.01, 5)
    assert empty.shape == (0,)
    assert dbscan(np.zeros((0, 3), np.float32), 0.01, 5).shape == (0,)
    sparse = (np.arange(50)[:, None] * np.array([[0.1, 0.0, 0.0]])).astype(np.float32)
    pts = wp.array(sparse, dtype=wp.vec3, device=device)
    assert (dbscan(pts, 0.01, 2).numpy() == -1).all()
    # min_samples = 1: every point is core, isolated points are their own clusters, in index order
    assert np.array_equal(dbscan(pts, 0.01, 1).numpy(), np.arange(50))


def test_batches_never_share_a_cluster(device):
    rng = np.random.default_rng(4)
    points = blobs(2000, rng)
    both = np.concatenate([points, points])
    batch = np.r_[np.zeros(2000), np.ones(2000)].astype(np.int32)
    labels = dbscan(wp.array(both, dtype=wp.vec3, device=device), 0.05, 8,
                    batch=wp.array(batch, device=device)).numpy()
    single = dbscan(points, 0.05, 8)
    k = single.max() + 1
    assert k >= 3
    # the second copy repeats the first copy's partition under labels k..2k-1
    assert np.array_equal(labels[:2000], single)
    assert np.array_equal(labels[2000:], np.where(single >= 0, single + k, -1))
    # the same with batches interleaved: still separated, still numbered by first core point
    order = rng.permutation(4000)
    mixed = dbscan(both[order], 0.05, 8, batch=batch[order])
    assert adjusted_rand_score(labels[order], mixed) == 1.0
    assert not set(mixed[batch[order] == 0]) - {-1} & set(mixed[batch[order] == 1]) - {-1}


def test_bad_arguments():
    pts = np.zeros((4, 3), np.float32)
    with pytest.raises(ValueError, match="eps"):
        dbscan(pts, 0.0, 3)
    with pytest.raises(ValueError, match="min_samples"):
        dbscan(pts, 0.1, 0)
    with pytest.raises(ValueError, match="batch"):
        dbscan(pts, 0.1, 2, batch=np.zeros(3, np.int32))
    with pytest.raises(ValueError, match="batch"):
        dbscan(pts, 0.1, 2, batch=np.full(4, 5000, np.int32))
    # float ids would be truncated (0.2, 0.9 -> 0; 1.7 -> 1), int64 ids past int32 wrapped
    with pytest.raises(ValueError, match="batch must hold integers"):
        dbscan(pts, 0.1, 2, batch=[0.2, 0.9, 1.7, 0])
    with pytest.raises(ValueError, match="batch must hold integers"):
        dbscan(torch.zeros(4, 3), 0.1, 2, batch=torch.tensor([0.0, 1.0, 1.0, 0.0]))
    with pytest.raises(ValueError, match=r"batch: values must lie in .*got 0\.\.4294967297"):
        dbscan(pts, 0.1, 2, batch=np.array([0, 2**32 + 1, 1, 0], np.int64))
    bad = pts.copy()
    bad[2, 0] = np.inf
    with pytest.raises(ValueError, match="non-finite"):
        dbscan(bad, 0.1, 2)


def test_int64_batch_ids_match_sklearn_per_batch(device):
    rng = np.random.default_rng(11)
    a, b = blobs(1500, rng), blobs(1500, rng) + 5.0
    tdev = "cpu" if device == "cpu" else "cuda:0"
    batch = torch.tensor(np.r_[np.zeros(1500), np.ones(1500)].astype(np.int64), device=tdev)
    labels = dbscan(torch.tensor(np.concatenate([a, b]), device=tdev), 0.05, 8, batch=batch).cpu().numpy()
    ref_a, _, _ = assert_matches_sklearn(a, labels[:1500], 0.05, 8)
    k = ref_a.labels_.max() + 1
    assert_matches_sklearn(b, np.where(labels[1500:] >= 0, labels[1500:] - k, -1), 0.05, 8)


def test_repeatable(device):
    """Union-find races (CUDA) must not change the result: identical labels run to run. (Across
    devices labels may differ only where a distance is within float32 rounding of eps, since
    CUDA contracts multiply-adds; scikit-learn agreement is tested on each device above.)"""
    rng = np.random.default_rng(7)
    points = vote_like(30000, rng)
    pts = wp.array(points, dtype=wp.vec3, device=device)
    first = dbscan(pts, 0.004, 10).numpy()
    for _ in range(3):
        assert np.array_equal(dbscan(pts, 0.004, 10).numpy(), first)
