"""`sdt6d predict`: run a checkpoint over a BOP dataset's split and write the BOP results CSV.

  sdt6d predict --checkpoint CKPT --dataset DIR [--split test] [--out results.csv] [--overwrite]
                [--object-map CKPT_ID=DATASET_ID,...] [--device cpu|cuda:N] [--models-dir YCB_MODELS]

Before any group is predicted: the checkpoint is one of this project's whose weights fit its
config (missing or extra weights are named), the split exists, --out can be written (an existing
file needs --overwrite), and the checkpoint's objects are matched to the dataset's
(train.object_match). Objects the checkpoint does not know are named (their ground truth scores
0); a checkpoint that knows none of the dataset's objects, or knows other models under the same
ids (trained on other objects), is refused naming both sets, unless --object-map says which
checkpoint object is which dataset object. Estimates are written under the dataset's ids.

A group that cannot be read (a truncated depth PNG, a bad depth_scale) stops the run naming the
file and the group; the estimates of the groups before it are kept in <out stem>.partial.csv.
An MV-YCB SymMovCam folder is read as sequences of the checkpoint's frames (--models-dir: the
YCB-Video models, default the config's).
"""
from __future__ import annotations

import argparse
from pathlib import Path

from . import checks
from .errors import UsageError, as_usage_errors


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--checkpoint", required=True, type=Path, help="a training checkpoint or an exported model")
    p.add_argument("--dataset", required=True, type=Path, help="BOP dataset folder (or an MV-YCB SymMovCam folder)")
    p.add_argument("--split", default="test", help="split folder (default test)")
    p.add_argument("--out", type=Path, default=Path("results.csv"), help="BOP results CSV to write (default results.csv)")
    p.add_argument("--overwrite", action="store_true", help="replace --out (and an earlier run's partial file)")
    p.add_argument("--object-map", default=None, metavar="CKPT_ID=DATASET_ID,...",
                   help="which checkpoint object is which dataset object, where their ids or models differ")
    p.add_argument("--models-dir", default=None, help="MV-YCB only: YCB-Video models (default: the config's)")
    p.add_argument("--device", default="cpu", help="cpu or cuda[:N]")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")


def _ids(ids) -> str:
    ids = list(ids)
    return "[" + ", ".join(map(str, ids[:12])) + (f", ... {len(ids)} in all" if len(ids) > 12 else "") + "]"


def match_checkpoint_objects(config, dataset, object_map, checkpoint: Path):
    """The ObjectMatch of the checkpoint's objects and the dataset's (refusals as UsageErrors)."""
    from sdt6d_warp.data.bop import BopFormatError
    from sdt6d_warp.train.object_match import checkpoint_models_info, match_objects

    with as_usage_errors(BopFormatError):
        dataset_info = dataset.models_info
        model_info, source = checkpoint_models_info(config)
    if model_info is None:  # a BOP checkpoint of every object of a training set not here
        if len(dataset_info) != config.model.num_classes:
            raise UsageError(f"--checkpoint {checkpoint} knows {source}; --dataset {dataset.root} has "
                             f"{len(dataset_info)} objects, not the checkpoint's {config.model.num_classes}")
        model_info, source = {o: None for o in sorted(dataset_info)}, f"{source}; taken as the dataset's"
    with as_usage_errors(ValueError, prefix="--object-map: "):
        match = match_objects(model_info, dataset_info, object_map)
    both = (f"the checkpoint knows {_ids(match.model_ids)} ({source}), --dataset {dataset.root} has "
            f"{_ids(match.dataset_ids)}")
    if match.differing:
        raise UsageError(f"--checkpoint {checkpoint} was trained on other objects: {both}, and objects "
                         f"{_ids(match.differing)} have other models under the same ids; --object-map "
                         f"CKPT_ID=DATASET_ID,... says which are the same")
    if not match.mapping:
        raise UsageError(f"--checkpoint {checkpoint} knows none of the dataset's objects: {both}; --object-map "
                         f"CKPT_ID=DATASET_ID,... says which are the same")
    if match.unknown_to_model:
        print(f"NOTE: the checkpoint does not know the dataset's objects {_ids(match.unknown_to_model)}: their "
              f"ground truth will score 0", flush=True)
    if match.unused_model_ids:
        print(f"NOTE: the dataset has no objects {_ids(match.unused_model_ids)} of the checkpoint; their estimates "
              f"are not written", flush=True)
    if not match.models_compared:
        print(f"NOTE: the checkpoint's models are not on this machine ({source}); objects were matched by id only",
              flush=True)
    return match


def bop_objects(config, dataset_root: Path, split: str, match, mapped: bool):
    """The checkpoint's ObjectSet (every class the network has): the procedural parts; for a BOP
    checkpoint the dataset's own models where it has all of the checkpoint's objects under their
    ids (the match found them the same), else the models of the checkpoint's training set, which
    must then be on this machine."""
    from dataclasses import replace

    from sdt6d_warp.data.bop import BopFormatError
    from sdt6d_warp.train.loop import build_objects
    from sdt6d_warp.train.object_match import training_models_info

    with as_usage_errors(BopFormatError, ValueError):
        if config.data.source == "synthetic":
            return build_objects(config)[0]
        if not mapped and all(o in match.dataset_ids for o in match.model_ids):
            here = replace(config, data=replace(config.data, root=str(dataset_root), obj_ids=match.model_ids))
            return build_objects(here, split=split)[0]
        if training_models_info(config) is None:
            why = "--object-map maps them" if mapped else \
                f"its objects {_ids(o for o in match.model_ids if o not in match.dataset_ids)} are not in the dataset"
            raise UsageError(f"--checkpoint: its own models are needed ({why}), and its training set "
                             f"{config.data.root} is not on this machine")
        return build_objects(config)[0]


def run(args: argparse.Namespace) -> int:
    from sdt6d_warp.metrics.mvycb_eval import is_mvycb_root
    from sdt6d_warp.train.object_match import parse_object_map
    from sdt6d_warp.train.predict import partial_path

    device = checks.device(args.device)
    checks.existing_file(args.checkpoint, "--checkpoint")
    checks.existing_folder(args.dataset, "--dataset")
    mvycb = is_mvycb_root(args.dataset)
    if not mvycb:
        checks.split_folder(args.dataset, args.split)
    out = checks.output_file(args.out, "--out", args.overwrite, (".csv",))
    partial = partial_path(out)
    if partial.exists() and not args.overwrite:
        raise UsageError(f"--out {out}: {partial} of an earlier stopped run is there; --overwrite replaces both")
    object_map = None
    if args.object_map is not None:
        with as_usage_errors(ValueError, prefix="--object-map: "):
            object_map = parse_object_map(args.object_map)
    model, config, _step = checks.model_checkpoint(args.checkpoint, "--checkpoint", device)
    scenes, objects, obj_id_map = mvycb_scenes(args, config) if mvycb else bop_scenes(args, config, object_map)
    return predict(args, model, config, objects, scenes, obj_id_map, device, out, partial)


def bop_scenes(args, config, object_map):
    """(BopScenes of the split, the checkpoint's ObjectSet, {checkpoint id: dataset id})."""
    from dataclasses import replace

    from sdt6d_warp.data.bop import BopFormatError
    from sdt6d_warp.train.data import BopScenes

    # config.data stays the checkpoint's (where its objects come from); the scenes are the dataset's
    with as_usage_errors(BopFormatError):
        scenes = BopScenes(replace(config.data, root=str(args.dataset)), args.split, objects=None)
    match = match_checkpoint_objects(config, scenes.dataset, object_map, args.checkpoint)
    objects = bop_objects(config, args.dataset, args.split, match, mapped=object_map is not None)
    scenes.objects = objects  # known once the match is made
    return scenes, objects, match.mapping


def mvycb_scenes(args, config):
    """(MvYcbScenes of the split, the checkpoint's ObjectSet, None) for an MV-YCB folder."""
    from sdt6d_warp.data.mvycb import MvYcbFormatError
    from sdt6d_warp.train.loop import build_objects
    from sdt6d_warp.train.mvycb import MvYcbScenes

    if config.data.source != "mvycb":
        raise UsageError(f"--dataset {args.dataset} is an MV-YCB folder, but --checkpoint {args.checkpoint} was "
                         f"trained on {config.data.source!r} data, not on YCB-Video's objects")
    config.data.root = str(args.dataset)
    config.data.models_dir = args.models_dir or config.data.models_dir
    if config.data.models_dir is None:
        raise UsageError(f"--dataset {args.dataset} is an MV-YCB folder: --models-dir (YCB-Video models) is needed")
    checks.existing_folder(config.data.models_dir, "--models-dir")
    with as_usage_errors(MvYcbFormatError, ValueError):
        objects, _ = build_objects(config)
        scenes = MvYcbScenes(config.data, "val" if args.split == "test" else args.split, objects)
    if objects.num_classes != config.model.num_classes:
        raise UsageError(f"--models-dir {config.data.models_dir}: gives {objects.num_classes} objects, the checkpoint "
                         f"has {config.model.num_classes} classes")
    return scenes, objects, None


def predict(args, model, config, objects, scenes, obj_id_map, device, out: Path, partial: Path) -> int:
    import sys

    import torch

    from sdt6d_warp.data.bop import BopFormatError
    from sdt6d_warp.data.mvycb import MvYcbFormatError
    from sdt6d_warp.train.predict import PredictionStopped, Predictor

    partial.unlink(missing_ok=True)  # an earlier run's, which --overwrite replaces
    out.parent.mkdir(parents=True, exist_ok=True)
    predictor = Predictor(model, objects.to(device), config, device)
    try:
        with torch.no_grad():
            n = predictor.predict_dataset(scenes, out, progress=not args.no_progress, obj_id_map=obj_id_map)
    except PredictionStopped as exc:
        if isinstance(exc.__cause__, (BopFormatError, MvYcbFormatError)):  # the dataset's file: the user's to mend
            raise UsageError(str(exc)) from None
        print(f"sdt6d predict: {exc}", file=sys.stderr)
        raise
    print(f"wrote {n} estimates for {len(scenes)} groups to {out}")
    return 0
