"""`sdt6d demo`: the whole job on held-out synthetic bins, from nothing to printed AP and a picture.

  run_demo(DemoOptions(out=DIR, device="cpu", scenes=N, checkpoint=FILE))   (the command's
  arguments and their checks: sdt6d_warp/commands/demo.py)

1. Model: --checkpoint FILE, else the small checkpoint shipped in sdt6d_warp/pretrained/
   (PRETRAINED: a weights-only file of train.checkpoint.export_model). Where none ships, the demo
   trains a stand-in in-process (train.loop.Trainer on --fallback-config for --train-seconds)
   and says so; the stand-in is kept as DIR/fallback_model.pt, which --checkpoint takes next time.
2. Data: N bins of the accuracy suite's typical level (suite_levels: 15-25 parts, every kind
   of the checkpoint's parts in each bin) in the checkpoint's rig (cameras, image size), drawn
   from a held-out seed (never the config's training or validation seed, nor the suite's),
   written in BOP layout to DIR/dataset (suite.write_level_dataset).
3. Fuse + predict: each multi-view group read back from disk (train.data.BopScenes), fused as the
   checkpoint's config says, the network, DBSCAN + aggregation, one batched ICP
   (train.predict.Predictor.detect).
4. Score: the BOP24 metrics of DIR/results.csv against DIR/dataset (metrics.bop_eval, as
   `sdt6d eval` scores it): AP, AP25, AP25mm and the per-object tables (the paper's IPD layout,
   and one row per part named: AP, AP_MSSD, AP_MSPD).
5. Pictures: DIR/overlay.png (sdt6d_warp.overlay: estimates and GT over the reference view of
   one scene, correct / wrong under MSSD < 0.2 x diameter, each labelled with its part's name)
   and DIR/fused.ply (that scene's
   surface: the views' depth points averaged per voxel, which ICP refines against, in grey; and
   the model points of the estimates drawn in overlay.png, one colour per instance).

Every file is written atomically (a temporary name, then a rename). Times printed at the end; a
first run also compiles Warp's kernels (cached for later runs under $WARP_CACHE_PATH).
"""
from __future__ import annotations

import time
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from .shipped import PRETRAINED

DEFAULT_SEED = 4242  # the held-out scenes; the shipped configs train on seed 0 and validate on 1000
DEMO_LEVEL = "typical"  # the accuracy suite's level the demo's bins are drawn from
FALLBACK_STEPS = 300  # the stand-in's schedule: 1 RoI warm-up epoch + 2 joint epochs of 100 steps


class DemoError(Exception):
    """A mistake in the arguments or the inputs, reported in one line (exit status 2)."""


@dataclass
class DemoOptions:
    """What the demo runs, as the `sdt6d demo` options name it (the command checks them)."""

    out: Path = Path("demo_out")
    device: str = "cpu"
    scenes: int = 4
    checkpoint: Path | None = None  # None: the shipped PRETRAINED, else a stand-in trained here
    seed: int = DEFAULT_SEED
    show: int = 0  # which scene overlay.png and fused.ply show
    min_score: float = 0.3  # estimates drawn in the pictures score at least this (all are scored)
    image_size: tuple | None = None  # camera (W, H) instead of the checkpoint config's
    fallback_config: str = "cpu-small.yaml"
    stand_in: bool = False  # train a stand-in even where a checkpoint ships
    train_seconds: float = 180.0
    cpu_threads: int = 1
    no_progress: bool = False


# ---------------------------------------------------------------------------------------------
# the model
# ---------------------------------------------------------------------------------------------
def load_model(path: Path, device):
    """(SDT6D in eval mode on `device`, ExperimentConfig, global step) of a checkpoint: a
    weights-only export (export_model, float16 weights) or a full training checkpoint."""
    from .train.checkpoint import CheckpointError
    from .train.checkpoint import load_model as load

    try:
        return load(path, device)
    except CheckpointError as exc:
        raise DemoError(str(exc)) from None


def train_stand_in(config_name: str, seconds: float, device, out: Path, progress: bool):
    """Train `config_name` for at most `seconds` (FALLBACK_STEPS steps, no validation); export it
    to out/fallback_model.pt. Returns (model, config, steps done, path)."""
    import tempfile

    from .train.checkpoint import export_model
    from .train.config import load_config
    from .train.loop import Trainer

    per_epoch = FALLBACK_STEPS // 3
    config = load_config(config_name, ["train.epochs=3", "train.roi_warmup_epochs=1", "data.val_scenes=0",
                                       f"train.steps_per_epoch={per_epoch}", f"train.warmup_steps={per_epoch // 2}"])
    with tempfile.TemporaryDirectory(prefix="sdt6d-demo-train-") as tmp:
        trainer = Trainer(config, tmp, device, progress=progress, tensorboard=False)
        began = time.perf_counter()
        trainer.fit(time_limit=seconds)
        took = time.perf_counter() - began
    path = out / "fallback_model.pt"
    extra = {"note": f"demo stand-in: {config_name} trained {trainer.global_step} steps in {took:.0f} s on {device}"}
    export_model(trainer.state(), path, extra=extra)
    return trainer.model.eval(), config, trainer.global_step, path


def _model(args, device, out: Path, progress: bool):
    """(model, config, a line naming where it came from)."""
    shipped = PRETRAINED if PRETRAINED.is_file() and not args.stand_in else None
    path = args.checkpoint if args.checkpoint is not None else shipped
    if path is not None:
        if not path.is_file():
            raise DemoError(f"--checkpoint {path}: no such file")
        model, config, step = load_model(path, device)
        return model, config, f"checkpoint {path.name} (step {step})"
    why = ("--stand-in was given" if args.stand_in
           else f"no pretrained checkpoint ships with this install ({PRETRAINED} is missing)")
    print(f"NOTE: {why},\n"
          f"      so the demo trains a stand-in now: {args.fallback_config} for at most {args.train_seconds:g} s on "
          f"{device}.\n      Its figures are those of minutes of training, below what a trained model reaches.",
          flush=True)
    began = time.perf_counter()
    model, config, steps, saved = train_stand_in(args.fallback_config, args.train_seconds, device, out, progress)
    print(f"stand-in trained: {steps} steps in {time.perf_counter() - began:.0f} s; saved as {saved} "
          f"(--checkpoint {saved} reuses it)", flush=True)
    return model, config, f"STAND-IN trained {steps} steps here ({args.fallback_config}; no pretrained checkpoint)"


# ---------------------------------------------------------------------------------------------
# data
# ---------------------------------------------------------------------------------------------
def write_dataset(config, root: Path, seed: int, count: int, device, library, progress: bool) -> None:
    """`count` bins of the suite's typical level in the config's rig and parts, drawn from `seed`,
    in BOP layout (split test) under `root`; a dataset an earlier demo wrote there is replaced."""
    from .suite import SuiteError, write_level_dataset
    from .suite_levels import LEVELS

    try:
        write_level_dataset(config.data, LEVELS[DEMO_LEVEL], root, count, library, device, progress, seed=seed)
    except SuiteError as exc:
        raise DemoError(f"{exc} (--out)") from None


# ---------------------------------------------------------------------------------------------
# pictures
# ---------------------------------------------------------------------------------------------
def _palette(n: int) -> np.ndarray:
    """n distinct saturated colours (uint8), by the golden angle around the hue circle."""
    import colorsys

    hues = (0.12 + 0.61803 * np.arange(n)) % 1.0  # from orange, so the first is not the overlay's red
    return np.array([[int(255 * c) for c in colorsys.hsv_to_rgb(h, 0.75, 1.0)] for h in hues], np.uint8).reshape(-1, 3)


def write_fused_ply(path: Path, scene_points: np.ndarray, drawn: list, obj_ids, correct) -> None:
    """The scene's surface points (grey, lighter higher up) and each drawn estimate's model points
    in its own colour; properties instance (-1: scene), obj_id (0: scene), correct (1 / 0)."""
    from .fuse import write_point_file

    scene_points = np.asarray(scene_points, np.float32).reshape(-1, 3)
    z = scene_points[:, 2]
    lo, hi = (np.percentile(z, 1), np.percentile(z, 99)) if len(z) else (0.0, 1.0)
    grey = (90 + 130 * np.clip((z - lo) / max(hi - lo, 1e-6), 0, 1)).astype(np.uint8)
    parts, colours, inst, obj, ok = [scene_points], [np.repeat(grey[:, None], 3, 1)], [np.full(len(z), -1)], \
        [np.zeros(len(z))], [np.zeros(len(z))]
    for k, (d, c, o, good) in enumerate(zip(drawn, _palette(len(drawn)), obj_ids, correct)):
        p = d.points @ d.pose[:3, :3].T + d.pose[:3, 3]
        parts.append(p)
        colours.append(np.repeat(c[None], len(p), 0))
        inst.append(np.full(len(p), k))
        obj.append(np.full(len(p), int(o)))
        ok.append(np.full(len(p), int(good)))
    rgb = np.concatenate(colours).astype(np.uint8)
    write_point_file(path, np.concatenate(parts), {
        "red": rgb[:, 0], "green": rgb[:, 1], "blue": rgb[:, 2], "instance": np.concatenate(inst).astype(np.int32),
        "obj_id": np.concatenate(obj).astype(np.int32), "correct": np.concatenate(ok).astype(np.uint8)},
        meta={"sdt6d demo": "scene surface (instance -1) and estimated poses' model points, world frame, metres"})


def draw_scene(out: Path, sample, detections: dict, models: dict, points_by_obj: dict, fused_points, min_score: float,
               header: list, ap_line: str, names: dict | None = None) -> tuple[int, int, int, int]:
    """overlay.png and fused.ply of one scene, each pose labelled with its part's name (`names`
    {obj_id: name}; the id where it has none); returns (correct, drawn estimates, found, counted GT)."""
    names = names or {}
    from .metrics.bop_ap import VISIB_GT_MIN
    from .overlay import DEFAULT_THRESHOLD, GREEN, GREY, RED, Drawn, match_estimates, overlay_image, save_png

    keep = np.flatnonzero(np.asarray(detections["scores"]) >= min_score)
    obj_ids = np.asarray(detections["obj_ids"])[keep]
    scores = np.asarray(detections["scores"])[keep]
    poses = np.asarray(detections["poses"], np.float64).reshape(-1, 4, 4)[keep]
    match = match_estimates(obj_ids, scores, poses, sample.obj_ids, sample.poses_m2w, models, DEFAULT_THRESHOLD)
    ref = sample.reference_view
    visib = np.nan_to_num(sample.visib_fract[:, ref], nan=1.0)
    counted = visib >= VISIB_GT_MIN
    name = lambda o: names.get(int(o), str(int(o)))  # noqa: E731
    est = [Drawn(points_by_obj[int(o)], p, GREEN if c else RED, f"{name(o)} {s:.2f}")
           for o, s, p, c in zip(obj_ids, scores, poses, match.correct)]
    gt = [Drawn(points_by_obj[int(o)], p, (GREEN if f else RED) if n else GREY, name(o))
          for o, p, f, n in zip(sample.obj_ids, sample.poses_m2w, match.found, counted)]
    n_ok, n_found = int(match.correct.sum()), int((match.found & counted).sum())
    title = header + [f"this scene: {n_ok} of {len(est)} estimates correct, {n_found} of {int(counted.sum())} "
                      f"counted GT found   |   {ap_line}"]
    panels = [f"estimates with score >= {min_score:g} ({len(est)} of {len(detections['scores'])})",
              f"ground truth ({len(gt)} objects)"]
    legend = [f"Estimates: green correct, MSSD < {DEFAULT_THRESHOLD:g} x diameter over the part's symmetries "
              f"(BOP's MSSD thresholds run 0.05 .. 0.5); red wrong. Label: the part, the estimate's score.",
              f"GT: green found by a correct estimate, red missed, grey less than {VISIB_GT_MIN:.0%} visible (BOP does "
              f"not count it).  Fill: model points in front of the measured surface; outline: the whole model."]
    image = overlay_image(sample.depths[ref], sample.Ks[ref], sample.T_w2c[ref], est, gt, title, panels, legend)
    save_png(image, out / "overlay.png")
    write_fused_ply(out / "fused.ply", fused_points, est, obj_ids, match.correct)
    return n_ok, len(est), n_found, int(counted.sum())


def _drawing_points(dataset, obj_ids, count: int = 4000) -> dict:
    """{obj_id: (count, 3)} dense surface samples of the dataset's models (metres, seeded)."""
    from .data.pile import surface_samples

    rng = np.random.default_rng(0)
    return {int(o): surface_samples(*dataset.model(int(o)), count, rng) for o in sorted(set(obj_ids))}


# ---------------------------------------------------------------------------------------------
# the command
# ---------------------------------------------------------------------------------------------
def run_demo(options: DemoOptions) -> int:
    """The whole job of the module docstring; returns the exit status (0). DemoError names what
    only the job can judge: a checkpoint trained on other data, a seed it trained on, a dataset
    folder the demo did not write."""
    return _run(options)


def _run(args: DemoOptions) -> int:
    import torch
    from tqdm import tqdm

    from .metrics.bop_eval import eval_models, evaluate_results_csv
    from .metrics.report import bop_table, object_table
    from .metrics.results_io import write_bop_results, write_scores_json
    from .metrics.sample_eval import detections_to_estimates
    from .model.config import ConfigError
    from .train.data import BopScenes
    from .train.loop import build_objects
    from .suite_levels import LEVELS
    from .train.predict import Predictor

    device = args.device
    if device == "cpu":
        torch.set_num_threads(args.cpu_threads)
    progress = not args.no_progress
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    times = {}
    began = time.perf_counter()
    print(f"sdt6d demo: device {device}, {args.scenes} held-out scenes (seed {args.seed}), output in {out}/",
          flush=True)

    t0 = time.perf_counter()
    try:
        model, config, source = _model(args, device, out, progress)
    except (ConfigError, FileNotFoundError, ValueError) as exc:
        raise DemoError(str(exc)) from None
    times["model"] = time.perf_counter() - t0
    d = config.data
    if d.source != "synthetic":
        raise DemoError(f"the checkpoint was trained on {d.source!r} data; the demo needs one trained on synthetic "
                        f"scenes")
    if args.seed in (d.train_seed, d.val_seed):
        raise DemoError(f"--seed {args.seed} is the config's training or validation seed; choose a held-out one")
    # the checkpoint's rig, unless --image-size says otherwise; no cache of fused inputs
    config.data = d = replace(d, image_size=tuple(args.image_size or d.image_size), cache_dir=None)
    objects, library = build_objects(config)
    m = config.model
    print(f"model: {source}; {m.representation} input at {m.voxel_size * 1e3:g} mm, "
          f"{sum(p.numel() for p in model.parameters()) / 1e6:.2f} M parameters; parts: "
          + ", ".join(f"{p.obj_id} {p.name}" for p in library.parts), flush=True)

    t0 = time.perf_counter()
    root = out / "dataset"
    write_dataset(config, root, args.seed, args.scenes, device, library, progress)
    times["data"] = time.perf_counter() - t0
    lo, hi = LEVELS[DEMO_LEVEL].num_objects
    print(f"data: {args.scenes} bins of the suite's {DEMO_LEVEL} level ({lo}..{hi} parts, every kind), {d.cameras} "
          f"cameras of {d.image_size[0]}x{d.image_size[1]}, written to {root}/ (BOP layout)", flush=True)

    t0 = time.perf_counter()
    scenes = BopScenes(replace(d, root=str(root), sensors=None), "test", objects)
    predictor = Predictor(model, objects.to(device), config, device)
    estimates, seconds, shown = [], [], None
    for i in tqdm(range(len(scenes)), desc="fuse + predict", unit="scene", disable=not progress, leave=False):
        scene = scenes[i]
        per_scene, sec, (batch, _out) = predictor.detect([scene])
        estimates += detections_to_estimates([scene.sample], per_scene, [sec])
        seconds.append(sec)
        if i == args.show:
            shown = (scene.sample, per_scene[0], batch.fused[0].icp_points.cpu().numpy())
    write_bop_results(out / "results.csv", estimates, unit="m")
    times["predict"] = time.perf_counter() - t0
    print(f"predict: {len(estimates)} estimates, {np.median(seconds):.2f} s a scene (fusion, network, DBSCAN, ICP; "
          f"median of {len(seconds)})", flush=True)

    t0 = time.perf_counter()
    with tqdm(total=1, desc="score (BOP24)", disable=not progress, leave=False) as bar:
        scores = evaluate_results_csv(root, out / "results.csv", split="test")
        bar.update(1)
    times["score"] = time.perf_counter() - t0
    ap_line = f"{args.scenes} scenes: AP {scores['AP']:.3f}  AP25 {scores['AP25']:.3f}  AP25mm {scores['AP25mm']:.3f}"

    t0 = time.perf_counter()
    sample, detections, fused_points = shown
    header = [f"SDT-6D on held-out synthetic bin {sample.scene_id} (seed {args.seed}), reference camera "
              f"{sample.sensors[sample.reference_view]}, {sample.num_views} views fused ({m.representation}, "
              f"{m.voxel_size * 1e3:g} mm)", f"model: {source}"]
    models = eval_models(scenes.dataset, sample.obj_ids)
    points = _drawing_points(scenes.dataset, list(sample.obj_ids) + list(np.asarray(detections["obj_ids"])))
    names = {p.obj_id: p.name for p in library.parts}
    n_ok, n_drawn, n_found, n_counted = draw_scene(out, sample, detections, models, points, fused_points,
                                                   args.min_score, header, ap_line, names)
    times["pictures"] = time.perf_counter() - t0
    times["total"] = time.perf_counter() - began
    scores["demo"] = {"model": source, "device": device, "seed": args.seed, "scenes": args.scenes,
                      "shown_scene": args.show, "seconds": times, "seconds_per_scene": float(np.median(seconds))}
    write_scores_json(out / "scores.json", scores)

    print()
    print(bop_table(scores))
    print()
    print(object_table(scores["per_object"], names))
    print(f"scene {sample.scene_id} in the pictures: {n_ok} of {n_drawn} estimates with score >= {args.min_score:g} "
          f"correct (MSSD < 0.2 x diameter), {n_found} of {n_counted} counted GT found")
    print("times: " + ", ".join(f"{k} {v:.1f} s" for k, v in times.items()))
    print(f"wrote {out}/results.csv, scores.json, overlay.png, fused.ply"
          + (", fallback_model.pt" if (out / "fallback_model.pt").is_file() and "STAND-IN" in source else "")
          + f" and the dataset in {root}/")
    return 0
