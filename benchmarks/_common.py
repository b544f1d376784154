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
