"""Ahead-of-time CUDA compilation of the kernel modules with Warp's NVRTC path (no GPU needed).

tests/test_cuda_compile.py drives this; `python3 benchmarks/measure_cuda_compile.py` runs the
same plan from a shell and prints one line per (unit, architecture) with its compile time.
A *unit* is one Warp module compiled by one call of
`wp.compile_aot_module(module, arch=..., module_dir=<temporary>, use_ptx=False)`:

- every module of sdt6d_warp.kernels whose import defines kernels (found by importing each file
  of the package, so a new kernel file is picked up without a list to edit), compiled with the
  block_dim the library launches it with (BLOCK_DIMS, read from the library's constants);
- every kernel that a *factory* function makes at run time (a `@wp.kernel` nested in a
  function, e.g. kernels/sparse_tiles.py), at each instance the library creates: FACTORIES
  maps such a module to a function that derives those instances from the library's own
  constants and helpers, so the list follows them.

Compiles run in a pool of spawned processes, one job per (unit, architecture); a job resets the
overloads of a factory kernel and the module's options to its own, so one job never leaks into
the next job's module. A failing job reports its exception and the native compiler's log
(NVRTC writes it to stderr, which the job captures).
"""
from __future__ import annotations

import ast
import concurrent.futures as cf
import importlib
import multiprocessing
import os
import pkgutil
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

PACKAGE = "sdt6d_warp.kernels"
# consumer GPUs: Ampere (RTX 30xx), Ada (RTX 40xx), Blackwell (RTX 50xx); and the H100
ARCHES = (86, 89, 90, 120)


@dataclass(frozen=True)
class Unit:
    """One Warp module to compile for `arches`."""

    name: str  # shown in test ids and messages
    module: str  # the Python module (sdt6d_warp.kernels.<op>)
    arches: tuple = ARCHES
    block_dim: int | None = None  # None: the module's default
    factory: str | None = None  # for a run-time kernel: the function that makes it ...
    factory_args: tuple = ()  # ... its arguments (warp scalar types by name) ...
    overload: tuple = ()  # ... and the overload to declare: ((arg, ndim, dtype name), ...)
    options: tuple = ()  # extra module options ((key, value), ...)
    cost: float = 1.0  # rough relative compile time, to start the long jobs first


# --------------------------------------------------------------------------------------------
# discovery
# --------------------------------------------------------------------------------------------
def kernel_files() -> dict[str, Path]:
    """Every Python module of the kernel package: {module name: source file}."""
    pkg = importlib.import_module(PACKAGE)
    return {f"{PACKAGE}.{m.name}": Path(m.module_finder.path) / f"{m.name}.py"
            for m in pkgutil.iter_modules(pkg.__path__) if not m.ispkg}


def _is_kernel_decorator(node: ast.expr) -> bool:
    target = node.func if isinstance(node, ast.Call) else node
    return (isinstance(target, ast.Attribute) and target.attr == "kernel") or (
        isinstance(target, ast.Name) and target.id == "kernel")


@dataclass
class SourceScan:
    factories: list  # top-level functions that define a kernel inside them
    uses_tiles: bool  # calls wp.tile* anywhere (compiled code then depends on block_dim)


def scan_source(path: Path) -> SourceScan:
    tree = ast.parse(path.read_text(), filename=str(path))
    factories = []
    for top in tree.body:
        if isinstance(top, (ast.FunctionDef, ast.AsyncFunctionDef)) and not any(
                _is_kernel_decorator(d) for d in top.decorator_list):
            for node in ast.walk(top):
                if node is not top and isinstance(node, ast.FunctionDef) and any(
                        _is_kernel_decorator(d) for d in node.decorator_list):
                    factories.append(top.name)
                    break
    uses_tiles = any(isinstance(n, ast.Attribute) and n.attr.startswith("tile") and isinstance(n.value, ast.Name)
                     and n.value.id in ("wp", "warp") for n in ast.walk(tree))
    return SourceScan(factories, uses_tiles)


def _icp_block_dim() -> int:
    from . import icp
    return icp._BLOCK_DIM


# block_dim that the library launches a module's tile kernels with (launch_tiled(..., block_dim=)):
# tile code is compiled for one block size, so the AOT build must use the same
BLOCK_DIMS = {f"{PACKAGE}.icp": _icp_block_dim}


def _sparse_tiles_instances() -> list[dict]:
    """The warp_tiles kernels sdt6d_warp.sparse.conv_tiles creates (at the default ConvConfig): implicit_gemm (forward and
    dgrad) and wgrad, for every tile shape its size rules give and every feature dtype it
    accepts (x, w and g share the features' dtype; the accumulator is _accum_dtype of it)."""
    import torch
    import warp as wp

    from .sparse import conv_tiles as F
    from .sparse.conv_config import ConvConfig

    cfg = ConvConfig()
    channels = range(1, 4097)
    tile_ns = sorted({F._tile_size(c) for c in channels})
    tile_ks = sorted({min(cfg.tile_k_max, F._tile_size(c)) for c in channels})
    out = []
    for dtype in (torch.float16, torch.bfloat16, torch.float32, torch.float64):  # sparse_conv's dtypes
        dt = wp.dtype_from_torch(dtype).__name__
        acc = wp.dtype_from_torch(F.accum_dtype(dtype)).__name__
        for factory, second in (("implicit_gemm_kernel", ("w", 3)), ("wgrad_kernel", ("g", 2))):
            for tile_n in tile_ns:
                for tile_k in tile_ks:
                    out.append(dict(factory=factory, factory_args=(cfg.tile_m, tile_n, tile_k, acc),
                                    overload=(("x", 2, dt), (second[0], second[1], dt)),
                                    block_dim=cfg.tile_block_dim,
                                    label=f"{factory.removesuffix('_kernel')}_{cfg.tile_m}x{tile_n}x{tile_k}_{dt}",
                                    size=cfg.tile_m * tile_n * tile_k))
    return out


# modules whose kernels are made at run time: {module: function listing the library's instances}
FACTORIES = {f"{PACKAGE}.sparse_tiles": _sparse_tiles_instances}


@dataclass
class Plan:
    units: list  # [Unit]
    problems: list  # [str]: kernel files the plan cannot cover as they stand
    skipped: list  # [str]: modules with no kernels of their own (only wp.func / structs)


def plan(full: bool = False) -> Plan:
    """Every unit to compile. `full`: every factory instance on every architecture with the
    cuBLASDx tile_matmul the GPU build uses (slow: 40-80 s per instance and architecture on
    one core with a cold cache, 15-20 s with libmathdx's GEMMs in $WARP_CACHE_PATH/lto). Otherwise (CI): every factory instance on sm_86 with tile_matmul's scalar
    fallback (Warp's tile headers have no per-architecture code, so this source is the same on
    every architecture), plus one cuBLASDx build per factory, whose GEMM is generated per
    architecture (float16, the largest tile; sm_86 and sm_120)."""
    import warp as wp

    units, problems, skipped = [], [], []
    for name, path in sorted(kernel_files().items()):
        scan = scan_source(path)
        mod = importlib.import_module(name)
        wmod = wp.get_module(mod.__name__)
        kernels = dict(wmod.kernels)
        bare = [k.key for k in kernels.values() if k.is_generic and not k.overloads]
        if bare:
            problems.append(f"{name}: generic kernels without overloads, which an AOT build skips: "
                            f"{', '.join(bare)}; declare wp.overload for the types the library uses")
        block_dim = BLOCK_DIMS[name]() if name in BLOCK_DIMS else None
        if len(bare) < len(kernels):  # something to compile
            if scan.uses_tiles and name not in BLOCK_DIMS:
                problems.append(f"{name} uses tiles: add the block_dim its kernels are launched with to "
                                "sdt6d_warp._aot.BLOCK_DIMS")
            units.append(Unit(name=name, module=name, block_dim=block_dim, cost=2.0))
        if scan.factories:
            if name not in FACTORIES:
                problems.append(f"{name}: {', '.join(scan.factories)} make(s) kernels at run time; list the "
                                "instances the library creates in sdt6d_warp._aot.FACTORIES")
                continue
            units.extend(_factory_units(name, FACTORIES[name](), full))
        elif not kernels:
            skipped.append(name)
    return Plan(units, problems, skipped)


def _factory_units(module: str, instances: list[dict], full: bool) -> list:
    short = module.rsplit(".", 1)[1]
    units = []
    largest = {}
    for inst in instances:  # the largest tile of each (factory, dtype)
        key = (inst["factory"], inst["overload"])
        if key not in largest or inst["size"] > largest[key]["size"]:
            largest[key] = inst
    for inst in instances:
        common = dict(module=module, block_dim=inst["block_dim"], factory=inst["factory"],
                      factory_args=inst["factory_args"], overload=inst["overload"])
        if full:
            units.append(Unit(name=f"{short}.{inst['label']}", cost=30.0, **common))
        else:
            units.append(Unit(name=f"{short}.{inst['label']}/scalar-gemm", arches=(86,),
                              options=(("enable_mathdx_gemm", False),), cost=1.0, **common))
    if not full:  # one cuBLASDx build per factory: its float16 (tensor core) path at the largest tile
        # the consumer architectures no CI machine runs, in turn: sm_86 for the first factory,
        # sm_120 for the second (sm_90 is built and run on the H100 machine)
        factories = sorted({i["factory"] for i in instances})
        mathdx_arch = {f: (86, 120, 89)[i % 3] for i, f in enumerate(factories)}
        for (factory, overload), inst in sorted(largest.items()):
            if overload[0][2] == "float16" and factory in mathdx_arch:
                units.append(Unit(name=f"{short}.{inst['label']}/cublasdx", module=module,
                                  arches=(mathdx_arch[factory],), block_dim=inst["block_dim"], factory=factory,
                                  factory_args=inst["factory_args"], overload=inst["overload"], cost=50.0))
    return units


# --------------------------------------------------------------------------------------------
# compiling (in worker processes)
# --------------------------------------------------------------------------------------------
_PRISTINE_OPTIONS: dict = {}  # id(Warp module) -> its options before any job changed them


def _warp_module(unit: Unit):
    """The Warp module of `unit`, set up for this job only: a factory kernel is generic and
    shared by every job of its factory and arguments in this process (Warp keeps one module
    per kernel content), so its overloads are reset to the job's one, and every module's
    options to its own plus the job's."""
    import warp as wp

    mod = importlib.import_module(unit.module)
    if unit.factory is None:
        wmod = wp.get_module(mod.__name__)
    else:
        args = [getattr(wp, a) if isinstance(a, str) else a for a in unit.factory_args]
        kernel = getattr(mod, unit.factory)(*args)
        arrays = {1: wp.array, 2: wp.array2d, 3: wp.array3d, 4: wp.array4d}
        kernel.overloads.clear()  # only this worker ever added overloads to it
        wp.overload(kernel, {arg: arrays[ndim](dtype=getattr(wp, dt)) for arg, ndim, dt in unit.overload})
        wmod = kernel.module
    pristine = _PRISTINE_OPTIONS.setdefault(id(wmod), dict(wmod.options))
    options = dict(pristine, **dict(unit.options))
    if unit.block_dim is not None:
        options["block_dim"] = unit.block_dim
    wp.set_module_options(options, module=wmod)  # every key, so no earlier job's value stays; marks it modified
    return wmod


class _NativeLog:
    """Collects what native code writes to fds 1 and 2 (the NVRTC log) while active."""

    def __enter__(self):
        self.file = tempfile.TemporaryFile(mode="w+b")
        self.saved = [os.dup(1), os.dup(2)]
        for fd in (1, 2):
            os.dup2(self.file.fileno(), fd)
        return self

    def __exit__(self, *exc):
        for fd, saved in zip((1, 2), self.saved):
            os.dup2(saved, fd)
            os.close(saved)
        self.file.seek(0)
        self.text = self.file.read().decode(errors="replace")
        self.file.close()


# NVRTC's notes on its automatic precompiled headers
_NOISE = ("precompiled header", "Warning #629-D", "Warning #630-D", "Remark: The warnings can be suppressed")


def _clean_log(text: str, max_lines: int = 60) -> str:
    lines = [ln for ln in text.splitlines() if ln.strip() and not any(n in ln for n in _NOISE)]
    if len(lines) > max_lines:
        lines = lines[:max_lines] + [f"... ({len(lines) - max_lines} more lines)"]
    return "\n".join(lines)


def _init_worker() -> None:
    import warp as wp

    wp.config.quiet = True
    with _NativeLog():  # "no CUDA driver" is expected here
        wp.init()


def compile_job(unit: Unit, arch: int, out_dir: str) -> tuple:
    """(unit name, arch, seconds, error text or None): one compile_aot_module call."""
    import warp as wp

    module_dir = tempfile.mkdtemp(prefix=f"sm{arch}_", dir=out_dir)
    t0 = time.perf_counter()
    error = None
    log = _NativeLog()
    try:
        with log:
            wp.compile_aot_module(_warp_module(unit), arch=arch, module_dir=module_dir, use_ptx=False)
    except Exception as e:  # noqa: BLE001 - every failure is the answer
        error = f"{type(e).__name__}: {e}"
        native = _clean_log(getattr(log, "text", ""))
        if native:
            error += "\n" + native
    return unit.name, arch, time.perf_counter() - t0, error


def default_workers() -> int:
    env = os.environ.get("SDT6D_AOT_WORKERS")
    if env:
        return max(1, int(env))
    try:
        cores = len(os.sched_getaffinity(0))
    except AttributeError:
        cores = os.cpu_count() or 1
    return max(1, min(cores, 16))


def compile_all(units: list, workers: int | None = None, out_dir: str | None = None) -> dict:
    """{(unit name, arch): (seconds, error or None)} for every unit and architecture, compiled
    in `workers` spawned processes, the costliest jobs first."""
    jobs = sorted(((u, a) for u in units for a in u.arches), key=lambda j: -j[0].cost)
    workers = min(workers or default_workers(), max(1, len(jobs)))
    results = {}
    with tempfile.TemporaryDirectory(prefix="sdt6d_aot_", dir=out_dir) as tmp:
        with cf.ProcessPoolExecutor(max_workers=workers, mp_context=multiprocessing.get_context("spawn"),
                                    initializer=_init_worker) as pool:
            futures = {pool.submit(compile_job, u, a, tmp): (u, a) for u, a in jobs}
            for fut in cf.as_completed(futures):
                u, a = futures[fut]
                try:
                    name, arch, seconds, error = fut.result()
                except Exception as e:  # noqa: BLE001 - a worker that died
                    name, arch, seconds, error = u.name, a, 0.0, f"worker failed: {type(e).__name__}: {e}"
                results[(name, arch)] = (seconds, error)
    return results
