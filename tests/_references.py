"""Import of the optional reference implementations (Open3D, spconv) that parity tests compare
against.

Elsewhere (a GPU machine without open3d, a quick local run) a missing reference skips its tests;
under tests/run.sh, which CI runs, SDT6D_REQUIRE_REFERENCES=1 makes it a failure, so that a
parity test can never pass CI by not running.
"""
import importlib
import os

import pytest

REQUIRE_ENV = "SDT6D_REQUIRE_REFERENCES"


def reference(module: str, why: str = ""):
    """The imported `module`; when it cannot be imported, skip, or fail under REQUIRE_ENV=1."""
    try:
        return importlib.import_module(module)
    except ImportError as e:
        message = f"reference {module!r} cannot be imported ({e}){': ' + why if why else ''}"
        if os.environ.get(REQUIRE_ENV, "") not in ("", "0"):
            pytest.fail(f"{message}; {REQUIRE_ENV} is set, so a missing reference fails instead of skipping",
                        pytrace=False)
        pytest.skip(message, allow_module_level=True)
