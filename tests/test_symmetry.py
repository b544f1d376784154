"""Symmetry sets built from models_info entries: sizes, validity, and hand-computed members."""
import math

import numpy as np
import pytest

from sdt6d_warp.data.symmetry import (rotation_about_axis, scale_symmetries, stack_symmetries,
                                      symmetry_transformations)

# 180 degrees about z with a translation (a part whose frame is off its symmetry axis), in mm
FLIP_Z = [-1, 0, 0, 20, 0, -1, 0, 10, 0, 0, 1, 0, 0, 0, 0, 1]
FLIP_X = [1, 0, 0, 0, 0, -1, 0, 0, 0, 0, -1, 0, 0, 0, 0, 1]


def _is_rotation(R):
    return np.allclose(R @ R.T, np.eye(3), atol=1e-12) and np.isclose(np.linalg.det(R), 1.0)


def test_no_symmetry_is_identity_only():
    syms = symmetry_transformations({"diameter": 100.0})
    assert len(syms) == 1
    np.testing.assert_array_equal(syms[0]["R"], np.eye(3))
    np.testing.assert_array_equal(syms[0]["t"], np.zeros((3, 1)))
    assert syms[0]["t"].shape == (3, 1)


def test_discrete_only():
    syms = symmetry_transformations({"symmetries_discrete": [FLIP_Z, FLIP_X]})
    assert len(syms) == 3
    np.testing.assert_array_equal(syms[1]["R"], np.diag([-1.0, -1.0, 1.0]))
    np.testing.assert_array_equal(syms[1]["t"], np.array([[20.0], [10.0], [0.0]]))
    np.testing.assert_array_equal(syms[2]["R"], np.diag([1.0, -1.0, -1.0]))


@pytest.mark.parametrize("step,count", [(0.01, 315), (0.1, 32), (0.5, 7), (math.pi / 4, 4), (1.0, 4), (4.0, 1)])
def test_continuous_only_counts(step, count):
    info = {"symmetries_continuous": [{"axis": [0, 0, 1], "offset": [0, 0, 0]}]}
    syms = symmetry_transformations(info, max_sym_disc_step=step)
    assert len(syms) == count
    # the angles are 2 pi i / n: consecutive rotations about z differ by that step
    angles = [math.atan2(s["R"][1, 0], s["R"][0, 0]) % (2 * math.pi) for s in syms]
    np.testing.assert_allclose(angles, [2 * math.pi * i / count for i in range(count)], atol=1e-12)
    np.testing.assert_array_equal(syms[0]["R"], np.eye(3))


def test_default_step_is_315():
    info = {"symmetries_continuous": [{"axis": [0, 1, 0], "offset": [0, 0, 0]}]}
    assert len(symmetry_transformations(info)) == 315


def test_continuous_offset_fixes_axis_points():
    # rotation about the axis x = 5, y = 0 (direction z): points on that axis stay put
    info = {"symmetries_continuous": [{"axis": [0, 0, 2.0], "offset": [5.0, 0.0, 0.0]}]}
    syms = symmetry_transformations(info, max_sym_disc_step=0.5)
    on_axis = np.array([[5.0], [0.0], [7.0]])
    for s in syms:
        assert _is_rotation(s["R"])
        np.testing.assert_allclose(s["R"] @ on_axis + s["t"], on_axis, atol=1e-12)
    # the quarter turn (n = 4 at step pi/4) maps (6, 0, 0) to (5, 1, 0)
    quarter = symmetry_transformations(info, max_sym_disc_step=math.pi / 4)[1]
    np.testing.assert_allclose(quarter["R"] @ np.array([[6.0], [0], [0]]) + quarter["t"], [[5.0], [1.0], [0.0]], atol=1e-12)


def test_combined_is_product_and_composed_in_toolkit_order():
    info = {"symmetries_discrete": [FLIP_X],
            "symmetries_continuous": [{"axis": [0, 0, 1], "offset": [1.0, 2.0, 0.0]}]}
    syms = symmetry_transformations(info, max_sym_disc_step=0.5)
    assert len(syms) == 2 * 7
    # discrete-major: entry 7 + i is continuous rotation i applied after the x flip
    Rc = rotation_about_axis(2 * math.pi * 3 / 7, [0, 0, 1])
    tc = -Rc @ np.array([[1.0], [2.0], [0.0]]) + np.array([[1.0], [2.0], [0.0]])
    Rd = np.diag([1.0, -1.0, -1.0])
    np.testing.assert_allclose(syms[7 + 3]["R"], Rc @ Rd, atol=1e-12)
    np.testing.assert_allclose(syms[7 + 3]["t"], tc, atol=1e-12)  # t_d = 0
    # with a translated discrete symmetry: t = R_c t_d + t_c
    info["symmetries_discrete"] = [FLIP_Z]
    syms = symmetry_transformations(info, max_sym_disc_step=0.5)
    np.testing.assert_allclose(syms[7 + 3]["t"], Rc @ np.array([[20.0], [10.0], [0.0]]) + tc, atol=1e-12)
    assert len(symmetry_transformations(info, 0.01)) == 2 * 315


def test_two_continuous_axes_concatenate():
    # the toolkit concatenates the rotations of several continuous entries (a sphere-like part)
    info = {"symmetries_continuous": [{"axis": [0, 0, 1], "offset": [0, 0, 0]},
                                      {"axis": [1, 0, 0], "offset": [0, 0, 0]}]}
    assert len(symmetry_transformations(info, 0.1)) == 64


def test_scale_and_stack():
    syms = symmetry_transformations({"symmetries_discrete": [FLIP_Z]})
    metres = scale_symmetries(syms, 1e-3)
    np.testing.assert_allclose(metres[1]["t"], [[0.02], [0.01], [0.0]])
    R, t = stack_symmetries(metres)
    assert R.shape == (2, 3, 3) and t.shape == (2, 3)
    np.testing.assert_allclose(t[1], [0.02, 0.01, 0.0])


@pytest.mark.parametrize("info,match", [
    ({"symmetries_discrete": [[1, 0, 0]]}, "symmetries_discrete'\\]\\[0\\]"),
    ({"symmetries_continuous": [{"axis": [0, 0, 0], "offset": [0, 0, 0]}]}, "axis"),
    ({"symmetries_continuous": [{"axis": [0, 0, 1]}]}, "offset"),
    ({"symmetries_continuous": [{"axis": [0, 0, 1], "offset": [0, 0]}]}, "offset"),
])
def test_bad_model_info(info, match):
    with pytest.raises(ValueError, match=match):
        symmetry_transformations(info)


def test_bad_step():
    with pytest.raises(ValueError, match="max_sym_disc_step"):
        symmetry_transformations({}, max_sym_disc_step=0)
