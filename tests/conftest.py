"""Shared test set-up: Warp's kernel cache under the test run's control, and the device list.

Every kernel test takes the `device` fixture, which runs it on the CPU and, where Warp sees a
CUDA device, again on cuda:0; without one the CUDA case is skipped with a reason.
"""
import os
from pathlib import Path

os.environ.setdefault("WARP_CACHE_PATH", str(Path(__file__).resolve().parent.parent / ".warp_cache"))

import pytest  # noqa: E402
import warp as wp  # noqa: E402

from sdt6d_warp import _arrays  # noqa: E402

_arrays.init_warp()
CUDA = wp.is_cuda_available()


def cuda_available() -> bool:
    return CUDA


@pytest.fixture(params=["cpu", pytest.param("cuda:0", marks=pytest.mark.cuda)])
def device(request):
    if request.param.startswith("cuda") and not CUDA:
        pytest.skip("no CUDA device")
    return request.param


@pytest.fixture
def cuda_device():
    if not CUDA:
        pytest.skip("no CUDA device")
    return "cuda:0"
