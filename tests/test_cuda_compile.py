"""Every CUDA kernel of the project compiles ahead of time, on a machine without a GPU (issue 12).

Warp builds CUDA code with NVRTC, which needs no GPU: each unit below is one
`wp.compile_aot_module(module, arch=A, module_dir=<temporary>, use_ptx=False)` (a CUBIN), so a
CUDA compile error fails CI instead of waiting for a GPU machine. The plan is built by
sdt6d_warp._aot from the source tree, with no list to keep up to date:

- every module of sdt6d_warp.kernels whose import defines kernels (found by importing each file
  of kernels/, so a new kernel file is compiled without editing this test): dbscan, hashmap,
  icp, kernel_map, nearest, raycast, sparse_conv, sparse_ops, synth_pile, synth_scene,
  synth_sensor, tsdf, tsdf_extract, tsdf_points, voxelize (pixel_views has only wp.func, which
  compile inside the modules that use them), each with every overload its generic kernels
  declare, tile modules at the block_dim the library launches them with (icp: 256), for
  sm_86, sm_89, sm_120 (consumer Ampere, Ada, Blackwell) and sm_90 (H100);
- the kernels made at run time by kernels/sparse_tiles.py (the warp_tiles convolution), at
  every instance sdt6d_warp.sparse.functional creates: implicit_gemm (forward and dgrad) and
  wgrad, TILE_M=64 x tile_n {16, 32, 64} x tile_k {16, 32}, features float16 / bfloat16 /
  float32 (float32 accumulator) and float64 (float64), block_dim 128; derived from the
  library's own constants and size rules, so they follow any change there.

test_every_kernel_file_is_covered fails for what the plan cannot cover: a generic kernel with no
overloads (an AOT build would skip it), a file that makes kernels in a function without an
instance list in sdt6d_warp._aot.FACTORIES, or a tile module without its launch block_dim.

Architectures and cost (2-core machine shared with other jobs, load average 2.5-5): the kernel
modules take 0.3-4 s per module and architecture unloaded (73 s for all four architectures one
after another). A warp_tiles instance built as a GPU run builds it (Warp's cuBLASDx
tile_matmul) takes 40-80 s per instance and architecture with a cold cache (libmathdx generates
the GEMM per architecture; 15-20 s once $WARP_CACHE_PATH/lto holds it), so all 48 instances x 4
architectures would take hours. So:
  * every warp_tiles instance is compiled for sm_86 with tile_matmul's scalar fallback
    (enable_mathdx_gemm=False, 1-4 s each): the kernel's own code, its codegen and type checks
    (where the bfloat16 failure below is caught) and NVRTC on all of it. Warp's tile headers
    contain no per-architecture code, so this source is the same on the other architectures;
  * one instance per kernel is compiled exactly as a GPU run compiles it (cuBLASDx, float16,
    the largest tile 64x64x32): implicit_gemm for sm_86 and wgrad for sm_120, the consumer
    architectures no machine of ours can run (sm_90 is run on the H100 machine).
Compiles run in parallel, one spawned process per core, the two cuBLASDx builds first: 110
compiles, about 3 minutes of CPU time with a cold cache (about 2 warm); measured 2.5-2.8
minutes wall here under the shared load. SDT6D_AOT_FULL=1 compiles every warp_tiles instance
with cuBLASDx for all four architectures (for a many-core machine); SDT6D_AOT_WORKERS sets the
process count. `python3 benchmarks/measure_cuda_compile.py` runs the same plan from a shell.

A failing unit reports the module, the instance and the architecture, with Warp's exception
and NVRTC's log.
"""
import os
import time

import pytest

from sdt6d_warp import _aot

pytestmark = pytest.mark.slow

PLAN = _aot.plan(full=os.environ.get("SDT6D_AOT_FULL") == "1")

# units expected to fail to build, {name fragment: reason} (strict: a fixed one must leave this list)
KNOWN_FAILURES: dict = {}


def _params():
    for unit in PLAN.units:
        marks = [pytest.mark.xfail(strict=True, reason=reason)
                 for fragment, reason in KNOWN_FAILURES.items() if fragment in unit.name]
        yield pytest.param(unit, id=unit.name, marks=marks)


@pytest.fixture(scope="module")
def results(request, tmp_path_factory):
    """{(unit name, arch): (seconds, error or None)} for the units selected in this run."""
    selected = {item.callspec.params["unit"].name for item in request.session.items
                if hasattr(item, "callspec") and "unit" in item.callspec.params}
    units = [u for u in PLAN.units if u.name in selected]
    t0 = time.perf_counter()
    res = _aot.compile_all(units, out_dir=str(tmp_path_factory.mktemp("aot")))
    wall = time.perf_counter() - t0
    print(f"\n{len(res)} CUDA compiles in {wall:.1f} s wall ({_aot.default_workers()} processes), "
          f"{sum(s for s, _ in res.values()):.1f} s of compile time; the longest:")
    for (name, arch), (sec, err) in sorted(res.items(), key=lambda kv: -kv[1][0])[:5]:
        print(f"  {sec:6.1f} s  {name} sm_{arch}{'  FAILED' if err else ''}")
    return res


def test_every_kernel_file_is_covered():
    assert PLAN.units, "no kernel module found"
    if PLAN.problems:
        pytest.fail("\n".join(PLAN.problems), pytrace=False)


@pytest.mark.parametrize("unit", list(_params()))
def test_cuda_compile(unit, results):
    failed = [(arch, results[(unit.name, arch)][1]) for arch in unit.arches if results[(unit.name, arch)][1]]
    if failed:
        pytest.fail("\n\n".join(f"CUDA compile of {unit.module} ({unit.name}) failed for sm_{arch}:\n{err}"
                                for arch, err in failed), pytrace=False)
