"""The `sdt6d predict` sub-command (arguments and run in train/cli.py)."""
from .cli import add_predict_arguments as add_arguments  # noqa: F401
from .cli import run_predict as run  # noqa: F401
