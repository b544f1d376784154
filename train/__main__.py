"""python -m sdt6d_warp.train --config FILE ...: the same as `sdt6d train`."""
import sys

from .cli import main

sys.exit(main())
