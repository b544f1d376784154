"""The sparse convolution's algorithm choice and tuning, as one explicit, validated object.

functional.sparse_conv reads `CONV_CONFIG` (one per process): which algorithm runs when a call
passes algo=None, and the sizes that shape each algorithm's work (chunk bytes of the CPU offset
loop and of im2col, the warp_tiles tile shape). Results never depend on them beyond float
rounding order; speed does. Change them with `configure(...)` (for the process) or, scoped, with
`with configured(...):`, which is what benchmarks and tests do instead of overwriting module
globals.
"""
from __future__ import annotations

import contextlib
import dataclasses
from dataclasses import dataclass, field

ALGORITHMS = ("gather_mm", "offset_loop", "im2col", "warp_tiles")


@dataclass
class ConvConfig:
    # algorithm for algo=None, per device type
    default_algo: dict = field(default_factory=lambda: {"cpu": "offset_loop", "cuda": "gather_mm"})
    # rows of an im2col chunk are capped so one chunk stays near this many bytes
    im2col_chunk_bytes: int = 1 << 27
    # the pair buffers of one gather_mm call (gathered rows and products) stay under this many
    # bytes: the pair list runs in pieces (conv_gather_mm.py), with the same results
    gather_mm_workspace_bytes: int = 1 << 29
    # output rows of one offset_loop chunk on the CPU: about this many bytes of rows (a chunk's
    # outputs, inputs and buffers fit the L2 cache together), and no fewer rows than the minimum
    # (host cost per piece)
    cpu_chunk_bytes: int = 1 << 19
    cpu_chunk_min_rows: int = 256
    # warp_tiles kernel shape: output rows per thread block, threads per block, the largest
    # input-channel step per tile product, and the thread blocks the wgrad kernel aims for (by
    # splitting the row tiles)
    tile_m: int = 64
    tile_block_dim: int = 128
    tile_k_max: int = 32
    tile_wgrad_blocks: int = 512

    def validate(self) -> "ConvConfig":
        for device_type, algo in self.default_algo.items():
            if device_type not in ("cpu", "cuda") or algo not in ALGORITHMS:
                raise ValueError(f"default_algo must map 'cpu' / 'cuda' to one of {ALGORITHMS}, got "
                                 f"{device_type!r}: {algo!r}")
        for f in dataclasses.fields(self):
            if f.name != "default_algo":
                value = getattr(self, f.name)
                if not isinstance(value, int) or isinstance(value, bool) or value <= 0:
                    raise ValueError(f"{f.name} must be a positive int, got {value!r}")
        if self.tile_k_max not in (16, 32, 64):
            raise ValueError(f"tile_k_max must be 16, 32 or 64 (the tile kernel's channel steps), "
                             f"got {self.tile_k_max}")
        return self


CONV_CONFIG = ConvConfig()


def configure(**changes) -> ConvConfig:
    """Set fields of CONV_CONFIG for the rest of the process (validated; nothing changes when a
    value is bad). Returns it."""
    global CONV_CONFIG
    unknown = set(changes) - {f.name for f in dataclasses.fields(ConvConfig)}
    if unknown:
        raise ValueError(f"unknown ConvConfig fields {sorted(unknown)}")
    new = dataclasses.replace(CONV_CONFIG, **changes)
    if "default_algo" in changes:
        new.default_algo = {**CONV_CONFIG.default_algo, **changes["default_algo"]}
    else:
        new.default_algo = dict(CONV_CONFIG.default_algo)
    CONV_CONFIG = new.validate()
    return CONV_CONFIG


@contextlib.contextmanager
def configured(**changes):
    """CONV_CONFIG with `changes` inside the block, restored after it."""
    global CONV_CONFIG
    saved = CONV_CONFIG
    try:
        yield configure(**changes)
    finally:
        CONV_CONFIG = saved


def current() -> ConvConfig:
    return CONV_CONFIG
