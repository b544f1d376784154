"""Array interop shared by every wrapper: numpy, Warp and torch in, the caller's kind out.

The wrappers in sdt6d_warp accept numpy arrays, Warp arrays or torch tensors. They turn each
input into a Warp array on the device the inputs live on (zero-copy when the memory is already
there), launch the kernels, and hand results back as the kind the caller used. torch is never
imported here: a tensor is recognised by its type's module, so `sdt6d_warp.tsdf` stays usable
without torch installed.

Device rule: the device follows the inputs. numpy arrays live on the CPU; a wrapper that owns
state on a device (a TSDF volume, a hash table) copies numpy inputs there explicitly.
"""
from __future__ import annotations

import contextlib
import sys
from typing import Any

import numpy as np
import warp as wp

_WARP_READY = False


def init_warp() -> None:
    """Initialise Warp once per process, quietly (kernel cache: $WARP_CACHE_PATH)."""
    global _WARP_READY
    if not _WARP_READY:
        if wp.config.log_level < wp.LOG_WARNING:
            wp.config.log_level = wp.LOG_WARNING
        wp.init()
        _WARP_READY = True


def is_torch(x: Any) -> bool:
    return type(x).__module__.startswith("torch") and hasattr(x, "data_ptr")


def is_warp(x: Any) -> bool:
    return isinstance(x, wp.array)


def array_kind(x: Any) -> str:
    """'torch', 'warp' or 'numpy' (lists and scalars count as numpy)."""
    if is_torch(x):
        return "torch"
    if is_warp(x):
        return "warp"
    return "numpy"


def device_of(x: Any) -> str:
    """Warp device string ('cpu', 'cuda:0', ...) where the array lives."""
    if is_torch(x):
        d = x.device
        return "cpu" if d.type == "cpu" else f"cuda:{d.index if d.index is not None else _torch().cuda.current_device()}"
    if is_warp(x):
        return str(x.device)
    return "cpu"


def normalize_device(device: Any) -> str:
    """Accepts 'cpu', 'cuda', 'cuda:N', a torch.device or a wp.context.Device."""
    init_warp()
    if device is None:
        return "cpu"
    name = str(device)
    if name == "cuda":
        if not wp.is_cuda_available():
            raise ValueError("device='cuda' requested but Warp sees no CUDA device")
        name = str(wp.get_cuda_device())
    if name.startswith("cuda") and not wp.is_cuda_available():
        raise ValueError(f"device={name!r} requested but Warp sees no CUDA device")
    if name != "cpu" and not name.startswith("cuda:"):
        raise ValueError(f"device must be 'cpu', 'cuda' or 'cuda:N', got {device!r}")
    return name


def common_device(*arrays: Any, name: str = "inputs") -> str:
    """The one device all non-numpy arrays share (numpy arrays count as 'cpu' only if alone)."""
    devices = {device_of(a) for a in arrays if a is not None and not isinstance(a, (np.ndarray, list, tuple, float, int))}
    if len(devices) > 1:
        raise ValueError(f"{name} live on different devices: {sorted(devices)}")
    return devices.pop() if devices else "cpu"


def _torch():
    return sys.modules["torch"]


def to_numpy(x: Any) -> np.ndarray:
    """A host numpy view or copy of any supported array."""
    if is_torch(x):
        return x.detach().cpu().numpy()
    if is_warp(x):
        return x.numpy()
    return np.asarray(x)


def to_warp(x: Any, dtype: Any, device: str, name: str, shape: tuple | None = None) -> wp.array:
    """Convert `x` to a Warp array of `dtype` on `device`.

    Zero-copy for torch tensors and Warp arrays already on `device` with the right dtype;
    numpy arrays are copied to CUDA when `device` is a GPU. `shape` checks dimensions, with
    None entries matching anything. An integer `dtype` takes integer (or bool) input only, and a
    cast to a narrower integer type first checks that every value fits (one min/max; a device
    sync for a CUDA tensor), so that ids and coordinates are never truncated or wrapped. The
    error names the argument.
    """
    init_warp()
    if shape is not None:
        sh = tuple(x.shape) if hasattr(x, "shape") else np.shape(x)
        if len(sh) != len(shape) or any(s is not None and s != t for s, t in zip(shape, sh)):
            want = "(" + ", ".join("N" if s is None else str(s) for s in shape) + ")"
            raise ValueError(f"{name} must have shape {want}, got {tuple(sh)}")
    scalar = getattr(dtype, "_wp_scalar_type_", dtype)
    np_scalar = wp.dtype_to_numpy(scalar)
    if is_torch(x):
        t = x.detach()
        if t.dtype != _torch_dtype(np_scalar):
            check_integer_cast(t, np_scalar, name)
        if device_of(t) != device:
            t = t.to(_torch_device(device))
        if t.dtype != _torch_dtype(np_scalar):
            t = t.to(_torch_dtype(np_scalar))
        t = t.contiguous()
        return wp.from_torch(t, dtype=dtype)
    if is_warp(x):
        if x.dtype == dtype and str(x.device) == device and x.is_contiguous:
            return x
        x = x.numpy()
    a = np.asarray(x)
    if a.dtype != np_scalar:
        check_integer_cast(a, np_scalar, name)
    a = np.ascontiguousarray(a, dtype=np_scalar)
    if dtype is not scalar:
        length = dtype._length_
        if a.ndim == 0 or a.shape[-1] != length:
            raise ValueError(f"{name} must end in a dimension of {length}, got shape {a.shape}")
        return wp.array(a, dtype=dtype, device=device)
    return wp.array(a, dtype=dtype, device=device)


def check_integer_cast(x: Any, target: Any, name: str) -> None:
    """Raise ValueError unless casting the numpy array or torch tensor `x` to the numpy integer
    dtype `target` keeps every value: floats are refused outright (ids and coordinates must be
    integers, not values that happen to round), integers must lie in the target's range.
    Nothing is checked when `target` is not an integer type."""
    target = np.dtype(target)
    if target.kind not in "iu":
        return
    if is_torch(x):
        if x.is_floating_point() or x.is_complex():
            raise ValueError(f"{name} must hold integers, got a tensor of {x.dtype}")
        source, count = np.dtype(str(x.dtype).replace("torch.", "")), x.numel()
    else:
        x = np.asarray(x)
        source, count = x.dtype, x.size
        if source.kind not in "biu":
            raise ValueError(f"{name} must hold integers, got an array of {source}")
    if count == 0 or source.kind == "b" or np.can_cast(source, target, "safe"):
        return
    lo, hi = int(x.min()), int(x.max())
    info = np.iinfo(target)
    if lo < info.min or hi > info.max:
        raise ValueError(f"{name}: values must lie in {info.min}..{info.max} ({target.name}), got {lo}..{hi}")


def _torch_dtype(np_dtype: Any):
    torch = _torch()
    return {
        np.float32: torch.float32, np.float64: torch.float64, np.int32: torch.int32,
        np.int64: torch.int64, np.uint8: torch.uint8, np.int8: torch.int8,
        np.float16: torch.float16, np.uint16: torch.uint16, np.uint32: torch.uint32,
        np.uint64: torch.uint64,
    }[np.dtype(np_dtype).type]


def _torch_device(device: str):
    return _torch().device(device)


def from_warp(a: wp.array, kind: str) -> Any:
    """Return a Warp array as `kind` ('numpy', 'torch' or 'warp'); torch shares the memory."""
    if kind == "warp":
        return a
    if kind == "torch":
        return wp.to_torch(a, requires_grad=False)
    return a.numpy()


@contextlib.contextmanager
def stream_scope(device: str, on_torch_stream: bool):
    """Warp launches on `device`: on torch's current CUDA stream when `on_torch_stream`, else on
    Warp's own stream of that device."""
    if on_torch_stream and device.startswith("cuda"):
        torch = _torch()
        stream = wp.stream_from_torch(torch.cuda.current_stream(torch.device(device)))
        with wp.ScopedStream(stream, sync_enter=False):
            yield
    else:
        with wp.ScopedDevice(device):
            yield


def torch_stream(device: str, *inputs: Any):
    """Run Warp launches on torch's current CUDA stream when any input is a CUDA tensor."""
    return stream_scope(device, any(is_torch(x) for x in inputs if x is not None))
