"""The `sdt6d train` sub-command (arguments and run in train/cli.py)."""
from .cli import add_train_arguments as add_arguments  # noqa: F401
from .cli import run_train as run  # noqa: F401
