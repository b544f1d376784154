"""Reader of multi-view BOP-format datasets (IPD and other BOP-Industrial layouts, classic BOP).

Layout read (https://github.com/thodan/bop_toolkit/blob/master/docs/bop_datasets_format.md):
  ROOT/models[_eval]/obj_XXXXXX.ply (mm) + models_info.json
  ROOT/<split>/<scene:06d>/scene_camera[_S].json, scene_gt[_S].json, scene_gt_info[_S].json,
       depth[_S]/<im:06d>.png, mask_visib[_S]/<im:06d>_<gt:06d>.png
  ROOT/test_targets_multiview_bop25.json (optional)
where _S is a sensor suffix as IPD names them (_photoneo, _cam1, ...), or nothing for the plain
single-sensor names (sensor name '' then). Sensors are discovered per scene from the
scene_camera_*.json files.

Each item is a `MultiViewSample` for one (scene, image group):
  * groups come from test_targets_multiview_bop25.json when present (entries with 'scene_id' and
    'im_id' as an int shared by all sensors, a list of ints, or a list of [sensor, im_id] pairs;
    entries repeated per object collapse to one group), otherwise from images with the same
    im_id across sensors, otherwise from `grouping`: an int k (consecutive images of each
    sensor in groups of k) or a callable(scene_id, {sensor: [im_ids]}) -> [[(sensor, im_id)]].
  * GT poses are taken from the reference view and moved to the world by its extrinsics; other
    views' GT entries are matched to them by obj_id and world position for their visib_fract.
    The reference is `reference_sensor` when given, else the sensor the BOP toolkit scores the
    dataset in (its `eval_sensor`: IPD photoneo, XYZ-IBD xyz, ITODD-MV 3dlong), the dataset
    known by its folder name or else by its sensor names; for any other dataset the first
    sensor in sorted order.
  * All millimetres become metres in sample.py's conversion functions and nowhere else.

Bad data raises `BopFormatError` naming the file and what was expected.
"""
from __future__ import annotations

import json
import math
import re
from pathlib import Path
from typing import Callable, Optional, Sequence, Union

import numpy as np

from .sample import MultiViewSample, depth_from_bop, pose_from_bop, symmetries_from_bop, vertices_from_bop

TARGETS_MULTIVIEW = "test_targets_multiview_bop25.json"


class BopFormatError(ValueError):
    """A BOP file is missing, malformed or inconsistent; the message names the file."""


# The BOP toolkit's eval_sensor per multi-sensor dataset (bop_toolkit_lib/dataset_params.py,
# get_split_params) with the dataset's sensor names, by which a folder of another name is known.
EVAL_SENSORS = {
    "ipd": ("photoneo", frozenset({"photoneo", "cam1", "cam2", "cam3"})),
    "xyzibd": ("xyz", frozenset({"photoneo", "xyz", "realsense"})),
    "itoddmv": ("3dlong", frozenset({"3dlong", "cam0", "cam1", "cam2"})),
}


def default_reference_sensor(sensors: Sequence[str], dataset_name: Optional[str] = None) -> str:
    """The sensor poses are scored in when none is named: the toolkit's eval sensor of the
    dataset (known by `dataset_name`, e.g. the root folder's name, or else as the one known
    dataset whose sensors include all of `sensors` and its eval sensor), else the first of
    `sensors` in sorted order."""
    present = set(sensors)
    if not present:
        raise ValueError("sensors: expected at least one sensor name")
    name = (dataset_name or "").lower().replace("_", "").replace("-", "")
    if name in EVAL_SENSORS and EVAL_SENSORS[name][0] in present:
        return EVAL_SENSORS[name][0]
    fits = {ev for ev, names in EVAL_SENSORS.values() if ev in present and present <= names}
    if len(fits) == 1:
        return fits.pop()
    return sorted(present)[0]


def load_json(path: Path):
    path = Path(path)
    if not path.is_file():
        raise BopFormatError(f"{path}: file not found")
    try:
        with open(path) as f:
            return json.load(f)
    except json.JSONDecodeError as e:
        raise BopFormatError(f"{path}: malformed JSON ({e})") from None


def load_depth_png(path: Path, depth_scale: float, expected_size=None) -> np.ndarray:
    """Depth in metres from a BOP 16-bit PNG; checks dtype and (W, H) when `expected_size`."""
    from PIL import Image

    path = Path(path)
    if not path.is_file():
        raise BopFormatError(f"{path}: depth image not found")
    try:
        with Image.open(path) as im:
            mode = im.mode
            raw = np.array(im)
    except Exception as e:  # pillow raises several types for broken files
        raise BopFormatError(f"{path}: unreadable image ({e})") from None
    if raw.ndim != 2 or mode not in ("I;16", "I;16B", "I;16L", "I"):
        raise BopFormatError(f"{path}: expected a single-channel 16-bit depth PNG, got mode {mode} shape {raw.shape}")
    if mode == "I" and (raw.min() < 0 or raw.max() > 65535):
        raise BopFormatError(f"{path}: depth values outside the uint16 range")
    if expected_size is not None and (raw.shape[1], raw.shape[0]) != tuple(expected_size):
        raise BopFormatError(f"{path}: depth is {raw.shape[1]}x{raw.shape[0]}, expected {expected_size[0]}x{expected_size[1]}")
    return depth_from_bop(raw.astype(np.uint16), depth_scale)


def load_mask_png(path: Path, shape) -> np.ndarray:
    from PIL import Image

    path = Path(path)
    try:
        with Image.open(path) as im:
            m = np.array(im)
    except FileNotFoundError:
        raise BopFormatError(f"{path}: mask not found") from None
    if m.ndim == 3:
        m = m[..., 0]
    if m.shape != tuple(shape):
        raise BopFormatError(f"{path}: mask is {m.shape[1]}x{m.shape[0]}, depth is {shape[1]}x{shape[0]}")
    return m > 0


def load_ply_vertices_faces(path: Path):
    """(vertices mm, faces) of a BOP model PLY (trimesh reads ASCII and binary PLY)."""
    import trimesh

    path = Path(path)
    if not path.is_file():
        raise BopFormatError(f"{path}: model not found")
    mesh = trimesh.load(path, process=False, force="mesh")
    if len(mesh.vertices) == 0:
        raise BopFormatError(f"{path}: model has no vertices")
    return np.asarray(mesh.vertices, dtype=np.float64), np.asarray(mesh.faces, dtype=np.int64)


def _suffix(sensor: str) -> str:
    return f"_{sensor}" if sensor else ""


def _depth_scale(cam: dict, where: str) -> float:
    """A scene_camera entry's depth_scale (BOP: millimetres per depth unit; 1 when absent). Zero,
    negative, NaN or infinite scales would empty or corrupt the view, so they raise."""
    value = cam.get("depth_scale", 1.0)
    is_number = isinstance(value, (int, float)) and not isinstance(value, bool)
    if not (is_number and math.isfinite(value) and value > 0):
        raise BopFormatError(f"{where}: depth_scale must be a positive finite number (mm per depth unit), "
                             f"got {value!r}")
    return float(value)


def _matrix(entry, key, n, where):
    if key not in entry:
        raise BopFormatError(f"{where}: missing '{key}'")
    a = np.asarray(entry[key], dtype=np.float64).reshape(-1)
    if a.size != n or not np.all(np.isfinite(a)):
        raise BopFormatError(f"{where}: '{key}' must hold {n} finite numbers, got {a.size}")
    return a


class BopDataset:
    """Multi-view samples of one split of a BOP dataset (see the module docstring).

    root: dataset folder (with models/ and the split folder).
    split: split folder name ('test', 'val', 'train_pbr', ...).
    sensors: sensor names to use (default: all found in each scene; '' = plain names).
    reference_sensor: the view whose frame poses are scored in (default: the BOP toolkit's eval
        sensor of a known dataset, e.g. 'photoneo' for IPD, else the first sensor sorted; see
        default_reference_sensor).
    grouping: None (targets file, else same im_id), 'im_id', 'targets', an int, or a callable.
    load_masks: read mask_visib into instance masks when present.
    """

    def __init__(self, root, split: str = "test", sensors: Optional[Sequence[str]] = None,
                 reference_sensor: Optional[str] = None, grouping: Union[None, str, int, Callable] = None,
                 load_masks: bool = True, scene_ids: Optional[Sequence[int]] = None):
        self.root = Path(root)
        self.split = split
        self.split_dir = self.root / split
        if not self.split_dir.is_dir():
            raise BopFormatError(f"{self.split_dir}: split folder not found")
        self.requested_sensors = list(sensors) if sensors is not None else None
        self.reference_sensor = reference_sensor
        self.load_masks = load_masks
        self._models_info = None
        self._scene_cache: dict = {}
        dirs = sorted(d for d in self.split_dir.iterdir() if d.is_dir() and d.name.isdigit())
        if scene_ids is not None:
            wanted = {int(s) for s in scene_ids}
            dirs = [d for d in dirs if int(d.name) in wanted]
        if not dirs:
            raise BopFormatError(f"{self.split_dir}: no scene folders (6-digit names) found")
        self.scene_dirs = {int(d.name): d for d in dirs}
        self.groups = self._make_groups(grouping)

    # --- discovery ---------------------------------------------------------------------------

    def scene_sensors(self, scene_id: int) -> list:
        d = self.scene_dirs[scene_id]
        found = []
        for p in d.glob("scene_camera*.json"):
            m = re.fullmatch(r"scene_camera(?:_(.+))?\.json", p.name)
            if m:
                found.append(m.group(1) or "")
        if not found:
            raise BopFormatError(f"{d}: no scene_camera*.json file")
        found = sorted(found)
        if self.requested_sensors is not None:
            missing = [s for s in self.requested_sensors if s not in found]
            if missing:
                raise BopFormatError(f"{d}: no scene_camera file for sensors {missing} (found {found})")
            return list(self.requested_sensors)
        return found

    def _scene(self, scene_id: int) -> dict:
        """Parsed JSON of one scene, per sensor (cached)."""
        if scene_id in self._scene_cache:
            return self._scene_cache[scene_id]
        d = self.scene_dirs[scene_id]
        out = {}
        for s in self.scene_sensors(scene_id):
            cam_path = d / f"scene_camera{_suffix(s)}.json"
            gt_path = d / f"scene_gt{_suffix(s)}.json"
            info_path = d / f"scene_gt_info{_suffix(s)}.json"
            cams = load_json(cam_path)
            gts = load_json(gt_path) if gt_path.is_file() else {}
            infos = load_json(info_path) if info_path.is_file() else {}
            for name, obj in ((cam_path, cams), (gt_path, gts), (info_path, infos)):
                if not isinstance(obj, dict):
                    raise BopFormatError(f"{name}: expected an object keyed by image id")
            out[s] = {"camera": cams, "gt": gts, "gt_info": infos, "cam_path": cam_path, "gt_path": gt_path,
                      "info_path": info_path}
        self._scene_cache[scene_id] = out
        return out

    def _make_groups(self, grouping) -> list:
        targets = self.root / TARGETS_MULTIVIEW
        if grouping == "targets" or (grouping is None and targets.is_file() and self.split.startswith("test")):
            return self._groups_from_targets(targets)
        groups = []
        for sid in self.scene_dirs:
            sensors = self.scene_sensors(sid)
            scene = self._scene(sid)
            ims = {s: sorted(int(k) for k in scene[s]["camera"]) for s in sensors}
            if callable(grouping):
                for g in grouping(sid, ims):
                    groups.append((sid, [(str(s), int(i)) for s, i in g]))
            elif isinstance(grouping, int) and not isinstance(grouping, bool):
                if grouping < 1:
                    raise ValueError(f"grouping: a group size must be >= 1, got {grouping}")
                for s in sensors:
                    for k in range(0, len(ims[s]), grouping):
                        groups.append((sid, [(s, i) for i in ims[s][k:k + grouping]]))
            elif grouping in (None, "im_id"):
                all_ids = sorted(set().union(*ims.values()))
                for i in all_ids:
                    groups.append((sid, [(s, i) for s in sensors if i in ims[s]]))
            else:
                raise ValueError(f"grouping must be None, 'im_id', 'targets', an int or a callable, got {grouping!r}")
        return groups

    def _groups_from_targets(self, path: Path) -> list:
        data = load_json(path)
        if not isinstance(data, list):
            raise BopFormatError(f"{path}: expected a list of targets")
        seen, groups = set(), []
        for n, t in enumerate(data):
            if not isinstance(t, dict) or "scene_id" not in t or not ("im_id" in t or "im_ids" in t):
                raise BopFormatError(f"{path}: target {n} needs 'scene_id' and 'im_id' (or 'im_ids')")
            sid = int(t["scene_id"])
            if sid not in self.scene_dirs:
                continue
            ids = t.get("im_ids", t.get("im_id"))
            sensors = self.scene_sensors(sid)
            if isinstance(ids, (int, float)):
                views = [(s, int(ids)) for s in sensors]
            elif isinstance(ids, list) and ids and isinstance(ids[0], (list, tuple)):
                views = [(str(s), int(i)) for s, i in ids]
            elif isinstance(ids, list):
                views = [(s, int(i)) for i in ids for s in sensors]
            else:
                raise BopFormatError(f"{path}: target {n} has an unreadable im_id {ids!r}")
            scene = self._scene(sid)
            views = [(s, i) for s, i in views if s in scene and str(i) in scene[s]["camera"]]
            key = (sid, tuple(views))
            if views and key not in seen:
                seen.add(key)
                groups.append((sid, views))
        if not groups:
            raise BopFormatError(f"{path}: no target refers to an image of the scenes in {self.split_dir}")
        return groups

    def default_reference(self, sensors: Sequence[str]) -> str:
        """The reference sensor of a group of `sensors` when none was named (the dataset is
        known by this root folder's name or by the sensor names)."""
        return default_reference_sensor(sensors, self.root.name)

    # --- models ------------------------------------------------------------------------------

    @property
    def models_info(self) -> dict:
        """{obj_id: models_info entry} as in the file (mm)."""
        if self._models_info is None:
            path = self.root / "models" / "models_info.json"
            raw = load_json(path)
            self._models_info = {int(k): v for k, v in raw.items()}
        return self._models_info

    def model(self, obj_id: int, eval_model: bool = False):
        """(vertices (V, 3) metres, faces (F, 3)); eval_model reads models_eval/ when present."""
        folder = "models_eval" if eval_model and (self.root / "models_eval").is_dir() else "models"
        v, f = load_ply_vertices_faces(self.root / folder / f"obj_{int(obj_id):06d}.ply")
        return vertices_from_bop(v), f

    def symmetries(self, obj_id: int, max_sym_disc_step: float = 0.01) -> list:
        """BOP-toolkit symmetry transformations of an object, translations in metres."""
        from .symmetry import symmetry_transformations

        if int(obj_id) not in self.models_info:
            raise BopFormatError(f"{self.root / 'models' / 'models_info.json'}: no entry for obj_id {obj_id}")
        return symmetries_from_bop(symmetry_transformations(self.models_info[int(obj_id)], max_sym_disc_step))

    # --- samples -----------------------------------------------------------------------------

    def __len__(self) -> int:
        return len(self.groups)

    def __iter__(self):
        for i in range(len(self)):
            yield self[i]

    def __getitem__(self, index: int) -> MultiViewSample:
        sid, views = self.groups[index]
        scene = self._scene(sid)
        d = self.scene_dirs[sid]
        sensors = [s for s, _ in views]
        ref_name = self.reference_sensor if self.reference_sensor is not None else self.default_reference(sensors)
        if ref_name not in sensors:
            raise BopFormatError(f"{d}: reference sensor {ref_name!r} not among the group's views {views}")
        ref = sensors.index(ref_name)
        depths, Ks, Ts, per_view_gt, per_view_info, scales = [], [], [], [], [], []
        for s, im in views:
            sc = scene[s]
            where = f"{sc['cam_path']} [{im}]"
            if str(im) not in sc["camera"]:
                raise BopFormatError(f"{sc['cam_path']}: no entry for image {im}")
            cam = sc["camera"][str(im)]
            K = _matrix(cam, "cam_K", 9, where).reshape(3, 3)
            if "cam_R_w2c" not in cam or "cam_t_w2c" not in cam:
                if len(views) > 1:
                    raise BopFormatError(f"{where}: missing cam_R_w2c / cam_t_w2c, needed to put {len(views)} views in one world frame")
                T = np.eye(4)  # one view: its camera frame is the world
            else:
                T = pose_from_bop(_matrix(cam, "cam_R_w2c", 9, where), _matrix(cam, "cam_t_w2c", 3, where))
            scale = _depth_scale(cam, f"{sc['cam_path']} image {im}")
            depth = load_depth_png(d / f"depth{_suffix(s)}" / f"{im:06d}.png", scale, self._camera_size(s))
            depths.append(depth)
            scales.append(scale)
            Ks.append(K)
            Ts.append(T)
            gts = sc["gt"].get(str(im), [])
            infos = sc["gt_info"].get(str(im), [None] * len(gts))
            if len(infos) != len(gts):
                raise BopFormatError(f"{sc['info_path']} [{im}]: {len(infos)} entries for {len(gts)} GT objects in {sc['gt_path']}")
            per_view_gt.append(gts)
            per_view_info.append(infos)

        # ground truth from the reference view, moved into the world
        ref_s, ref_im = views[ref]
        poses, obj_ids = [], []
        for n, g in enumerate(per_view_gt[ref]):
            where = f"{scene[ref_s]['gt_path']} [{ref_im}][{n}]"
            T_m2c = pose_from_bop(_matrix(g, "cam_R_m2c", 9, where), _matrix(g, "cam_t_m2c", 3, where))
            poses.append(np.linalg.inv(Ts[ref]) @ T_m2c)
            if "obj_id" not in g:
                raise BopFormatError(f"{where}: missing 'obj_id'")
            obj_ids.append(int(g["obj_id"]))
        N, C = len(poses), len(views)
        poses = np.array(poses).reshape(N, 4, 4)
        visib = np.full((N, C), np.nan)
        masks = [np.full(dep.shape, -1, dtype=np.int32) for dep in depths] if self.load_masks else None
        any_mask = False
        for c, (s, im) in enumerate(views):
            match = self._match(poses, obj_ids, per_view_gt[c], Ts[c], scene[s]["gt_path"], im)
            for i, j in enumerate(match):
                if j < 0:
                    visib[i, c] = 0.0
                    continue
                info = per_view_info[c][j]
                if info is not None and "visib_fract" in info:
                    visib[i, c] = float(info["visib_fract"])
                if masks is not None:
                    mpath = d / f"mask_visib{_suffix(s)}" / f"{im:06d}_{j:06d}.png"
                    if mpath.is_file():
                        m = load_mask_png(mpath, depths[c].shape)
                        if np.any(masks[c][m] >= 0):
                            raise BopFormatError(f"{mpath}: overlaps the visible mask of another object")
                        masks[c][m] = i
                        any_mask = True
        return MultiViewSample(
            scene_id=sid, group_id=index, depths=depths, Ks=np.array(Ks), T_w2c=np.array(Ts), sensors=sensors,
            image_ids=[im for _, im in views], poses_m2w=poses, obj_ids=np.array(obj_ids, dtype=np.int64),
            visib_fract=visib, reference_view=ref, instance_masks=masks if any_mask else None,
            meta={"depth_scale": scales, "source": str(self.root)})

    def _camera_size(self, sensor: str):
        """(W, H) from camera[_S].json at the root, when the dataset has one."""
        path = self.root / f"camera{_suffix(sensor)}.json"
        if not path.is_file():
            return None
        cam = load_json(path)
        if "width" in cam and "height" in cam:
            return int(cam["width"]), int(cam["height"])
        return None

    @staticmethod
    def _match(poses_m2w, obj_ids, gts, T_w2c, gt_path, im, tolerance=0.005) -> list:
        """Index into `gts` of each reference GT (same obj_id, world position within `tolerance`
        metres; the same index first, as BOP lists them in the same order), -1 when absent."""
        used, out = set(), []
        centres = []
        for n, g in enumerate(gts):
            where = f"{gt_path} [{im}][{n}]"
            T = np.linalg.inv(T_w2c) @ pose_from_bop(_matrix(g, "cam_R_m2c", 9, where), _matrix(g, "cam_t_m2c", 3, where))
            centres.append(T[:3, 3])
        for i, (P, oid) in enumerate(zip(poses_m2w, obj_ids)):
            cand = [j for j, g in enumerate(gts) if int(g.get("obj_id", -1)) == oid and j not in used]
            best, best_d = -1, tolerance
            for j in ([i] if i in cand else []) + cand:
                dist = float(np.linalg.norm(centres[j] - P[:3, 3]))
                if dist <= best_d:
                    best, best_d = j, dist
                    if j == i:
                        break
            if best >= 0:
                used.add(best)
            out.append(best)
        return out
