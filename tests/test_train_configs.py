"""The shipped training configs: each loads, its classes match its objects, and the IPD configs
follow the paper's protocol for the T-bracket (object 18: out of training and of the means)."""
from pathlib import Path

import pytest

from sdt6d_warp.data.parts import PartLibrary
from sdt6d_warp.train.config import load_config

CONFIGS = sorted(p.name for p in (Path(__file__).resolve().parent.parent / "train" / "configs").glob("*.yaml"))


@pytest.mark.parametrize("name", CONFIGS)
def test_config_loads_and_its_classes_match_its_objects(name):
    cfg = load_config(name, [])
    if cfg.data.source == "synthetic":
        assert cfg.model.num_classes == len(PartLibrary(cfg.data.parts).parts)
    elif cfg.data.obj_ids is not None:
        assert cfg.model.num_classes == len(cfg.data.obj_ids)


@pytest.mark.parametrize("name", [n for n in CONFIGS if n.startswith("ipd")])
def test_ipd_configs_leave_the_t_bracket_out_of_training_and_the_means(name):
    cfg = load_config(name, [])
    assert 18 not in cfg.data.obj_ids and 18 in cfg.data.exclude_obj_ids
    assert sorted(cfg.data.obj_ids) == [0, 1, 4, 8, 10, 11, 14, 19, 20]
