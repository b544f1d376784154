"""The accuracy suite: a checkpoint scored on the fixed held-out bins of three clutter levels.

For each level of `suite_levels` (sparse, typical, full) in the checkpoint's rig and parts:
1. its bins are generated and written as a BOP dataset (DIR/datasets/<level>/, split test), as
   `sdt6d synth` writes one;
2. each multi-view group is read back, fused and predicted as `sdt6d predict` does
   (train.predict.Predictor.detect, with the time of each stage: fusion, forward, decoding,
   ICP) and the estimates go to DIR/results/<level>.csv (BOP CSV);
3. the CSV is scored against the dataset by metrics.bop_eval.evaluate_results_csv, the function
   `sdt6d eval` calls, so every AP of the report is the one `sdt6d eval --dataset
   DIR/datasets/<level> --results DIR/results/<level>.csv` prints; the same call returns BOP's
   per-GT matches, from which recall at MSSD < 0.2 x diameter against visible fraction is drawn
   (metrics.visibility_recall).
The report (a dict; `suite_report` writes it as JSON with the recall curve as a PNG beside it)
holds per level AP (BOP24), AP25 (AP_MSSD), AP25mm, the per-object table (AP, AP_MSSD, AP_MSPD,
AP_MSSD_mm, GT count, recall by visible fraction, why unfound GT were not found:
metrics.failure_modes), the recall curve, the recall of the parts lying on the floor and of those
resting on others, seconds per scene by stage (median and mean) and the peak memory, with the
device named by the caller.

Peak memory: on CUDA the largest allocation torch held during the level
(max_memory_allocated, reset per level) and Warp's memory pool high-water mark (since the
process started); on the CPU the process's peak resident set during the level (VmHWM, reset
per level through /proc/self/clear_refs where Linux allows it, else since the process started).
"""
from __future__ import annotations

import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from .suite_levels import DEFAULT_BINS, LEVELS, SUITE_VERSION, check_held_out, level_generator

ON_FLOOR = 0.002  # metres: a GT whose lowest point is this close to the floor lies on it


class SuiteError(Exception):
    """A checkpoint or an argument the suite cannot score (named in the message)."""


class _Ticking:
    """A SceneGenerator whose generate() also ticks a progress bar; otherwise the generator."""

    def __init__(self, generator, bar):
        self._generator, self._bar = generator, bar

    def __getattr__(self, name):
        return getattr(self._generator, name)

    def generate(self, *args, **kwargs):
        scene = self._generator.generate(*args, **kwargs)
        self._bar.update(1)
        return scene


def write_level_dataset(data_config, level, root: Path, bins: int, library, device="cpu", progress: bool = False,
                        seed: int | None = None) -> None:
    """The level's `bins` bins in BOP layout under `root` (split test); `seed` instead of the
    level's own draws other bins of the level (the demo's). A dataset written there before (it
    has synth_info.json) is replaced, any other existing folder refused."""
    import shutil

    from tqdm import tqdm

    from .data.synth import write_bop_dataset

    root = Path(root)
    if root.exists():
        if not (root / "synth_info.json").is_file():
            raise SuiteError(f"{root} exists and is not a generated dataset; choose another output folder")
        shutil.rmtree(root)
    gen_device = str(device) if str(device).startswith("cuda") else "cpu"
    generator = level_generator(data_config, level, library, gen_device)
    seed = level.seed if seed is None else int(seed)
    with tqdm(total=bins, desc=f"{level.name}: generate", unit="bin", disable=not progress, leave=False) as bar:
        write_bop_dataset(_Ticking(generator, bar), root, bins, seed, split="test", contact_sheet=False)


# ---------------------------------------------------------------------------------------------
# memory
# ---------------------------------------------------------------------------------------------
def _reset_peak_memory(device) -> bool:
    """Start a new peak; False where only the peak since the process started can be read."""
    import torch

    if device.type == "cuda":
        torch.cuda.reset_peak_memory_stats(device)
        return True
    try:
        with open("/proc/self/clear_refs", "w") as f:
            f.write("5")  # resets VmHWM to the current resident set
        return True
    except OSError:
        return False


def _peak_memory(device, reset_worked: bool) -> dict:
    import torch

    if device.type == "cuda":
        import warp as wp

        return {"bytes": int(torch.cuda.max_memory_allocated(device)),
                "what": "torch max_memory_allocated during the level",
                "warp_mempool_high_bytes": int(wp.get_mempool_used_mem_high(str(device)))}
    try:
        with open("/proc/self/status") as f:
            kib = next(int(line.split()[1]) for line in f if line.startswith("VmHWM:"))
        since = "during the level" if reset_worked else "since the process started"
        return {"bytes": kib * 1024, "what": f"process peak resident set (VmHWM) {since}"}
    except (OSError, StopIteration):
        import resource

        return {"bytes": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024,
                "what": "process peak resident set (ru_maxrss) since the process started"}


# ---------------------------------------------------------------------------------------------
# one level
# ---------------------------------------------------------------------------------------------
def predict_level(predictor, scenes, results_csv: Path, progress: bool = False, desc: str = "predict") -> tuple:
    """Detect on every group of `scenes` (a BopScenes), write the BOP CSV; returns
    ({stage: [seconds per scene]} for fusion, forward, decoding, icp and total, [parts per bin],
    {(scene_id, GT index): height of the GT's lowest model point above the bin floor})."""
    from tqdm import tqdm

    from .metrics.results_io import write_bop_results
    from .metrics.sample_eval import detections_to_estimates
    from .train.predict import STAGES

    estimates, parts, heights = [], [], {}
    objects = predictor.objects
    points, batch = objects.surface_points.cpu().numpy().astype(np.float64), objects.surface_batch.cpu().numpy()
    vertices = {int(o): points[batch == c] for c, o in enumerate(objects.obj_ids)}  # dense surface samples
    seconds = {name: [] for name in STAGES + ("total",)}
    for i in tqdm(range(len(scenes)), desc=desc, unit="bin", disable=not progress, leave=False):
        scene = scenes[i]
        stages: dict = {}
        per_scene, total, _ = predictor.detect([scene], stage_seconds=stages)
        estimates += detections_to_estimates([scene.sample], per_scene, [total])
        for name in STAGES:
            seconds[name].append(stages[name])
        seconds["total"].append(total)
        parts.append(scene.sample.num_objects)
        for g, (obj, pose) in enumerate(zip(scene.sample.obj_ids, scene.sample.poses_m2w)):
            heights[int(scene.sample.scene_id), g] = float((vertices[int(obj)] @ pose[2, :3] + pose[2, 3]).min())
    write_bop_results(results_csv, estimates, unit="m")
    return seconds, parts, heights


def level_failures(root: Path, results_csv: Path, matches, obj_ids) -> dict:
    """metrics.failure_modes of a level: why each unfound GT was not found."""
    from .metrics.bop_eval import eval_models, image_gts, open_for_scoring
    from .metrics.failure_modes import failure_modes
    from .metrics.results_io import read_bop_results

    dataset = open_for_scoring(root, "test")
    return failure_modes(read_bop_results(results_csv, unit="m"), image_gts(dataset), eval_models(dataset, obj_ids),
                         matches)


def recall_by_support(matches, heights: dict, on_floor: float = ON_FLOOR) -> dict:
    """Recall at MSSD < 0.2 x diameter of the counted GT (visib_fract >= 0.1) lying on the bin
    floor (lowest point within `on_floor` metres of it) and of those resting on other parts."""
    from .metrics.bop_ap import VISIB_GT_MIN
    from .metrics.visibility_recall import DEFAULT_THRESHOLD, threshold_index

    k = threshold_index("mssd", DEFAULT_THRESHOLD)
    out = {}
    for where in ("floor", "parts"):
        hits = [bool(m.found["mssd"][k]) for m in matches if m.visib_fract >= VISIB_GT_MIN
                and (heights[m.scene_id, m.gt_index] < on_floor) == (where == "floor")]
        out[where] = {"num_gt": len(hits), "found": int(sum(hits)), "recall": float(np.mean(hits)) if hits else None}
    return out


def level_report(scores: dict, seconds: dict, memory: dict, names: dict, level, bins: int, parts_per_bin,
                 failures: dict, heights: dict) -> dict:
    """The report of one level from evaluate_results_csv's scores (with gt_matches)."""
    from .metrics.visibility_recall import recall_by_visibility

    per_object = {}
    matches = scores["gt_matches"]
    for obj_id, row in sorted(scores["per_object"].items(), key=lambda kv: int(kv[0])):
        pair = (row["AP_MSSD"], row["AP_MSPD"])
        per_object[str(obj_id)] = {
            "name": names.get(int(obj_id), str(obj_id)), "AP": float(np.mean(pair)) if row["num_gt"] else None,
            "AP_MSSD": row["AP_MSSD"], "AP_MSPD": row["AP_MSPD"], "AP_MSSD_mm": row["AP_MSSD_mm"],
            "num_gt": row["num_gt"],
            "recall_by_visibility": recall_by_visibility([m for m in matches if m.obj_id == int(obj_id)]),
            "recall_by_support": recall_by_support([m for m in matches if m.obj_id == int(obj_id)], heights),
            "failures": failures.get(int(obj_id))}
    parts = np.asarray(parts_per_bin)
    return {
        "level": level.to_dict(), "bins": bins,
        "parts_per_bin": {"min": int(parts.min()), "max": int(parts.max()), "mean": float(parts.mean())},
        **{k: scores[k] for k in ("AP", "AP25", "AP25mm", "AP_MSSD", "AP_MSPD", "AP_MSSD_mm")},
        "per_object": per_object,
        "recall_by_visibility": recall_by_visibility(matches),
        "recall_by_support": recall_by_support(matches, heights),
        "seconds_per_scene": {name: {"median": float(np.median(v)), "mean": float(np.mean(v))}
                              for name, v in seconds.items()},
        "peak_memory": memory,
        "num_gt": sum(int(r["num_gt"]) for r in scores["per_object"].values()),
        "num_estimates": int(scores["num_estimates"]),
        "dataset": scores["dataset"], "results": scores["results"],
    }


# ---------------------------------------------------------------------------------------------
# the suite
# ---------------------------------------------------------------------------------------------
def run_suite(checkpoint: str | Path, out_dir: str | Path, levels=None, bins: int = DEFAULT_BINS, device: str = "cpu",
              device_name: str | None = None, progress: bool = True) -> dict:
    """Score `checkpoint` on `bins` bins of each level (default all three); datasets and result
    CSVs go under `out_dir`. Returns the report (see the module docstring)."""
    import torch
    from tqdm import tqdm

    from .metrics.bop_eval import evaluate_results_csv
    from .model.config import ConfigError
    from .train.checkpoint import CheckpointError, load_model
    from .train.data import BopScenes
    from .train.loop import build_objects
    from .train.predict import Predictor

    levels = list(LEVELS.values()) if levels is None else list(levels)
    if bins < 1:
        raise SuiteError(f"bins must be at least 1, got {bins}")
    checkpoint, out = Path(checkpoint), Path(out_dir)
    if not checkpoint.is_file():
        raise SuiteError(f"checkpoint {checkpoint}: no such file")
    if not (device == "cpu" or str(device).startswith("cuda")):
        raise SuiteError(f"device must be cpu or cuda[:N], got {device!r}")
    if str(device).startswith("cuda") and not torch.cuda.is_available():
        raise SuiteError(f"device {device}: this torch build sees no CUDA device (torch {torch.__version__})")
    dev = torch.device(device)
    try:
        model, config, step = load_model(checkpoint, dev)
    except (CheckpointError, ConfigError, ValueError) as exc:
        raise SuiteError(f"checkpoint {checkpoint}: {exc}") from None
    d = config.data
    if d.source != "synthetic":
        raise SuiteError(f"checkpoint {checkpoint} was trained on {d.source!r} data; the suite generates the bins "
                         f"of a synthetic config's rig and parts")
    try:
        check_held_out(d, levels)
    except ValueError as exc:
        raise SuiteError(f"checkpoint {checkpoint}: {exc}") from None
    config.data = d = replace(d, cache_dir=None)
    objects, library = build_objects(config)
    names = {p.obj_id: p.name for p in library.parts}
    predictor = Predictor(model, objects.to(dev), config, dev)
    report = {
        "suite": {"version": SUITE_VERSION, "bins_per_level": bins, "levels": [lv.to_dict() for lv in levels]},
        "checkpoint": {"path": str(checkpoint), "global_step": int(step), "representation": config.model.representation,
                       "voxel_size": config.model.voxel_size, "parameters": sum(p.numel() for p in model.parameters()),
                       "parts": names, "cameras": d.cameras, "image_size": list(d.image_size),
                       "train_seed": d.train_seed, "val_seed": d.val_seed, "train_num_objects": list(d.num_objects)},
        "device": device_name or str(dev), "torch_threads": torch.get_num_threads() if dev.type == "cpu" else None,
        "levels": {},
    }
    began, warm = time.perf_counter(), False
    for level in levels:
        root = out / "datasets" / level.name
        write_level_dataset(d, level, root, bins, library, dev, progress)
        scenes = BopScenes(replace(d, root=str(root), sensors=None), "test", objects)
        if not warm:  # the first call compiles or loads Warp's kernels: not a scene's time
            predictor.detect([scenes[0]])
            warm = True
        reset = _reset_peak_memory(dev)
        csv = out / "results" / f"{level.name}.csv"
        csv.parent.mkdir(parents=True, exist_ok=True)
        seconds, parts_per_bin, heights = predict_level(predictor, scenes, csv, progress,
                                                        desc=f"{level.name}: fuse + predict")
        memory = _peak_memory(dev, reset)
        with tqdm(total=1, desc=f"{level.name}: score (BOP24)", disable=not progress, leave=False) as bar:
            scores = evaluate_results_csv(root, csv, split="test", exclude_obj_ids=d.exclude_obj_ids, gt_matches=True)
            bar.update(1)
        failures = level_failures(root, csv, scores["gt_matches"], names)
        report["levels"][level.name] = level_report(scores, seconds, memory, names, level, bins, parts_per_bin, failures,
                                                    heights)
    report["seconds"] = time.perf_counter() - began
    return report
