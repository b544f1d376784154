"""Reader of the MV-YCB SymMovCam layout (not BOP) into the shared `MultiViewSample`.

Layout, as SyMFM6D's loader reads it:
  ROOT/data/sequence%09d/depth/depth%04d.png, segment/segment%04d.png, poses/pose%04d.yaml
  ROOT/image_sets/{train,val}.txt   lines 'sequence%09d/TYPE%04d' (one per image)
  ROOT/dataset_config/classes_with_numbers.txt   lines '002_master_chef_can' (obj_id = line number, 1-based)
Conventions (the dataset's, converted here once):
  * intrinsics fx = fy = 497.77..., c = (320, 240) for 640x480 images;
  * depth = png / 65536 metres, then divided by cos of the pixel's ray angle,
    atan(|(u, v) - c| / f), as SyMFM6D does, to give z-depth;
  * pose%04d.yaml: 'cam' is Blender's camera->world 4x4; negating its columns 1 and 2 gives the
    OpenCV camera->world, whose inverse is the world->camera extrinsic. Every other key is an
    object instance ('master_chef_can.001' style) with 'matrix' (model->camera, Blender export):
    negating row 1 gives the OpenCV model->camera pose; 'in_frame' flags visibility.
  * segment%04d.png holds class ids per pixel (each class appears once per scene), which become
    the instance masks.
A sample is one sequence with its frames (default 50..53, the SymMovCam views); GT poses come
from the reference frame. visib_fract is 0 for objects not in frame and NaN otherwise (the
dataset has no unoccluded silhouettes). `image_frame_offset` reads images from frame + offset
while poses stay at the frame (SyMFM6D's noisy-camera-pose variant uses the number of views).
"""
from __future__ import annotations

import re
from pathlib import Path
from typing import Optional, Sequence

import numpy as np

from ..rigid import check_rigid
from .sample import MultiViewSample

FOCAL = 497.77777777777777
PRINCIPAL = (320.0, 240.0)
BLENDER_TO_OPENCV = np.diag([1.0, -1.0, -1.0, 1.0])


class MvYcbFormatError(ValueError):
    """A SymMovCam file is missing or malformed; the message names the file."""


def _yaml():
    try:
        import yaml
    except ImportError:
        raise ImportError("reading MV-YCB pose files needs PyYAML (pip install pyyaml)") from None
    return yaml


def symmovcam_intrinsics() -> np.ndarray:
    return np.array([[FOCAL, 0.0, PRINCIPAL[0]], [0.0, FOCAL, PRINCIPAL[1]], [0.0, 0.0, 1.0]])


def depth_from_symmovcam(raw: np.ndarray, K: np.ndarray) -> np.ndarray:
    """z-depth in metres from a SymMovCam depth PNG: raw / 65536, divided by cos of the ray angle."""
    h, w = raw.shape
    v, u = np.mgrid[:h, :w]
    radius = np.sqrt((u - K[0, 2]) ** 2 + (v - K[1, 2]) ** 2)
    return (raw.astype(np.float64) / 65536.0 / np.cos(np.arctan(radius / K[0, 0]))).astype(np.float32)


def _check_rigid(T, where):
    # a pose that is no rigid transform after the Blender -> OpenCV axis change means the file
    # does not follow the SymMovCam convention
    return check_rigid(T, f"{where} (after the SymMovCam axis convention)", error=MvYcbFormatError)


def cam_w2c_from_yaml(cam) -> np.ndarray:
    """World->camera (OpenCV) from the YAML 'cam' entry (Blender camera->world)."""
    c2w = np.asarray(cam, dtype=np.float64).reshape(4, 4) @ BLENDER_TO_OPENCV  # columns 1, 2 negated
    return np.linalg.inv(c2w)


def object_m2c_from_yaml(matrix) -> np.ndarray:
    """Model->camera (OpenCV) from an object's YAML 'matrix' (row 1 negated)."""
    T = np.asarray(matrix, dtype=np.float64).reshape(4, 4).copy()
    T[1, :] *= -1.0
    T[3] = [0.0, 0.0, 0.0, 1.0]
    return T


class MvYcbDataset:
    """SymMovCam samples, one per sequence (see the module docstring).

    split: 'train' or 'val' (sequences listed in image_sets/<split>.txt) or None (all sequences).
    frames: frame numbers forming one multi-view sample; reference_view indexes into them.
    """

    def __init__(self, root, split: Optional[str] = "val", frames: Sequence[int] = (50, 51, 52, 53),
                 reference_view: int = 0, image_frame_offset: int = 0, load_masks: bool = True):
        self.root = Path(root)
        self.data_dir = self.root / "data"
        if not self.data_dir.is_dir():
            raise MvYcbFormatError(f"{self.data_dir}: folder not found")
        self.frames = [int(f) for f in frames]
        if not 0 <= reference_view < len(self.frames):
            raise ValueError(f"reference_view {reference_view} outside [0, {len(self.frames)})")
        self.reference_view = reference_view
        self.image_frame_offset = int(image_frame_offset)
        self.load_masks = load_masks
        self.classes = self._classes()
        if split is None:
            self.sequences = sorted(d.name for d in self.data_dir.iterdir() if d.is_dir() and d.name.startswith("sequence"))
        else:
            path = self.root / "image_sets" / f"{split}.txt"
            if not path.is_file():
                raise MvYcbFormatError(f"{path}: file not found")
            seen = []
            for n, line in enumerate(path.read_text().split()):
                m = re.fullmatch(r"(sequence\d+)/\w*?\d+", line.strip())
                if not m:
                    raise MvYcbFormatError(f"{path}: line {n + 1} {line!r} is not 'sequenceN/TYPEFFFF'")
                if m.group(1) not in seen:
                    seen.append(m.group(1))
            self.sequences = seen
        if not self.sequences:
            raise MvYcbFormatError(f"{self.root}: no sequences")

    def _classes(self) -> dict:
        path = self.root / "dataset_config" / "classes_with_numbers.txt"
        if not path.is_file():
            raise MvYcbFormatError(f"{path}: file not found")
        out = {}
        for n, line in enumerate(l.strip() for l in path.read_text().splitlines()):
            if not line:
                continue
            m = re.fullmatch(r"\d+_(.+)", line)
            out[m.group(1) if m else line] = n + 1
        return out

    def __len__(self):
        return len(self.sequences)

    def __iter__(self):
        for i in range(len(self)):
            yield self[i]

    def _read_png(self, path: Path) -> np.ndarray:
        from PIL import Image

        if not path.is_file():
            raise MvYcbFormatError(f"{path}: image not found")
        with Image.open(path) as im:
            return np.array(im)

    def __getitem__(self, index: int) -> MultiViewSample:
        seq = self.sequences[index]
        sd = self.data_dir / seq
        K = symmovcam_intrinsics()
        yaml = _yaml()
        depths, Ts, poses_per_view, segs = [], [], [], []
        for f in self.frames:
            pose_path = sd / "poses" / f"pose{f:04d}.yaml"
            if not pose_path.is_file():
                raise MvYcbFormatError(f"{pose_path}: file not found")
            try:
                data = yaml.safe_load(pose_path.read_text())
            except yaml.YAMLError as e:
                raise MvYcbFormatError(f"{pose_path}: malformed YAML ({e})") from None
            if not isinstance(data, dict) or "cam" not in data:
                raise MvYcbFormatError(f"{pose_path}: missing the 'cam' entry")
            try:
                T_w2c = cam_w2c_from_yaml(data["cam"])
            except (ValueError, np.linalg.LinAlgError) as e:
                raise MvYcbFormatError(f"{pose_path}: 'cam' is not an invertible 4x4 matrix ({e})") from None
            T_w2c = _check_rigid(T_w2c, f"{pose_path} 'cam'")
            objects = {}
            for name, entry in data.items():
                if name == "cam":
                    continue
                if not isinstance(entry, dict) or "matrix" not in entry:
                    raise MvYcbFormatError(f"{pose_path}: object {name!r} has no 'matrix'")
                cls = re.sub(r"\.\d+$", "", str(name))
                if cls not in self.classes:
                    raise MvYcbFormatError(f"{pose_path}: object {name!r} is not in classes_with_numbers.txt")
                T_m2c = _check_rigid(object_m2c_from_yaml(entry["matrix"]), f"{pose_path} {name!r}")
                objects[str(name)] = (self.classes[cls], T_m2c, bool(entry.get("in_frame", True)))
            raw = self._read_png(sd / "depth" / f"depth{f + self.image_frame_offset:04d}.png")
            if raw.ndim != 2:
                raise MvYcbFormatError(f"{sd / 'depth'}: depth{f + self.image_frame_offset:04d}.png is not single-channel")
            depths.append(depth_from_symmovcam(raw, K))
            Ts.append(T_w2c)
            poses_per_view.append(objects)
            if self.load_masks:
                seg = self._read_png(sd / "segment" / f"segment{f + self.image_frame_offset:04d}.png")
                if seg.shape[:2] != raw.shape:
                    raise MvYcbFormatError(f"{sd / 'segment'}: segment{f:04d}.png size differs from its depth image")
                segs.append(seg if seg.ndim == 2 else seg[..., 0])
        ref = self.reference_view
        names = sorted(poses_per_view[ref])
        obj_ids = np.array([poses_per_view[ref][n][0] for n in names], dtype=np.int64)
        poses = np.array([np.linalg.inv(Ts[ref]) @ poses_per_view[ref][n][1] for n in names]).reshape(-1, 4, 4)
        C = len(self.frames)
        visib = np.full((len(names), C), np.nan)
        for c in range(C):
            for i, n in enumerate(names):
                if n not in poses_per_view[c] or not poses_per_view[c][n][2]:
                    visib[i, c] = 0.0
        masks = None
        if self.load_masks:
            masks = []
            for seg in segs:
                m = np.full(seg.shape, -1, dtype=np.int32)
                for i, oid in enumerate(obj_ids):
                    m[seg == oid] = i
                masks.append(m)
        seq_id = int(re.sub(r"\D", "", seq) or 0)
        return MultiViewSample(
            scene_id=seq_id, group_id=index, depths=depths, Ks=np.repeat(K[None], C, 0), T_w2c=np.array(Ts),
            sensors=[""] * C, image_ids=list(self.frames), poses_m2w=poses, obj_ids=obj_ids, visib_fract=visib,
            reference_view=ref, instance_masks=masks, meta={"source": str(self.root), "sequence": seq})


def ycb_class_folders(root) -> dict:
    """{obj_id: folder name ('002_master_chef_can')} from dataset_config/classes_with_numbers.txt
    (obj_id = 1-based line number, as MvYcbDataset numbers classes)."""
    path = Path(root) / "dataset_config" / "classes_with_numbers.txt"
    if not path.is_file():
        raise MvYcbFormatError(f"{path}: file not found")
    lines = [line.strip() for line in path.read_text().splitlines()]
    return {n + 1: line for n, line in enumerate(lines) if line}


def load_ycb_models(root, models_dir) -> dict:
    """{obj_id: (P, 3) float64 model points in metres} from YCB-Video's MODELS/<NNN_name>/points.xyz."""
    out = {}
    for obj_id, name in ycb_class_folders(root).items():
        path = Path(models_dir) / name / "points.xyz"
        if not path.is_file():
            raise MvYcbFormatError(f"{path}: model points not found (YCB-Video layout: MODELS/{name}/points.xyz)")
        pts = np.loadtxt(path, dtype=np.float64, ndmin=2)
        if pts.shape[1] < 3 or not len(pts):
            raise MvYcbFormatError(f"{path}: expected lines of x y z")
        out[obj_id] = pts[:, :3]
    return out
