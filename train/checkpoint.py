"""Atomic checkpoints that resume a run exactly, and load with torch.load(weights_only=True).

A checkpoint is one dict: model, optimizer, scheduler and grad-scaler state, the random states of
torch (CPU and CUDA), numpy and Python, the position in the run (epoch, step within the epoch,
global step), the best validation figure so far and the config as a plain mapping. Everything in
it is a tensor, a number, a string or a container of those, so the safe unpickler loads it (the
numpy generator state is stored as a tensor, Python's as nested lists).

Writing goes to a temporary file in the same folder, is flushed and fsynced, then renamed over
the target (POSIX rename is atomic), and the folder is fsynced: a run killed mid-write leaves the
previous checkpoint intact and no partial file under the final name.
"""
from __future__ import annotations

import os
import random
import tempfile
from pathlib import Path
from typing import Any

import numpy as np
import torch

from sdt6d_warp._io import _umask
from sdt6d_warp.model.config import differences

from .config import ExperimentConfig, config_from_mapping


class CheckpointError(ValueError):
    """A checkpoint that cannot be used: missing, unreadable, or of another config."""


class CheckpointMismatch(CheckpointError):
    """A checkpoint written with another config than the one asked for."""


def rng_state() -> dict:
    np_state = np.random.get_state()
    py_state = random.getstate()
    state = {
        "torch": torch.get_rng_state(),
        "numpy": {"keys": torch.as_tensor(np_state[1].astype(np.int64)), "pos": int(np_state[2]),
                  "has_gauss": int(np_state[3]), "cached_gaussian": float(np_state[4])},
        "python": [py_state[0], list(py_state[1]), py_state[2]],
    }
    if torch.cuda.is_available():
        state["cuda"] = torch.cuda.get_rng_state_all()
    return state


def set_rng_state(state: dict) -> None:
    """The states of rng_state() back (its tensors may have been loaded onto another device: the
    generators take CPU byte tensors)."""
    torch.set_rng_state(state["torch"].cpu())
    n = state["numpy"]
    np.random.set_state(("MT19937", n["keys"].cpu().numpy().astype(np.uint32), n["pos"], n["has_gauss"],
                         n["cached_gaussian"]))
    py = state["python"]
    random.setstate((py[0], tuple(py[1]), py[2]))
    if "cuda" in state and torch.cuda.is_available():
        torch.cuda.set_rng_state_all([s.cpu() for s in state["cuda"]])


def save_checkpoint(path: str | Path, payload: dict) -> None:
    """torch.save through a temporary file, fsync, rename, fsync of the folder. The file gets the
    permissions a plain open() gives (as every file sdt6d_warp._io writes), not the temporary's 0600."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            torch.save(payload, f)
            f.flush()
            os.fsync(f.fileno())
        os.chmod(tmp, 0o666 & ~_umask())  # a plain open()'s permissions, not mkstemp's 0600
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
    dir_fd = os.open(path.parent, os.O_RDONLY)
    try:
        os.fsync(dir_fd)
    finally:
        os.close(dir_fd)


# the first bytes of what torch.save writes: a zip archive (torch >= 1.6) or the legacy pickle
_TORCH_FILE_MAGIC = (b"PK\x03\x04", b"\x80\x02", b"\x80\x03", b"\x80\x04", b"\x80\x05")

# what a checkpoint must hold: to build and load the model, and to resume a run exactly
MODEL_KEYS = ("model", "config")
RESUME_KEYS = ("model", "optimizer", "scheduler", "scaler", "rng", "epoch", "step_in_epoch", "global_step", "best",
               "history", "config")


def _unreadable_reason(exc: Exception) -> str:
    """One short clause on why torch.load failed; never torch's advice to load the file unsafely
    (a file that needs it is not one of this project's checkpoints, which hold tensors only)."""
    import pickle

    if isinstance(exc, pickle.UnpicklingError):
        return "it holds objects other than tensors, numbers and strings, so it is no checkpoint of this project"
    text = " ".join(str(exc).split())
    first = text.split(". ")[0]
    return f"damaged or truncated ({first[:160]})" if "zip archive" in text else f"{type(exc).__name__}: {first[:160]}"


def load_checkpoint(path: str | Path, map_location: Any = "cpu") -> dict:
    """The checkpoint's dict, loaded with weights_only=True; a missing file raises
    FileNotFoundError, anything else that is not a checkpoint dict CheckpointError in one line."""
    import warnings

    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"checkpoint {path}: no such file")
    with open(path, "rb") as f:
        head = f.read(4)
    if not head.startswith(_TORCH_FILE_MAGIC):
        raise CheckpointError(f"checkpoint {path}: cannot be read (not a file torch.save wrote: it starts with {head!r})")
    try:
        with warnings.catch_warnings():  # torch warns about pickle protocols on stderr; the error says enough
            warnings.simplefilter("ignore")
            state = torch.load(path, map_location=map_location, weights_only=True)
    except Exception as exc:  # noqa: BLE001 - a damaged or foreign file: say which, in one line
        raise CheckpointError(f"checkpoint {path}: cannot be read ({_unreadable_reason(exc)})") from None
    if not isinstance(state, dict):
        raise CheckpointError(f"checkpoint {path}: holds a {type(state).__name__}, not the dict of an sdt6d "
                              f"checkpoint (keys {', '.join(MODEL_KEYS)}, ...)")
    return state


def require_keys(state: dict, keys: tuple, path: str | Path, purpose: str) -> None:
    """CheckpointError naming the keys of `keys` that `state` lacks (for `purpose`)."""
    missing = [k for k in keys if k not in state]
    if missing:
        raise CheckpointError(f"checkpoint {path}: no {', '.join(repr(k) for k in missing)} entr"
                              f"{'y' if len(missing) == 1 else 'ies'}, needed {purpose}"
                              + (" (not an sdt6d checkpoint)" if "config" in missing else ""))


def _listed(names: list, limit: int = 4) -> str:
    shown = ", ".join(names[:limit])
    return shown + (f" and {len(names) - limit} more" if len(names) > limit else "")


def check_model_state(model_state, reference: dict, path: str | Path) -> None:
    """CheckpointError naming the missing, unexpected and wrongly shaped entries of a model state
    against the state dict the config's network has."""
    if not isinstance(model_state, dict) or not all(isinstance(v, torch.Tensor) for v in model_state.values()):
        raise CheckpointError(f"checkpoint {path}: its 'model' entry is not a state dict of tensors")
    missing = [k for k in reference if k not in model_state]
    unexpected = [k for k in model_state if k not in reference]
    shapes = [f"{k} {tuple(model_state[k].shape)} vs {tuple(v.shape)}" for k, v in reference.items()
              if k in model_state and tuple(model_state[k].shape) != tuple(v.shape)]
    problems = [f"{len(names)} {what}: {_listed(names)}" for what, names in
                (("missing weights", missing), ("unexpected weights", unexpected),
                 ("weights of another shape (checkpoint vs config)", shapes)) if names]
    if problems:
        raise CheckpointError(f"checkpoint {path}: its weights do not fit the network of its own config; "
                              + "; ".join(problems))


# fields that may differ between a checkpoint and the run that resumes it (they do not change
# what the network computes or how the run proceeds up to the saved step)
RESUMABLE_CHANGES = ("train.epochs", "train.validate_every", "train.checkpoint_every", "train.log_every",
                     "data.num_workers", "data.cache_dir", "data.val_scenes", "decode.")


def check_config(checkpoint: dict, config: ExperimentConfig, path: str | Path, allow: tuple = ()) -> ExperimentConfig:
    """The checkpoint's config; raises CheckpointMismatch naming every differing field (except
    those starting with a name in `allow`)."""
    require_keys(checkpoint, ("config",), path, "to compare configs")
    saved = config_from_mapping(checkpoint["config"], f"{path}: config")
    diff = [d for d in differences(saved, config) if not any(d.startswith(a) for a in allow)]
    if diff:
        raise CheckpointMismatch(f"checkpoint {path} was written with another config; differing fields: "
                                 + "; ".join(diff))
    return saved


def checkpoint_config(path: str | Path) -> ExperimentConfig:
    """The config a checkpoint (a training checkpoint or an export) was written with."""
    state = load_checkpoint(path)
    require_keys(state, ("config",), path, "to read its config")
    return config_from_mapping(state["config"], f"{path}: config")


def load_resumable(path: str | Path, config: ExperimentConfig) -> dict:
    """A training checkpoint that `config` may resume (RESUME_KEYS present, the config the same up
    to RESUMABLE_CHANGES); an exported model (export_model) has no optimizer state to resume."""
    state = load_checkpoint(path)
    require_keys(state, RESUME_KEYS, path, "to resume a run (an exported model cannot be resumed)")
    check_config(state, config, path, allow=RESUMABLE_CHANGES)
    return state


def export_model(checkpoint: dict, path: str | Path, half: bool = True, extra: dict | None = None) -> None:
    """A small weights-only file for inference: the model's state (float16 by default; buffers
    such as BatchNorm statistics stay float32), the config and optional `extra` figures."""
    state = {}
    for k, v in checkpoint["model"].items():
        is_param_like = v.is_floating_point() and not k.endswith(("running_mean", "running_var"))
        state[k] = v.half() if half and is_param_like else v
    payload = {"model": state, "config": checkpoint["config"], "global_step": checkpoint.get("global_step", 0),
               "extra": extra or {}}
    save_checkpoint(path, payload)


def model_state_float32(state: dict) -> dict:
    """An exported (possibly float16) model state as float32 tensors for load_state_dict."""
    return {k: (v.float() if v.is_floating_point() else v) for k, v in state.items()}


def load_model(path: str | Path, device: Any = "cpu"):
    """(SDT6D in eval mode on `device`, ExperimentConfig, global step) of a checkpoint: a training
    checkpoint or a weights-only export (export_model, float16 weights)."""
    from sdt6d_warp.model.sdt6d import SDT6D

    state = load_checkpoint(path)
    require_keys(state, MODEL_KEYS, path, "to build the model")
    config = config_from_mapping(state["config"], f"{path}: config")
    model = SDT6D(config.model)
    check_model_state(state["model"], model.state_dict(), path)
    model.load_state_dict(model_state_float32(state["model"]))
    return model.to(device).eval(), config, int(state.get("global_step", 0))
