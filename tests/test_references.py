"""The reference importer: a missing reference skips a parity test, except under tests/run.sh
(and so in CI), which sets SDT6D_REQUIRE_REFERENCES=1 and turns the skip into a failure."""
import pytest
from _references import REQUIRE_ENV, reference


def test_missing_reference_skips_by_default(monkeypatch):
    monkeypatch.delenv(REQUIRE_ENV, raising=False)
    with pytest.raises(pytest.skip.Exception, match="no_such_reference_module"):
        reference("no_such_reference_module")


def test_missing_reference_fails_when_required(monkeypatch):
    monkeypatch.setenv(REQUIRE_ENV, "1")
    with pytest.raises(pytest.fail.Exception, match=f"no_such_reference_module.*{REQUIRE_ENV} is set"):
        reference("no_such_reference_module")


def test_present_module_is_returned(monkeypatch):
    monkeypatch.setenv(REQUIRE_ENV, "1")
    assert reference("json").dumps([1]) == "[1]"


def test_run_sh_requires_the_references():
    # CI runs .ci/run -> bash tests/run.sh; the variable must be set there
    from pathlib import Path

    run_sh = (Path(__file__).parent / "run.sh").read_text()
    assert f"export {REQUIRE_ENV}=1" in run_sh
