"""Object symmetry transformations from a BOP models_info.json entry, as the BOP toolkit builds them.

The BOP metrics (MSSD, MSPD) take the minimum pose error over a set of symmetry transformations
{'R': (3, 3), 't': (3, 1)} that map the model onto itself. That set is built from a model_info
entry the same way `bop_toolkit_lib.misc.get_symmetry_transformations` does, so that the errors,
and hence the AP scores, are the toolkit's:

* the discrete set is the identity followed by every `symmetries_discrete` entry (a 4x4 matrix,
  16 numbers row-major, its translation in the model's units);
* every `symmetries_continuous` entry {axis, offset} is discretised into n = ceil(pi / step)
  rotations about the axis through `offset`, at angles 2 pi i / n (i = 0..n-1, identity
  included), with t = -R offset + offset. `max_sym_disc_step` is the largest fraction of the
  diameter that the vertex farthest from the axis travels between two consecutive rotations
  (an arc of pi * diameter split into n steps), hence n = ceil(pi / step): 315 at 0.01;
* the result is every (continuous, discrete) combination, R = R_c R_d, t = R_c t_d + t_c,
  ordered discrete-major as in the toolkit; without continuous symmetries it is the discrete
  set itself.

Translations stay in the units of the model_info (millimetres for BOP datasets); the library
works in metres, so callers convert with `scale_symmetries` (one multiplication of t).
`stack_symmetries` packs the list into arrays for the batched metrics.
"""
from __future__ import annotations

import math
from typing import Any, Mapping, Sequence

import numpy as np

__all__ = ["symmetry_transformations", "scale_symmetries", "stack_symmetries", "rotation_about_axis"]


def rotation_about_axis(angle: float, axis: Sequence[float]) -> np.ndarray:
    """3x3 rotation by `angle` radians about the direction `axis` (normalised here; Rodrigues)."""
    direction = np.asarray(axis, dtype=np.float64).reshape(-1)
    if direction.shape != (3,):
        raise ValueError(f"axis: expected 3 numbers, got shape {direction.shape}")
    norm = np.linalg.norm(direction)
    if not np.isfinite(norm) or norm == 0.0:
        raise ValueError(f"axis: expected a finite non-zero direction, got {direction.tolist()}")
    d = direction / norm
    c, s = math.cos(angle), math.sin(angle)
    cross = np.array([[0.0, -d[2], d[1]], [d[2], 0.0, -d[0]], [-d[1], d[0], 0.0]])
    return c * np.eye(3) + s * cross + (1.0 - c) * np.outer(d, d)


def _discrete_set(model_info: Mapping[str, Any]) -> list[dict[str, np.ndarray]]:
    discrete = [{"R": np.eye(3), "t": np.zeros((3, 1))}]
    for k, sym in enumerate(model_info.get("symmetries_discrete", None) or []):
        m = np.asarray(sym, dtype=np.float64).reshape(-1)
        if m.size != 16 or not np.all(np.isfinite(m)):
            raise ValueError(
                f"model_info['symmetries_discrete'][{k}]: expected 16 finite numbers (a row-major 4x4 "
                f"matrix), got {m.size} values")
        m = m.reshape(4, 4)
        discrete.append({"R": m[:3, :3].copy(), "t": m[:3, 3].reshape(3, 1).copy()})
    return discrete


def _continuous_set(model_info: Mapping[str, Any], max_sym_disc_step: float) -> list[dict[str, np.ndarray]]:
    continuous = []
    for k, sym in enumerate(model_info.get("symmetries_continuous", None) or []):
        where = f"model_info['symmetries_continuous'][{k}]"
        if not isinstance(sym, Mapping) or "axis" not in sym or "offset" not in sym:
            raise ValueError(f"{where}: expected a mapping with 'axis' and 'offset', got {sym!r}")
        offset = np.asarray(sym["offset"], dtype=np.float64).reshape(-1)
        if offset.shape != (3,) or not np.all(np.isfinite(offset)):
            raise ValueError(f"{where}['offset']: expected 3 finite numbers, got {sym['offset']!r}")
        offset = offset.reshape(3, 1)
        n_steps = int(math.ceil(math.pi / max_sym_disc_step))
        step = 2.0 * math.pi / n_steps
        for i in range(n_steps):
            try:
                R = rotation_about_axis(i * step, sym["axis"])
            except ValueError as e:
                raise ValueError(f"{where}['axis']: {e}") from None
            continuous.append({"R": R, "t": -R @ offset + offset})
    return continuous


def symmetry_transformations(model_info: Mapping[str, Any], max_sym_disc_step: float = 0.01) -> list[dict[str, np.ndarray]]:
    """The object's symmetry transformations, built as bop_toolkit_lib.misc.get_symmetry_transformations.

    model_info: one entry of models_info.json (keys 'symmetries_discrete' and/or
        'symmetries_continuous' when the object has them; other keys are ignored).
    max_sym_disc_step: largest fraction of the diameter travelled by the farthest vertex between
        consecutive discretised rotations of a continuous symmetry (n = ceil(pi / step)).
    Returns a list of {'R': (3, 3) float64, 't': (3, 1) float64}, identity first, t in the units of
    model_info.
    """
    if not isinstance(model_info, Mapping):
        raise TypeError(f"model_info: expected a mapping (a models_info.json entry), got {type(model_info).__name__}")
    step = float(max_sym_disc_step)
    if not (step > 0.0 and math.isfinite(step)):
        raise ValueError(f"max_sym_disc_step: expected a positive finite number, got {max_sym_disc_step!r}")
    discrete = _discrete_set(model_info)
    continuous = _continuous_set(model_info, step)
    if not continuous:
        return discrete
    combined = []
    for d in discrete:
        for c in continuous:
            combined.append({"R": c["R"] @ d["R"], "t": c["R"] @ d["t"] + c["t"]})
    return combined


def scale_symmetries(syms: Sequence[Mapping[str, np.ndarray]], factor: float) -> list[dict[str, np.ndarray]]:
    """The same transformations with translations multiplied by `factor` (e.g. 1e-3 for mm -> m)."""
    return [{"R": np.asarray(s["R"], dtype=np.float64), "t": np.asarray(s["t"], dtype=np.float64).reshape(3, 1) * factor}
            for s in syms]


def stack_symmetries(syms: Sequence[Mapping[str, np.ndarray]]) -> tuple[np.ndarray, np.ndarray]:
    """(S, 3, 3) rotations and (S, 3) translations of a symmetry list (an empty list: identity)."""
    if len(syms) == 0:
        return np.eye(3)[None], np.zeros((1, 3))
    R = np.stack([np.asarray(s["R"], dtype=np.float64).reshape(3, 3) for s in syms])
    t = np.stack([np.asarray(s["t"], dtype=np.float64).reshape(3) for s in syms])
    return R, t
