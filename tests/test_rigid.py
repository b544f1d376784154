"""One rigid-transform validator: every entry point that takes a pose or an extrinsic accepts and
refuses the same matrices (there were three checks with different tolerances)."""
import numpy as np
import pytest

from sdt6d_warp.icp import batched_icp
from sdt6d_warp.nearest import nearest_surface
from sdt6d_warp.rigid import RIGID_ATOL, check_rigid
from sdt6d_warp.tsdf import SparseTSDF, backproject


def _rotation(angle):
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _transform(scale=1.0, flip=False, row=None):
    T = np.eye(4)
    T[:3, :3] = _rotation(0.3) * scale
    if flip:
        T[:3, 0] *= -1.0  # a reflection: orthonormal, det -1
    T[:3, 3] = [0.01, -0.02, 0.5]
    if row is not None:
        T[3] = row
    return T


# (matrix, accepted): float32-level noise passes (in the rotation or the bottom row, which the
# TSDF's check refused beyond 1e-6 while the pose queries allowed 1e-4); a 1e-3 scale, a
# reflection, a bad bottom row fail
CASES = [(_transform(), True), (_transform(scale=1 + 2e-5), True), (_transform(row=[0.0, 0.0, 5e-5, 1.0]), True),
         (_transform(scale=1 + 1e-3), False),
         (_transform(flip=True), False), (_transform(row=[0.0, 0.0, 1e-3, 1.0]), False)]


def _entry_points(T):
    """Call each public function that validates a rigid transform with T (world->camera for the
    TSDF, model->world for the pose queries)."""
    depth = np.full((8, 8), 0.5, np.float32)
    K = np.array([[8.0, 0.0, 4.0], [0.0, 8.0, 4.0], [0.0, 0.0, 1.0]])
    model = np.array([[0.0, 0.0, 0.0], [0.01, 0.0, 0.0], [0.0, 0.01, 0.0]], np.float32)
    yield "integrate", lambda: SparseTSDF(0.01).integrate(depth, K, T, depth_scale=1.0)
    yield "integrate_views", lambda: SparseTSDF(0.01).integrate_views([depth, depth], K, np.stack([np.eye(4), T]),
                                                                      depth_scale=1.0)
    yield "backproject", lambda: backproject(depth, K, T, depth_scale=1.0)
    yield "nearest_surface", lambda: nearest_surface(model, model, np.zeros(3, np.int32), T[None])
    yield "batched_icp", lambda: batched_icp(model, np.zeros(3, np.int32), model, np.zeros(3, np.int32), T[None],
                                             max_iterations=1)


@pytest.mark.parametrize("case", range(len(CASES)))
def test_every_entry_point_agrees(case):
    T, accepted = CASES[case]
    for name, call in _entry_points(T):
        if accepted:
            call()
        else:
            with pytest.raises(ValueError, match="rigid"):
                call()


def test_check_rigid_shapes_and_messages():
    assert check_rigid(np.eye(4), "T").shape == (4, 4)
    assert check_rigid(np.zeros((0, 4, 4)), "T", stack=True).shape == (0, 4, 4)
    stack = np.stack([np.eye(4), _transform(scale=1.01)])
    with pytest.raises(ValueError, match=r"poses\[1\] must be a rigid transform .*det R = 1\.03"):
        check_rigid(stack, "poses", stack=True)
    with pytest.raises(ValueError, match=r"poses must have shape \(3, 4, 4\)"):
        check_rigid(stack, "poses", stack=True, count=3)
    with pytest.raises(ValueError, match="T must be a 4x4"):
        check_rigid(stack, "T")
    bad = np.eye(4)
    bad[0, 3] = np.nan
    with pytest.raises(ValueError, match="non-finite"):
        check_rigid(bad, "T")

    class FormatError(ValueError):
        pass

    with pytest.raises(FormatError, match="pose.yaml"):
        check_rigid(_transform(flip=True), "pose.yaml", error=FormatError)
    assert RIGID_ATOL == 1e-4
