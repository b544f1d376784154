"""The checks a command runs on its inputs before any work starts.

Each returns the checked value (a Path, a device name, a number) or raises UsageError naming the
argument and what was expected. The output rules, the same for every command:
  * an output file that exists is replaced only with --overwrite; one that is a folder is refused;
  * the folder of an output file is created when missing, if the nearest existing folder above it
    is writable (a file in the way is refused);
  * what is written goes through a temporary file and a rename (sdt6d_warp._io), so a failed run
    leaves no partial file under the output's name.
"""
from __future__ import annotations

import math
import os
import re
from pathlib import Path

from .errors import UsageError, as_usage_errors

_DEVICE = re.compile(r"cpu|cuda(:\d+)?")


def existing_folder(path, arg: str) -> Path:
    path = Path(path)
    if not path.is_dir():
        raise UsageError(f"{arg} {path}: {'not a folder' if path.exists() else 'no such folder'}")
    return path


def existing_file(path, arg: str) -> Path:
    path = Path(path)
    if not path.is_file():
        raise UsageError(f"{arg} {path}: {'a folder, not a file' if path.is_dir() else 'no such file'}")
    return path


def writable_folder(path, arg: str, shown=None) -> Path:
    """A folder that exists and is writable, or that can be created: no file stands in its way and
    the nearest existing folder above it is writable. Creates nothing."""
    path, shown = Path(path), shown if shown is not None else path
    probe = path
    while not probe.exists():
        if probe.parent == probe:
            break
        probe = probe.parent
    probe = probe if str(probe) else Path(".")
    if not probe.is_dir():
        raise UsageError(f"{arg} {shown}: {probe} is a file, not a folder")
    if not os.access(probe, os.W_OK | os.X_OK):
        raise UsageError(f"{arg} {shown}: the folder {probe} is not writable")
    return path


def output_file(path, arg: str, overwrite: bool, suffixes: tuple = ()) -> Path:
    """An output file the command may write (see the module docstring)."""
    path = Path(path)
    if suffixes and path.suffix not in suffixes:
        raise UsageError(f"{arg} {path}: the name must end in {' or '.join(suffixes)}")
    if path.is_dir():
        raise UsageError(f"{arg} {path}: is a folder; give a file name in it")
    if path.exists() and not overwrite:
        raise UsageError(f"{arg} {path}: exists; --overwrite replaces it")
    writable_folder(path.parent, arg, shown=path)
    return path


def output_folder(path, arg: str) -> Path:
    """An output folder that exists (writable) or can be created."""
    path = Path(path)
    if path.exists() and not path.is_dir():
        raise UsageError(f"{arg} {path}: is a file, not a folder")
    return writable_folder(path, arg)


def device(value: str, arg: str = "--device", torch_needed: bool = True) -> str:
    """'cpu' or 'cuda[:N]' where that device exists, for Warp (and torch when `torch_needed`)."""
    if not _DEVICE.fullmatch(str(value)):
        raise UsageError(f"{arg} {value}: expected cpu, cuda or cuda:N")
    if value == "cpu":
        return value
    import warp as wp

    from .. import _arrays

    _arrays.init_warp()
    count = wp.get_cuda_device_count() if wp.is_cuda_available() else 0
    if torch_needed:
        import torch

        if not torch.cuda.is_available():
            raise UsageError(f"{arg} {value}: this torch build sees no CUDA device (torch {torch.__version__})")
        count = min(count, torch.cuda.device_count())
    index = int(value.split(":")[1]) if ":" in value else 0
    if index >= count:
        raise UsageError(f"{arg} {value}: Warp sees {count} CUDA device(s) here")
    return value if ":" in value else f"cuda:{index}"


def at_least(value, minimum, arg: str):
    if value < minimum:
        raise UsageError(f"{arg} must be at least {minimum}, got {value}")
    return value


def positive(value: float, arg: str, unit: str = "") -> float:
    if not (math.isfinite(value) and value > 0):
        raise UsageError(f"{arg} must be a positive number{unit and ' of ' + unit}, got {value}")
    return value


def split_folder(root: Path, split: str, arg: str = "--split") -> Path:
    """root/split, the folder of a dataset's split; the error lists the splits there."""
    folder = Path(root) / split
    if not folder.is_dir():
        found = sorted(p.name for p in Path(root).iterdir() if p.is_dir() and any(q.name.isdigit() for q in p.iterdir()))
        raise UsageError(f"{arg} {split}: {root} has no such split folder (splits there: {', '.join(found) or 'none'})")
    return folder


def model_checkpoint(path, arg: str, device: str = "cpu"):
    """(model in eval mode, ExperimentConfig, step) of a checkpoint of this project whose weights
    fit its config; the error names what is missing or wrong."""
    from sdt6d_warp.model.config import ConfigError
    from sdt6d_warp.train.checkpoint import CheckpointError, load_model

    existing_file(path, arg)
    with as_usage_errors(CheckpointError, ConfigError, prefix=f"{arg}: "):
        return load_model(path, device)
