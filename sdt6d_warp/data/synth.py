"""Synthetic multi-view bin-picking scenes: in memory for training, or a BOP dataset on disk.

`SceneGenerator.generate(seed)` runs the whole pipeline on one device:
  pile.PileBuilder drops parts into the bin -> kernels/synth_scene.assemble_vertices places them
  into one scene mesh -> render.raycast_views casts every pixel of every camera in one launch ->
  sensor.SensorModel turns clean depth into measured depth -> kernels/synth_scene.count_visibility
  measures BOP's per-view visibility (px_count_all / _valid / _visib, bounding boxes)
and returns a `SynthScene` whose `.sample` is the same `MultiViewSample` the BOP loader yields
(instance masks index the GT list; visib_fract = visible pixels / unoccluded silhouette pixels).

`write_bop_dataset` writes scenes in the BOP layout with per-sensor file names, as IPD does
(depth_<sensor>/, mask_visib_<sensor>/, scene_camera_<sensor>.json, scene_gt_<sensor>.json,
scene_gt_info_<sensor>.json; models/ in mm with models_info.json), every file through a
temporary name and a rename. `bop.BopDataset` reads it back to identical samples.

Determinism: scene k of a run with seed s draws all its randomness from
numpy.random.default_rng([s, k]) and Warp's per-pixel generators seeded from it.
"""
from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Optional, Sequence

import numpy as np
import warp as wp

from .._arrays import init_warp, normalize_device
from .._io import atomic_write_bytes
from ..kernels import synth_scene as _k
from .parts import PartLibrary
from .pile import BinSpec, Pile, PileBuilder
from .render import MeshScene, camera_arrays, look_at, raycast_views
from .sample import MultiViewSample, depth_to_bop, pose_to_bop
from .sensor import SensorModel

MAX_RAY = 10.0
CLASS_MIXES = ("uniform", "every_kind")


@dataclass(frozen=True)
class CameraRig:
    """Cameras around and above the bin, metres and degrees.

    Camera 0 looks down from nearly overhead (the reference sensor, like IPD's photoneo); the
    others stand on a ring at random elevations, azimuths evenly spread with jitter, all aimed at
    a jittered point near the bin centre. `image_sizes` gives (W, H) per camera, or one size for
    all; the focal length follows from the horizontal field of view.
    """

    num_cameras: int = 5
    image_sizes: tuple = ((640, 512),)
    fov_deg: float = 42.0
    distance: tuple = (0.6, 0.8)
    ring_elevation_deg: tuple = (45.0, 70.0)
    reference_elevation_deg: tuple = (78.0, 90.0)
    aim_jitter: float = 0.03

    def __post_init__(self):
        if not 1 <= self.num_cameras <= 64:
            raise ValueError(f"CameraRig.num_cameras must be in [1, 64], got {self.num_cameras}")
        if len(self.image_sizes) not in (1, self.num_cameras):
            raise ValueError(f"CameraRig.image_sizes needs 1 or {self.num_cameras} (W, H) pairs, got {len(self.image_sizes)}")

    def sizes(self) -> list:
        s = list(self.image_sizes) * (self.num_cameras if len(self.image_sizes) == 1 else 1)
        return [(int(w), int(h)) for w, h in s]

    def sample(self, rng: np.random.Generator, target=(0.0, 0.0, 0.03)):
        """(Ks (C, 3, 3), Ts_w2c (C, 4, 4), sizes [(W, H)])."""
        C = self.num_cameras
        sizes = self.sizes()
        Ks = np.zeros((C, 3, 3))
        for c, (w, h) in enumerate(sizes):
            f = 0.5 * w / math.tan(math.radians(self.fov_deg) / 2)
            Ks[c] = [[f, 0, (w - 1) / 2], [0, f, (h - 1) / 2], [0, 0, 1]]
        Ts = np.zeros((C, 4, 4))
        az0 = rng.uniform(0, 2 * np.pi)
        for c in range(C):
            if c == 0:
                elev = math.radians(rng.uniform(*self.reference_elevation_deg))
                az = rng.uniform(0, 2 * np.pi)
            else:
                elev = math.radians(rng.uniform(*self.ring_elevation_deg))
                az = az0 + 2 * np.pi * (c - 1) / max(C - 1, 1) + rng.uniform(-0.25, 0.25)
            dist = rng.uniform(*self.distance)
            aim = np.asarray(target, dtype=np.float64) + rng.uniform(-self.aim_jitter, self.aim_jitter, 3) * [1, 1, 0.3]
            eye = aim + dist * np.array([math.cos(elev) * math.cos(az), math.cos(elev) * math.sin(az), math.sin(elev)])
            Ts[c] = look_at(eye, aim)
        return Ks, Ts, sizes


def draw_classes(class_mix: str, kinds: int, n: int, rng: np.random.Generator):
    """Library indices of a pile's n parts under `class_mix` (see SceneGenerator), or None for
    "uniform": the pile builder then draws them (so uniform piles keep their stream)."""
    if class_mix == "uniform":
        return None
    first = rng.permutation(kinds)[:min(n, kinds)]
    return rng.permutation(np.concatenate([first, rng.integers(0, kinds, size=n - len(first))]))


@dataclass
class SynthScene:
    """One generated scene: the sample, its pile, and BOP scene_gt_info fields per (GT, view)."""

    sample: MultiViewSample
    pile: Pile
    gt_info: dict  # px_count_all/_valid/_visib (N, C) int, bbox_obj/bbox_visib (N, C, 4) [x, y, w, h]
    clean_depths: Optional[list] = None


class SceneGenerator:
    """Seeded generator of multi-view bin scenes on one device (see the module docstring).

    num_objects: parts per pile, an int or an inclusive (min, max) range.
    class_mix: "uniform" (each part's kind drawn uniformly) or "every_kind" (each kind of the
        library once, as far as the pile holds parts, the rest uniform; a mixed bin shows them all).
    sensor_names: names of the C cameras (default cam0..cam{C-1}); camera 0 is the reference.
    """

    def __init__(self, library: PartLibrary | None = None, bin_spec: BinSpec = BinSpec(), rig: CameraRig = CameraRig(),
                 sensor: SensorModel = SensorModel(), num_objects=(20, 35), device: str = "cpu",
                 sensor_names: Sequence[str] | None = None, samples_per_part: int = 2048, keep_clean_depth: bool = False,
                 class_mix: str = "uniform"):
        init_warp()
        self.device = normalize_device(device)
        self.library = library if library is not None else PartLibrary()
        self.bin_spec, self.rig, self.sensor = bin_spec, rig, sensor
        lo, hi = (num_objects, num_objects) if np.isscalar(num_objects) else tuple(num_objects)
        if not 1 <= int(lo) <= int(hi):
            raise ValueError(f"num_objects must be >= 1 (or a (min, max) range), got {num_objects}")
        self.num_objects = (int(lo), int(hi))
        if class_mix not in CLASS_MIXES:
            raise ValueError(f"class_mix must be one of {list(CLASS_MIXES)}, got {class_mix!r}")
        self.class_mix = class_mix
        names = list(sensor_names) if sensor_names is not None else [f"cam{c}" for c in range(rig.num_cameras)]
        if len(names) != rig.num_cameras or len(set(names)) != len(names):
            raise ValueError(f"sensor_names must be {rig.num_cameras} distinct names, got {names}")
        self.sensor_names = names
        self.keep_clean_depth = keep_clean_depth
        self.piles = PileBuilder(self.library, bin_spec, self.device, samples_per_part=samples_per_part)
        dev = self.device
        # class meshes concatenated once: scene vertices are gathered from here
        self._class_vertex_offset = np.cumsum([0] + [len(p.vertices) for p in self.library])
        self._class_vertices = wp.array(np.concatenate([p.vertices for p in self.library]).astype(np.float32),
                                        dtype=wp.vec3, device=dev)
        self._class_faces = [p.faces.astype(np.int32) for p in self.library]
        self._bin_points = wp.array(self.piles.bin_vertices.astype(np.float32), dtype=wp.vec3, device=dev)
        self._bin_faces = self.piles.bin_faces.astype(np.int32)

    def _scene_mesh(self, pile: Pile) -> MeshScene:
        dev = self.device
        cls = pile.class_index
        counts = np.array([len(self.library.parts[k].vertices) for k in cls])
        offsets = np.concatenate([[0], np.cumsum(counts)])
        nv = int(offsets[-1])
        source = np.concatenate([self._class_vertex_offset[k] + np.arange(n) for k, n in zip(cls, counts)]).astype(np.int32)
        vertex_instance = np.repeat(np.arange(len(cls)), counts).astype(np.int32)
        faces = np.concatenate([self._class_faces[k] + offsets[i] for i, k in enumerate(cls)] + [self._bin_faces + nv])
        face_instance = np.concatenate([np.full(len(self._class_faces[k]), i) for i, k in enumerate(cls)]
                                       + [np.full(len(self._bin_faces), -1)]).astype(np.int32)
        points = wp.empty(nv + len(self.piles.bin_vertices), dtype=wp.vec3, device=dev)
        R = wp.array(pile.poses_m2w[:, :3, :3].astype(np.float32), dtype=wp.mat33, device=dev)
        t = wp.array(pile.poses_m2w[:, :3, 3].astype(np.float32), dtype=wp.vec3, device=dev)
        wp.launch(_k.assemble_vertices, dim=nv, device=dev,
                  inputs=[self._class_vertices, wp.array(source, dtype=wp.int32, device=dev),
                          wp.array(vertex_instance, dtype=wp.int32, device=dev), R, t], outputs=[points])
        wp.copy(points, self._bin_points, dest_offset=nv)
        return MeshScene.from_warp(points, wp.array(faces.reshape(-1), dtype=wp.int32, device=dev),
                                   wp.array(face_instance, dtype=wp.int32, device=dev)), R, t

    def generate(self, seed: int, scene_index: int = 0, num_objects: int | None = None) -> SynthScene:
        """Scene `scene_index` of the stream seeded by `seed` (same arguments, same scene)."""
        rng = np.random.default_rng([int(seed), int(scene_index)])
        n = int(num_objects) if num_objects is not None else int(rng.integers(self.num_objects[0], self.num_objects[1] + 1))
        pile = self.piles.build(n, rng, draw_classes(self.class_mix, len(self.library), n, rng))
        scene, R, t = self._scene_mesh(pile)
        Ks, Ts, sizes = self.rig.sample(rng)
        views = raycast_views(scene, Ks, Ts, sizes, max_distance=MAX_RAY)
        measured = self.sensor.apply(scene, views, Ks, Ts, seed=int(rng.integers(0, 2**31 - 1)))
        info = self._visibility(views, measured, Ks, Ts, sizes, pile, R, t)
        depths = views.split(measured.numpy())
        masks = views.split(views.instance.numpy())
        C = len(sizes)
        visib = np.where(info["px_count_all"] > 0, info["px_count_visib"] / np.maximum(info["px_count_all"], 1), 0.0)
        sample = MultiViewSample(
            scene_id=int(scene_index), group_id=0, depths=depths, Ks=Ks, T_w2c=Ts, sensors=list(self.sensor_names),
            image_ids=[0] * C, poses_m2w=pile.poses_m2w, obj_ids=pile.obj_ids, visib_fract=visib, reference_view=0,
            instance_masks=[m.astype(np.int32) for m in masks],
            meta={"depth_scale": self.sensor.depth_scale, "source": "synth", "seed": int(seed)})
        clean = views.split(views.depth.numpy()) if self.keep_clean_depth else None
        return SynthScene(sample, pile, info, clean)

    def _visibility(self, views, measured, Ks, Ts, sizes, pile, R, t) -> dict:
        dev = self.device
        N, C = len(pile.class_index), len(sizes)
        cams = camera_arrays(Ks, Ts, sizes, dev)
        meshes = wp.array(np.array([self.piles.class_mesh(k).id for k in pile.class_index], dtype=np.uint64),
                          dtype=wp.uint64, device=dev)
        radii = wp.array(np.array([self.piles._radii[k] for k in pile.class_index], dtype=np.float32), dtype=wp.float32, device=dev)
        px = [wp.zeros((N, C), dtype=wp.int32, device=dev) for _ in range(3)]
        empty_box = np.tile(np.array([2**30, 2**30, -1, -1], dtype=np.int32), (N * C, 1))
        boxes = [wp.array(empty_box, dtype=wp.int32, device=dev) for _ in range(2)]
        wp.launch(_k.count_visibility, dim=views.depth.shape[0], device=dev,
                  inputs=[views.instance, measured, cams["offsets"], cams["widths"], cams["K_inv"], cams["R_c2w"],
                          cams["origins"], meshes, R, t, radii, MAX_RAY],
                  outputs=px + boxes)
        out = {"px_count_all": px[0].numpy().astype(np.int64), "px_count_valid": px[1].numpy().astype(np.int64),
               "px_count_visib": px[2].numpy().astype(np.int64)}
        for name, b in zip(("bbox_obj", "bbox_visib"), boxes):
            b = b.numpy().reshape(N, C, 4).astype(np.int64)
            xywh = np.stack([b[..., 0], b[..., 1], b[..., 2] - b[..., 0] + 1, b[..., 3] - b[..., 1] + 1], -1)
            out[name] = np.where((b[..., 2] >= 0)[..., None], xywh, -1)  # BOP writes [-1]*4 for empty
        return out


# --- BOP writer -------------------------------------------------------------------------------

def write_json(path: Path, obj):
    atomic_write_bytes(path, json.dumps(obj, indent=1).encode(), make_parents=True)


def write_png(path: Path, image: np.ndarray):
    """uint8 or uint16 single-channel PNG (pillow), written through a temporary file."""
    import io

    from PIL import Image

    image = np.ascontiguousarray(image)
    if image.dtype in (np.uint16, np.uint8):
        pil = Image.fromarray(image)  # uint16 -> mode I;16, a 16-bit greyscale PNG
    else:
        raise ValueError(f"write_png supports uint8 and uint16 images, got {image.dtype} for {path}")
    buf = io.BytesIO()
    pil.save(buf, format="PNG")
    atomic_write_bytes(path, buf.getvalue(), make_parents=True)


def write_ply_mm(path: Path, vertices_m: np.ndarray, faces: np.ndarray):
    """Binary little-endian PLY of a mesh, vertices converted to millimetres (BOP models)."""
    from .sample import m_to_mm

    v = m_to_mm(vertices_m).astype("<f4")
    f = np.asarray(faces, dtype="<i4")
    header = (f"ply\nformat binary_little_endian 1.0\nelement vertex {len(v)}\nproperty float x\nproperty float y\n"
              f"property float z\nelement face {len(f)}\nproperty list uchar int vertex_indices\nend_header\n").encode()
    rows = np.empty(len(f), dtype=[("n", "u1"), ("idx", "<i4", (3,))])
    rows["n"], rows["idx"] = 3, f
    atomic_write_bytes(path, header + v.tobytes() + rows.tobytes(), make_parents=True)


def write_models(root: Path, library: PartLibrary):
    for p in library:
        write_ply_mm(Path(root) / "models" / f"obj_{p.obj_id:06d}.ply", p.vertices, p.faces)
    write_json(Path(root) / "models" / "models_info.json", library.models_info())


def write_scene(root: Path, split: str, scene: SynthScene, names: Sequence[str]):
    """One scene (one image group, im_id 0) in BOP layout with per-sensor names."""
    s = scene.sample
    scene_dir = Path(root) / split / f"{s.scene_id:06d}"
    depth_scale = float(s.meta["depth_scale"])
    for c, name in enumerate(names):
        im = int(s.image_ids[c])
        R, t = pose_to_bop(s.T_w2c[c])
        write_json(scene_dir / f"scene_camera_{name}.json",
                   {str(im): {"cam_K": s.Ks[c].reshape(-1).tolist(), "cam_R_w2c": R, "cam_t_w2c": t, "depth_scale": depth_scale}})
        gts, infos = [], []
        for i in range(s.num_objects):
            Rm, tm = pose_to_bop(s.T_w2c[c] @ s.poses_m2w[i])
            gts.append({"obj_id": int(s.obj_ids[i]), "cam_R_m2c": Rm, "cam_t_m2c": tm})
            infos.append({
                "bbox_obj": scene.gt_info["bbox_obj"][i, c].tolist(), "bbox_visib": scene.gt_info["bbox_visib"][i, c].tolist(),
                "px_count_all": int(scene.gt_info["px_count_all"][i, c]),
                "px_count_valid": int(scene.gt_info["px_count_valid"][i, c]),
                "px_count_visib": int(scene.gt_info["px_count_visib"][i, c]),
                "visib_fract": float(s.visib_fract[i, c])})
        write_json(scene_dir / f"scene_gt_{name}.json", {str(im): gts})
        write_json(scene_dir / f"scene_gt_info_{name}.json", {str(im): infos})
        write_png(scene_dir / f"depth_{name}" / f"{im:06d}.png", depth_to_bop(s.depths[c], depth_scale))
        mask = s.instance_masks[c]
        for i in range(s.num_objects):
            write_png(scene_dir / f"mask_visib_{name}" / f"{im:06d}_{i:06d}.png", np.where(mask == i, 255, 0).astype(np.uint8))


def synth_info(generator: SceneGenerator, seed: int, num_scenes: int, split: str, complete: bool) -> dict:
    """synth_info.json: the generator's settings and seed; `complete` False while scenes are
    still being written (a run stopped midway leaves it so, and the folder is known as ours)."""
    return {
        "generator": "sdt6d_warp.data.synth", "complete": bool(complete), "seed": int(seed),
        "num_scenes": int(num_scenes), "split": split, "sensors": generator.sensor_names,
        "reference_sensor": generator.sensor_names[0], "num_objects": list(generator.num_objects),
        "image_sizes": [list(s) for s in generator.rig.sizes()],
        "bin": {"inner_size": list(generator.bin_spec.inner_size), "height": generator.bin_spec.height},
        "sensor_model": generator.sensor.__dict__, "parts": {str(p.obj_id): p.name for p in generator.library}}


def write_bop_dataset(generator: SceneGenerator, out_dir, num_scenes: int, seed: int, split: str = "train",
                      contact_sheet: bool = True, on_scene: Callable[[int], None] | None = None) -> list:
    """Generate `num_scenes` scenes and write them as a BOP dataset under `out_dir`.

    Returns the generated SynthScene objects' samples (for checking); writes synth_info.json (the
    generator's settings and seed; first with complete: false, rewritten with true at the end),
    models/, the split, camera_<sensor>.json (intrinsics of the first scene) and, by default,
    contact_sheet.png of the measured depth images. on_scene(k) is called after scene k is written.
    """
    root = Path(out_dir)
    if num_scenes < 1:
        raise ValueError(f"num_scenes must be >= 1, got {num_scenes}")
    write_json(root / "synth_info.json", synth_info(generator, seed, num_scenes, split, complete=False))
    write_models(root, generator.library)
    samples = []
    for k in range(num_scenes):
        scene = generator.generate(seed, scene_index=k)
        write_scene(root, split, scene, generator.sensor_names)
        samples.append(scene.sample)
        if on_scene is not None:
            on_scene(k)
        if k == 0:
            for c, name in enumerate(generator.sensor_names):
                K = scene.sample.Ks[c]
                w, h = scene.sample.image_sizes[c]
                write_json(root / f"camera_{name}.json", {"cx": K[0, 2], "cy": K[1, 2], "fx": K[0, 0], "fy": K[1, 1],
                                                         "width": w, "height": h, "depth_scale": generator.sensor.depth_scale})
    if contact_sheet:
        write_png_rgb(root / "contact_sheet.png", depth_contact_sheet(samples[: min(len(samples), 4)]))
    write_json(root / "synth_info.json", synth_info(generator, seed, num_scenes, split, complete=True))
    return samples


# --- contact sheet ----------------------------------------------------------------------------

def _colormap(x: np.ndarray) -> np.ndarray:
    """A perceptual blue-green-yellow ramp (viridis-like control points) for x in [0, 1]."""
    stops = np.array([[68, 1, 84], [59, 82, 139], [33, 145, 140], [94, 201, 98], [253, 231, 37]], dtype=np.float64)
    pos = np.clip(x, 0, 1) * (len(stops) - 1)
    i = np.minimum(pos.astype(int), len(stops) - 2)
    f = (pos - i)[..., None]
    return (stops[i] * (1 - f) + stops[i + 1] * f).astype(np.uint8)


def colorize_depth(depth: np.ndarray, lo: float | None = None, hi: float | None = None) -> np.ndarray:
    """RGB uint8 of a depth image: colour by depth (near = bright), shaded by the surface normal
    estimated from depth differences (light from the upper left), invalid = black."""
    valid = depth > 0
    if not valid.any():
        return np.zeros(depth.shape + (3,), dtype=np.uint8)
    d = depth[valid]
    lo = np.percentile(d, 1) if lo is None else lo
    hi = np.percentile(d, 99) if hi is None else hi
    rgb = _colormap(1.0 - (depth - lo) / max(hi - lo, 1e-6)).astype(np.float64)
    z = np.where(valid, depth, np.median(d))
    # relative slopes: a 1 % depth change per pixel is a 45 degree surface at unit focal scale
    gu = np.gradient(z, axis=1) / z * 60.0
    gv = np.gradient(z, axis=0) / z * 60.0
    n = np.stack([-gu, -gv, np.ones_like(z)], -1)
    n /= np.linalg.norm(n, axis=-1, keepdims=True)
    light = np.array([-0.5, -0.6, 0.62])
    light /= np.linalg.norm(light)
    shade = np.clip(0.3 + 0.7 * (n @ light) / light[2], 0.0, 1.3)
    rgb = np.clip(rgb * shade[..., None], 0, 255).astype(np.uint8)
    rgb[~valid] = 0
    return rgb


def depth_contact_sheet(samples: Sequence[MultiViewSample], tile_width: int = 320) -> np.ndarray:
    """One row per sample, one tile per view, each depth image colourised on its own range."""
    from PIL import Image

    rows = []
    for s in samples:
        tiles = []
        for d in s.depths:
            h = int(round(d.shape[0] * tile_width / d.shape[1]))
            img = Image.fromarray(colorize_depth(d)).resize((tile_width, h), Image.NEAREST)
            tiles.append(np.pad(np.asarray(img), ((2, 2), (2, 2), (0, 0)), constant_values=255))
        height = max(t.shape[0] for t in tiles)
        rows.append(np.concatenate([np.pad(t, ((0, height - t.shape[0]), (0, 0), (0, 0)), constant_values=255)
                                    for t in tiles], axis=1))
    width = max(r.shape[1] for r in rows)
    return np.concatenate([np.pad(r, ((0, 0), (0, width - r.shape[1]), (0, 0)), constant_values=255) for r in rows])


def write_png_rgb(path: Path, rgb: np.ndarray):
    import io

    from PIL import Image

    buf = io.BytesIO()
    Image.fromarray(np.ascontiguousarray(rgb, dtype=np.uint8)).save(buf, format="PNG")
    atomic_write_bytes(path, buf.getvalue(), make_parents=True)
