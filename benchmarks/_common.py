"""Helpers every benchmark shares: the name of the device a figure was measured on."""
from __future__ import annotations

import platform


def cpu_name() -> str:
    try:
        with open("/proc/cpuinfo") as f:
            return next(line.split(":", 1)[1].strip() for line in f if line.startswith("model name"))
    except (OSError, StopIteration):
        return platform.processor() or platform.machine() or "unknown"


def device_name(device: str) -> str:
    """'CPU: <model>' or the CUDA device's marketing name, e.g. 'NVIDIA H100 80GB HBM3'."""
    device = str(device)
    if not device.startswith("cuda"):
        return f"CPU: {cpu_name()}"
    try:
        import torch

        return torch.cuda.get_device_name(torch.device(device))
    except Exception:  # torch without CUDA: ask Warp
        import warp as wp

        return wp.get_device(device).name


def median_seconds(fn, device: str, reps: int, warmup: int = 0) -> float:
    """Median wall time of fn() in seconds over `reps` calls after `warmup` untimed ones, the
    device synchronised (torch's CUDA stream) before and after every timed call."""
    import statistics
    import time

    def sync():
        if str(device).startswith("cuda"):
            import torch

            torch.cuda.synchronize(torch.device(device))

    for _ in range(warmup):
        fn()
    times = []
    for _ in range(reps):
        sync()
        t0 = time.perf_counter()
        fn()
        sync()
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def add_held_out_arguments(parser) -> None:
    """The options of a measurement on held-out scenes of a checkpoint's rig (held_out_scenes)."""
    parser.add_argument("--checkpoint", required=True)
    parser.add_argument("--scenes", type=int, default=20)
    parser.add_argument("--seed", type=int, default=3000, help="scene seed (never a training or validation seed)")
    parser.add_argument("--device", default="cpu")


def held_out_scenes(checkpoint: str, seed: int, count: int, device: str):
    """A trained checkpoint and `count` generated scenes of `seed` in its rig: (model, config, step,
    objects on the device, SyntheticScenes, Batcher). Refuses a seed the checkpoint trained or
    validated on, so every figure comes from scenes it never saw."""
    from sdt6d_warp.train.checkpoint import load_model
    from sdt6d_warp.train.data import Batcher, SyntheticScenes
    from sdt6d_warp.train.loop import build_objects

    model, config, step = load_model(checkpoint, device)
    if seed in (config.data.train_seed, config.data.val_seed):
        raise SystemExit(f"--seed {seed} is a training or validation seed of this checkpoint")
    objects, library = build_objects(config)
    scenes = SyntheticScenes(config.data, seed, count, "cpu", library)
    return model, config, step, objects.to(device), scenes, Batcher(config.model, config.data, device)
