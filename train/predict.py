"""Predictor: a trained network -> detections -> BOP results CSV and scores.

`Predictor.detect(scenes)` fuses a batch of scenes, runs the network in eval mode, decodes the
votes (DBSCAN, per-cluster aggregation) and refines every instance with one batched ICP call
(model.decode). `predict_dataset` walks a BOP split's multi-view groups and writes the results
CSV in the reference view's frame with the time per group (BOP's `time` column: fusion, network,
decoding and ICP of that group). Nothing is lost when a group cannot be read or predicted: the
estimates of the groups before it go to `<out stem>.partial.csv` (PARTIAL_SUFFIX) and
PredictionStopped names the group. `evaluate_scenes` scores in-memory scenes (validation during
training) with the BOP24 metrics and adds the RoI recall of the ground-truth object voxels.
"""
from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import torch

from sdt6d_warp.metrics.bop_ap import evaluate_bop24
from sdt6d_warp.metrics.results_io import write_bop_results
from sdt6d_warp.metrics.sample_eval import detections_to_estimates, eval_models_of_parts, image_gt_of_sample
from sdt6d_warp.model.decode import aggregate_votes, refine
from sdt6d_warp.model.objects import ObjectSet
from sdt6d_warp.model.sdt6d import SDT6D

from .config import ExperimentConfig, autocast_settings
from .data import Batcher, TrainScene

STAGES = ("fusion", "forward", "decoding", "icp")  # what Predictor.detect times when asked


PARTIAL_SUFFIX = ".partial.csv"


def partial_path(out_csv: str | Path) -> Path:
    """Where predict_dataset keeps the estimates of an interrupted run: results.csv -> results.partial.csv."""
    out_csv = Path(out_csv)
    return out_csv.with_name(out_csv.stem + PARTIAL_SUFFIX)


class PredictionStopped(RuntimeError):
    """predict_dataset stopped at one group (the cause is chained); `partial` holds the estimates
    of the `done` groups before it (None when no group was done)."""

    def __init__(self, message: str, partial: Path | None, done: int):
        super().__init__(message)
        self.partial, self.done = partial, done


def group_name(dataset, index: int) -> str:
    """'group 3 (scene 2: cam0/0, cam1/0)' for a reader's group, else 'group 3'."""
    groups = getattr(getattr(dataset, "dataset", None), "groups", None)
    if not groups:
        return f"group {index}"
    scene_id, views = groups[index]
    images = ", ".join(f"{sensor or 'depth'}/{im}" for sensor, im in views)
    return f"group {index} (scene {scene_id}: {images})"


def map_objects(detections: dict, obj_id_map: dict) -> dict:
    """Detections with obj_ids renamed by `obj_id_map` {model id: output id}; those of ids the map
    lacks are left out (objects the output's dataset does not have)."""
    ids = np.asarray(detections["obj_ids"]).reshape(-1)
    keep = np.array([int(o) in obj_id_map for o in ids], bool)
    return {"obj_ids": np.array([obj_id_map[int(o)] for o in ids[keep]], np.int64),
            "scores": np.asarray(detections["scores"])[keep], "poses": np.asarray(detections["poses"])[keep]}


class Predictor:
    def __init__(self, model: SDT6D, objects: ObjectSet, config: ExperimentConfig, device, batcher: Batcher | None = None):
        self.model, self.objects, self.config = model, objects, config
        self.device = torch.device(device)
        self.batcher = batcher or Batcher(config.model, config.data, self.device, config.train.seed)
        self.use_autocast, self.autocast_dtype = autocast_settings(self.device, config.train.precision)

    def _sync(self) -> None:
        if self.device.type == "cuda":
            torch.cuda.synchronize(self.device)

    @torch.no_grad()
    def detect(self, scenes: list[TrainScene], stage_seconds: dict | None = None):
        """(per-scene detection dicts {obj_ids, scores, poses (model->world)}, seconds, batch).

        stage_seconds: a dict that, when given, receives the seconds of each stage of the batch:
        fusion (fusion and voxelisation), forward (the network), decoding (votes, DBSCAN,
        aggregation) and icp; the device is synchronised between stages only then."""
        start = time.perf_counter()
        was_training = self.model.training
        self.model.eval()
        marks = [start]

        def mark():
            if stage_seconds is not None:
                self._sync()
                marks.append(time.perf_counter())

        batch = self.batcher(scenes, train=False)
        mark()
        with torch.autocast(self.device.type, dtype=self.autocast_dtype, enabled=self.use_autocast):
            out = self.model(batch.x)
        mark()
        det = aggregate_votes(batch.x, out, self.objects, self.config.decode)
        mark()
        det = refine(det, [f.icp_points for f in batch.fused], self.objects, self.config.decode)
        mark()
        if stage_seconds is not None:
            for name, t0, t1 in zip(STAGES, marks, marks[1:]):
                stage_seconds[name] = t1 - t0
        per_scene = []
        for b in range(len(scenes)):
            d = det.of_scene(b)
            per_scene.append({"obj_ids": d.obj_ids.cpu().numpy(), "scores": d.scores.cpu().numpy(),
                              "poses": d.poses.cpu().numpy()})
        self._sync()
        self.model.train(was_training)
        return per_scene, time.perf_counter() - start, (batch, out)

    def collect(self, dataset, indices=None, progress: bool = True) -> dict:
        """Detections on the scenes `indices` of `dataset` (default all), with what scoring needs:
        {samples, detections, times, roi_recalls, roi_drops} (picklable, so ranks can gather it)."""
        from tqdm import tqdm

        indices = range(len(dataset)) if indices is None else indices
        out = {"samples": [], "detections": [], "times": [], "roi_recalls": [], "roi_drops": []}
        for i in tqdm(indices, desc="validate", unit="scene", disable=not progress, leave=False):
            scene = dataset[i]
            per_scene, seconds, (batch, net_out) = self.detect([scene])
            instance = self._assign_instances(batch)
            fg = instance >= 0
            kept = net_out.roi.keep[net_out.roi.fine_to_coarse]
            # a scene without objects (or without background) has no recall (drop): left out of the mean
            if fg.any():
                out["roi_recalls"].append(float((kept & fg).sum()) / int(fg.sum()))
            if not fg.all():
                out["roi_drops"].append(float((~kept & ~fg).sum()) / int((~fg).sum()))
            out["samples"].append(scene.sample)
            out["detections"].append(per_scene[0])
            out["times"].append(seconds)
        return out

    def score(self, parts: list[dict], model_source) -> dict:
        """BOP24 AP (AP, AP25, AP25mm, per object; the ADD(-S) family for MV-YCB) of collected
        detections (one or several `collect` results), with the mean RoI recall and drop."""
        from sdt6d_warp.metrics import bop_eval

        merged = {k: [v for p in parts for v in p[k]] for k in parts[0]}
        samples, dets, times = merged["samples"], merged["detections"], merged["times"]
        mean = lambda xs: float(np.mean(xs)) if xs else float("nan")  # noqa: E731
        extra = {"roi_recall": mean(merged["roi_recalls"]), "roi_drop": mean(merged["roi_drops"]),
                 "seconds_per_scene": mean(times)}
        if self.config.data.source == "mvycb":  # the ADD(-S) family (paper Table 3), not BOP AP
            from .mvycb import add_family_of_detections

            scores = add_family_of_detections(samples, dets, model_source)
            result = {**scores["ALL"], "per_class": scores["per_class"], **extra}
            result["AP"] = result["ADD-S_AUC"] / 100.0  # the figure best_metric and the curve follow
            return result
        estimates = detections_to_estimates(samples, dets, times)
        gt = dict(image_gt_of_sample(s) for s in samples)
        if hasattr(model_source, "parts"):
            models = eval_models_of_parts(model_source.parts)
        else:
            models = bop_eval.eval_models(model_source, self.objects.obj_ids)
        scores = evaluate_bop24(estimates, gt, models, exclude_obj_ids=self.config.data.exclude_obj_ids)
        scores.update(extra)
        return scores

    def evaluate_scenes(self, dataset, model_source, progress: bool = True) -> dict:
        """collect + score over every scene of `dataset` in this process."""
        return self.score([self.collect(dataset, progress=progress)], model_source)

    def _assign_instances(self, batch):
        from sdt6d_warp.model.targets import assign_voxels

        return assign_voxels(batch.x, batch.gt, self.objects,
                             self.config.targets.object_distance_for(self.config.model.voxel_size))

    def predict_dataset(self, dataset, out_csv: str | Path, progress: bool = True, obj_id_map: dict | None = None) -> int:
        """Write the BOP results CSV of every group of a BopScenes dataset; returns the count.

        obj_id_map {model obj_id: dataset obj_id}: the ids written (estimates of model objects it
        lacks are left out); None writes the model's ids. When a group fails (an unreadable file,
        or any error), the estimates so far are written to partial_path(out_csv) and
        PredictionStopped names the group; an interrupt keeps them the same way."""
        from tqdm import tqdm

        estimates, done = [], 0
        try:
            for i in tqdm(range(len(dataset)), desc="predict", unit="group", disable=not progress):
                scene = dataset[i]
                per_scene, seconds, _ = self.detect([scene])
                if obj_id_map is not None:
                    per_scene = [map_objects(d, obj_id_map) for d in per_scene]
                estimates += detections_to_estimates([scene.sample], per_scene, [seconds])
                done += 1
        except Exception as exc:
            kept = self._keep_partial(out_csv, estimates, done)
            saved = (f"the {len(estimates)} estimates of the {done} groups before it are in {kept}" if kept
                     else "no group was done")
            raise PredictionStopped(f"stopped at {group_name(dataset, done)} of {len(dataset)}: {exc}; {saved}",
                                    kept, done) from exc
        except KeyboardInterrupt:
            self._keep_partial(out_csv, estimates, done)
            raise
        write_bop_results(out_csv, estimates, unit="m")
        return len(estimates)

    @staticmethod
    def _keep_partial(out_csv, estimates: list, done: int) -> Path | None:
        if not done:
            return None
        path = partial_path(out_csv)
        write_bop_results(path, estimates, unit="m")
        return path
