"""The accuracy suite's held-out bins: three fixed, versioned levels of clutter.

A level is a number of parts per bin and a scene seed; its bins are scenes 0..N-1 of that seed
from `data.synth.SceneGenerator` in the rig and parts of the checkpoint being scored (its
config's cameras, image size and part list; the generator's bin, camera placement and sensor
model), with every kind of part in the bin as far as it holds parts (class_mix "every_kind"):

  sparse   5-10 parts    seed 7101   parts mostly apart on the floor
  typical  15-25 parts   seed 7201   half of them resting on others
  full     30-40 parts   seed 7301   two thirds resting on others, about 2 contacts a part

(the stacking figures: benchmarks/RESULTS.md, measured on the generator's piles). The seeds are
disjoint from every training and validation seed of the shipped configs (train_seed 0,
val_seed 1000), from the demo's (4242) and from the earlier held-out seed 3000; `check_held_out`
refuses a checkpoint whose config trained or validated on one of them.

SUITE_VERSION names this set: a change to a level, a seed or the generator's scene stream gets
a new version, so two reports of the same version scored the same bins of a rig.
"""
from __future__ import annotations

from dataclasses import dataclass

SUITE_VERSION = "bins-v1"
DEFAULT_BINS = 20


@dataclass(frozen=True)
class SuiteLevel:
    name: str
    num_objects: tuple  # (min, max) parts per bin, inclusive
    seed: int

    def to_dict(self) -> dict:
        return {"name": self.name, "num_objects": list(self.num_objects), "seed": self.seed}


LEVELS = {level.name: level for level in (
    SuiteLevel("sparse", (5, 10), 7101),
    SuiteLevel("typical", (15, 25), 7201),
    SuiteLevel("full", (30, 40), 7301),
)}


def levels_named(names) -> list:
    """The SuiteLevels of `names` (any order given, reported in the suite's order)."""
    unknown = [n for n in names if n not in LEVELS]
    if unknown:
        raise ValueError(f"unknown suite level(s) {unknown}; the levels are {list(LEVELS)}")
    return [level for name, level in LEVELS.items() if name in set(names)]


def check_held_out(data_config, levels) -> None:
    """Raise ValueError when the config trained or validated on a level's seed."""
    used = {"train_seed": data_config.train_seed, "val_seed": data_config.val_seed}
    for level in levels:
        for key, seed in used.items():
            if seed == level.seed:
                raise ValueError(f"the checkpoint's data.{key} is {seed}, the seed of the suite's {level.name!r} "
                                 f"bins; its figures would not be held out")


def level_generator(data_config, level: SuiteLevel, library, device: str = "cpu"):
    """The SceneGenerator of a level in the config's rig (cameras, image size) and parts."""
    from .data.synth import CameraRig, SceneGenerator

    rig = CameraRig(num_cameras=data_config.cameras, image_sizes=(tuple(data_config.image_size),))
    return SceneGenerator(library=library, rig=rig, num_objects=tuple(level.num_objects), device=device,
                          class_mix="every_kind")
