"""Files that ship inside the package: the pretrained checkpoint the demo and the accuracy suite
use when no other is named (see sdt6d_warp/pretrained/README.md for how it was trained)."""
from __future__ import annotations

from pathlib import Path

PRETRAINED_DIR = Path(__file__).resolve().parent / "pretrained"
PRETRAINED = PRETRAINED_DIR / "demo.pt"
