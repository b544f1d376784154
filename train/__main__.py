"""python -m sdt6d_warp.train --config FILE ...: the same as `sdt6d train` (torchrun starts this)."""
import sys

from sdt6d_warp.commands import main

sys.exit(main(["train", *sys.argv[1:]]))
