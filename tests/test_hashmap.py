"""VoxelHashTable against a Python dict on random keys, on every device."""
import numpy as np
import pytest
import torch

from sdt6d_warp.hashmap import HashTableFullError, VoxelHashTable


def random_coords(rng, n, lo=-40, hi=40):
    c = rng.integers(lo, hi, size=(n, 4)).astype(np.int32)
    c[:, 0] = rng.integers(0, 3, size=n)
    return c


def test_insert_and_lookup_match_a_dict(device):
    rng = np.random.default_rng(0)
    coords = random_coords(rng, 20000)
    table = VoxelHashTable(max_entries=20000, device=device)
    idx = table.insert(coords)
    reference = {}
    for row, i in zip(map(tuple, coords), idx):
        reference.setdefault(row, i)
        assert reference[row] == i  # a repeated key maps to one index
    assert len(table) == len(reference)
    assert sorted(set(idx.tolist())) == list(range(len(reference)))
    np.testing.assert_array_equal(table.coords()[idx], coords)

    queries = random_coords(rng, 5000, lo=-60, hi=60)
    got = table.lookup(queries)
    want = np.array([reference.get(tuple(q), -1) for q in queries])
    np.testing.assert_array_equal(got, want)


def test_negative_and_extreme_coordinates(device):
    coords = np.array([[0, -131072, 0, 131071], [1023, 131071, -131072, -1], [0, -1, -1, -1], [0, 0, 0, 0]], np.int32)
    table = VoxelHashTable(8, device=device)
    idx = table.insert(coords)
    np.testing.assert_array_equal(table.coords()[idx], coords)
    with pytest.raises(ValueError, match="outside the packable range"):
        table.insert(np.array([[0, 131072, 0, 0]], np.int32))
    with pytest.raises(ValueError, match="batch"):
        table.insert(np.array([[1024, 0, 0, 0]], np.int32))


def test_overflow_raises_with_needed_count(device):
    coords = np.stack([np.zeros(50), np.arange(50), np.zeros(50), np.zeros(50)], 1).astype(np.int32)
    table = VoxelHashTable(max_entries=20, device=device)
    with pytest.raises(HashTableFullError, match="50 distinct entries needed"):
        table.insert(coords)


def test_shape_errors_name_the_argument():
    table = VoxelHashTable(8)
    with pytest.raises(ValueError, match=r"coords must have shape \(N, 4\)"):
        table.insert(np.zeros((3, 3), np.int32))
    with pytest.raises(ValueError, match="max_entries"):
        VoxelHashTable(0)


def test_torch_in_torch_out(device):
    torch = pytest.importorskip("torch")
    coords = torch.tensor([[0, 1, 2, 3], [0, 1, 2, 3], [1, -4, 5, 6]], dtype=torch.int32, device=device)
    table = VoxelHashTable(8, device=device)
    idx = table.insert(coords)
    assert isinstance(idx, torch.Tensor) and idx.device == coords.device
    assert idx[0] == idx[1] and idx[0] != idx[2]
    miss = table.lookup(torch.tensor([[2, 0, 0, 0]], dtype=torch.int32, device=device))
    assert miss.item() == -1


def test_integer_inputs_are_never_truncated(device):
    # int64 2**32 + 5 would wrap to 5 in an int32 cast; a float coordinate would round
    table = VoxelHashTable(8, device=device)
    tdev = "cpu" if device == "cpu" else "cuda:0"
    for coords in (np.array([[0, 1, 2, 2**32 + 5]], np.int64), torch.tensor([[0, 1, 2, 2**32 + 5]], device=tdev),
                   np.array([[0, 1, 2, -2**31 - 1]], np.int64)):
        with pytest.raises(ValueError, match=r"coords: values must lie in -2147483648\.\.2147483647 \(int32\)"):
            table.insert(coords)
    for coords in (np.array([[0, 1, 2, 3.0]]), [[0, 1, 2, 3.5]], torch.tensor([[0.0, 1.0, 2.0, 3.0]], device=tdev)):
        with pytest.raises(ValueError, match="coords must hold integers"):
            table.insert(coords)
    assert len(table) == 0  # nothing was stored
    # in-range int64 (numpy, torch, a list) is accepted and means what it says
    coords = np.array([[0, 5, -7, 9], [1, -131072, 0, 131071]], np.int64)
    idx = table.insert(coords)
    np.testing.assert_array_equal(table.coords()[idx], coords)
    np.testing.assert_array_equal(table.lookup(torch.tensor(coords, device=tdev)).cpu().numpy(), idx)
    assert table.lookup([[0, 5, -7, 9], [0, 5, -7, 8]]).tolist() == [idx[0], -1]
