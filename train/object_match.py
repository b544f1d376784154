"""The objects a checkpoint knows against the objects of the dataset it is run on.

A checkpoint knows the objects of its config's data section: the procedural parts (data.parts,
whose models are rebuilt here, so they are compared model by model) or a BOP dataset's objects
(data.obj_ids, or every model of the training dataset; their models are compared where that
dataset is on this machine). A BOP dataset names its objects in models/models_info.json.

Two objects are the same when their ids agree and their models_info extents (MODEL_FIELDS) agree
within MODEL_TOLERANCE_MM. An id both sides name with different models is another object under
the same number (a checkpoint of the synthetic parts run on IPD): predicting would write the
checkpoint's objects under the dataset's ids, so `match_objects` reports it and the caller
refuses unless the user maps the ids (`parse_object_map`: "CKPT_ID=DATASET_ID,...").
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

MODEL_FIELDS = ("diameter", "min_x", "min_y", "min_z", "size_x", "size_y", "size_z")
MODEL_TOLERANCE_MM = 0.01  # models_info is written with float precision; distinct models differ by mm


@dataclass
class ObjectMatch:
    """model_ids: the checkpoint's objects; dataset_ids: the dataset's; mapping {model id: dataset
    id} of the objects both have (estimates are written under the dataset's id); differing: ids
    both name whose models differ; models_compared: False where the checkpoint's models are not at
    hand (only ids were compared)."""

    model_ids: list
    dataset_ids: list
    mapping: dict
    differing: list
    models_compared: bool

    @property
    def unknown_to_model(self) -> list:
        """The dataset's objects no checkpoint object maps to: their ground truth scores 0."""
        mapped = set(self.mapping.values())
        return [o for o in self.dataset_ids if o not in mapped]

    @property
    def unused_model_ids(self) -> list:
        """The checkpoint's objects the dataset does not have (their estimates are not written)."""
        return [o for o in self.model_ids if o not in self.mapping]


def same_model(a: dict, b: dict) -> bool:
    """Whether two models_info entries (mm) describe the same model."""
    for key in MODEL_FIELDS:
        if key in a and key in b:
            va, vb = float(a[key]), float(b[key])
            if not (math.isfinite(va) and math.isfinite(vb)) or abs(va - vb) > MODEL_TOLERANCE_MM:
                return False
    return "diameter" in a and "diameter" in b


def checkpoint_models_info(config) -> tuple[dict, str] | tuple[None, str]:
    """({obj_id: models_info entry (mm), or None where the model is not at hand} in class order,
    a phrase saying where they come from); (None, phrase) when even the ids are unknown here (a
    BOP checkpoint of all the objects of a training dataset that is not on this machine)."""
    d = config.data
    if d.source == "synthetic":
        from sdt6d_warp.data.parts import PartLibrary

        library = PartLibrary(d.parts)
        return {p.obj_id: p.model_info() for p in library.parts}, f"the parts {[p.name for p in library.parts]}"
    info = training_models_info(config)
    if d.obj_ids is not None:
        return {int(o): (info or {}).get(int(o)) for o in d.obj_ids}, f"data.obj_ids of {d.root}"
    if info is None:
        return None, f"all objects of {d.root}, which is not on this machine"
    return dict(sorted(info.items())), f"all objects of {d.root}"


def training_models_info(config) -> dict | None:
    """{obj_id: entry} of models/models_info.json under the config's data.root, None when absent."""
    from sdt6d_warp.data.bop import load_json

    if config.data.root is None:
        return None
    path = Path(config.data.root) / "models" / "models_info.json"
    if not path.is_file():
        return None
    return {int(k): v for k, v in load_json(path).items()}


def match_objects(model_info: dict, dataset_info: dict, object_map: dict | None = None) -> ObjectMatch:
    """The correspondence of a checkpoint's objects {id: entry or None} and a dataset's {id:
    entry}: the user's `object_map` {model id: dataset id} when given (checked: ids that exist,
    one dataset id each), else the ids both have; ids with differing models are not mapped."""
    model_ids, dataset_ids = list(model_info), sorted(dataset_info)
    compared = all(v is not None for v in model_info.values())
    if object_map is not None:
        unknown = sorted(set(object_map) - set(model_ids))
        if unknown:
            raise ValueError(f"maps {unknown}, which the checkpoint does not know (its objects: {model_ids})")
        absent = sorted(set(object_map.values()) - set(dataset_ids))
        if absent:
            raise ValueError(f"maps to {absent}, which the dataset does not have (its objects: {dataset_ids})")
        if len(set(object_map.values())) != len(object_map):
            raise ValueError("maps two checkpoint objects to one dataset object")
        return ObjectMatch(model_ids, dataset_ids, dict(object_map), [], compared)
    common = [o for o in model_ids if o in dataset_info]
    differing = [o for o in common if model_info[o] is not None and not same_model(model_info[o], dataset_info[o])]
    mapping = {o: o for o in common if o not in differing}
    return ObjectMatch(model_ids, dataset_ids, mapping, differing, compared)


def parse_object_map(text: str) -> dict:
    """{model id: dataset id} of "CKPT_ID=DATASET_ID,..." (e.g. "4=1,1=2"); ValueError names the bad item."""
    mapping = {}
    for item in (t.strip() for t in text.split(",")):
        left, sep, right = item.partition("=")
        try:
            if not sep:
                raise ValueError
            key, value = int(left), int(right)
        except ValueError:
            raise ValueError(f"{item!r} is not CKPT_ID=DATASET_ID (two integers)") from None
        if key in mapping:
            raise ValueError(f"maps checkpoint object {key} twice")
        mapping[key] = value
    return mapping
