"""BOP result files: pose estimates as BOP CSV (read and written) and score files as JSON.

The BOP CSV format (bop_toolkit_lib.inout.load_bop_results / save_bop_results, "bop19"):

    scene_id,im_id,obj_id,score,R,t,time
    1,3,8,0.93,r11 r12 r13 r21 r22 r23 r31 r32 r33,tx ty tz,0.412

R is the model->camera rotation, 9 values row-major separated by spaces; t the model->camera
translation in millimetres; time the run time for the whole image in seconds (the same for all
estimates of an image; -1 when unknown). The header line is optional on reading, as in the
toolkit.

Units: the library works in metres, BOP files in millimetres. Every length that crosses this
file boundary goes through `convert_length`, the one place the factor lives; `PoseEstimate.t`
is in metres once read (or in the unit asked for with `unit=`).

Files are written to a temporary name in the destination folder and renamed, so a reader never
sees a half-written file. Malformed input raises ValueError naming the file and the line.
"""
from __future__ import annotations

import json
import math
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable

import numpy as np

from .._io import atomic_write_text

__all__ = ["convert_length", "PoseEstimate", "read_bop_results", "write_bop_results",
           "write_scores_json", "read_scores_json", "atomic_write_text", "BOP_CSV_HEADER"]

BOP_CSV_HEADER = "scene_id,im_id,obj_id,score,R,t,time"

_METRES_PER_UNIT = {"m": 1.0, "mm": 1e-3}


def convert_length(values: Any, from_unit: str, to_unit: str) -> Any:
    """Lengths converted between 'm' and 'mm' (the one mm <-> m conversion at the BOP boundary).

    Scalars come back as float, arrays as float64 numpy arrays. The same unit returns the values
    unchanged in value, so that data already in millimetres keeps the toolkit's exact numbers.
    """
    for name, unit in (("from_unit", from_unit), ("to_unit", to_unit)):
        if unit not in _METRES_PER_UNIT:
            raise ValueError(f"{name}: expected one of {sorted(_METRES_PER_UNIT)}, got {unit!r}")
    arr = np.asarray(values, dtype=np.float64)
    if from_unit != to_unit:
        if from_unit == "mm" and to_unit == "m":
            arr = arr / 1000.0
        else:
            arr = arr * 1000.0
    return float(arr) if arr.ndim == 0 else arr


@dataclass
class PoseEstimate:
    """One estimated pose: model -> evaluation camera, t in the library's unit (metres by default)."""
    scene_id: int
    im_id: int
    obj_id: int
    score: float
    R: np.ndarray
    t: np.ndarray
    time: float = -1.0
    extra: dict = field(default_factory=dict, repr=False)

    def __post_init__(self):
        self.R = np.asarray(self.R, dtype=np.float64).reshape(3, 3)
        self.t = np.asarray(self.t, dtype=np.float64).reshape(3)


def _numbers(text: str, count: int, what: str, where: str) -> np.ndarray:
    parts = text.split()
    if len(parts) != count:
        raise ValueError(f"{where}: {what} must have {count} space-separated numbers, got {len(parts)} ({text.strip()!r})")
    try:
        vals = np.array([float(p) for p in parts], dtype=np.float64)
    except ValueError:
        raise ValueError(f"{where}: {what} is not a list of numbers ({text.strip()!r})") from None
    if not np.all(np.isfinite(vals)):
        raise ValueError(f"{where}: {what} has a non-finite value ({text.strip()!r})")
    return vals


def _integer(text: str, what: str, where: str) -> int:
    try:
        return int(text.strip())
    except ValueError:
        raise ValueError(f"{where}: {what} must be an integer, got {text.strip()!r}") from None


def _real(text: str, what: str, where: str) -> float:
    try:
        v = float(text.strip())
    except ValueError:
        raise ValueError(f"{where}: {what} must be a number, got {text.strip()!r}") from None
    if not math.isfinite(v):
        raise ValueError(f"{where}: {what} must be finite, got {text.strip()!r}")
    return v


def read_bop_results(path: str | os.PathLike, unit: str = "m") -> list[PoseEstimate]:
    """Estimates of a BOP CSV file, in file order, t converted from mm to `unit`."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such results file")
    out = []
    with open(path, "r") as f:
        for line_no, line in enumerate(f, start=1):
            if line_no == 1 and BOP_CSV_HEADER in line:
                continue
            if not line.strip():
                continue
            where = f"{path}:{line_no}"
            elems = line.rstrip("\r\n").split(",")
            if len(elems) != 7:
                raise ValueError(f"{where}: expected 7 comma-separated fields ({BOP_CSV_HEADER}), got {len(elems)}")
            R = _numbers(elems[4], 9, "R", where).reshape(3, 3)
            t_mm = _numbers(elems[5], 3, "t", where)
            out.append(PoseEstimate(
                scene_id=_integer(elems[0], "scene_id", where),
                im_id=_integer(elems[1], "im_id", where),
                obj_id=_integer(elems[2], "obj_id", where),
                score=_real(elems[3], "score", where),
                R=R,
                t=convert_length(t_mm, "mm", unit),
                time=_real(elems[6], "time", where),
            ))
    return out


def write_bop_results(path: str | os.PathLike, estimates: Iterable[PoseEstimate], unit: str = "m") -> None:
    """Write estimates (t in `unit`) as a BOP CSV file with t in mm; floats at full precision."""
    lines = [BOP_CSV_HEADER]
    for k, e in enumerate(estimates):
        R = np.asarray(e.R, dtype=np.float64).reshape(-1)
        t = convert_length(np.asarray(e.t, dtype=np.float64).reshape(-1), unit, "mm")
        if R.size != 9 or t.size != 3:
            raise ValueError(f"estimates[{k}]: expected R with 9 values and t with 3, got {R.size} and {t.size}")
        if not (np.all(np.isfinite(R)) and np.all(np.isfinite(t)) and math.isfinite(float(e.score))):
            raise ValueError(f"estimates[{k}] (scene {e.scene_id}, image {e.im_id}, object {e.obj_id}): non-finite R, t or score")
        lines.append("{},{},{},{},{},{},{}".format(
            int(e.scene_id), int(e.im_id), int(e.obj_id), repr(float(e.score)),
            " ".join(repr(float(v)) for v in R), " ".join(repr(float(v)) for v in t), repr(float(e.time))))
    atomic_write_text(path, "\n".join(lines) + "\n")


def _jsonable(x: Any) -> Any:
    if isinstance(x, dict):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    if isinstance(x, np.ndarray):
        return _jsonable(x.tolist())
    if isinstance(x, (np.integer,)):
        return int(x)
    if isinstance(x, (float, np.floating)):
        v = float(x)
        # JSON has no inf/nan: an undefined score (no ground truth) is written as null
        return v if math.isfinite(v) else None
    return x


def write_scores_json(path: str | os.PathLike, scores: dict) -> None:
    """Scores (as returned by the evaluators) to JSON; object ids become string keys, nan -> null."""
    atomic_write_text(path, json.dumps(_jsonable(scores), indent=2, sort_keys=True) + "\n")


def read_scores_json(path: str | os.PathLike) -> dict:
    path = Path(path)
    try:
        with open(path) as f:
            return json.load(f)
    except json.JSONDecodeError as e:
        raise ValueError(f"{path}: malformed JSON ({e})") from None
