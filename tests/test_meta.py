"""The test suite itself: every test can fail.

A test function passes when it returns; one that neither asserts nor expects an exception
passes whatever the code under test computes (short of a crash). Each ``test_*`` function in
``tests/`` must contain an ``assert``, a ``pytest.raises``/``pytest.warns``/``pytest.fail`` (or
``pytest.deprecated_call``), a call of an ``assert_*`` function (``np.testing.assert_allclose``,
a helper of these tests), or a call of one of :data:`ASSERTING_HELPERS`.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

TESTS = Path(__file__).resolve().parent

EXPECTING = {"raises", "warns", "fail", "deprecated_call"}
"""``pytest.<name>`` calls that fail the test unless what they expect happens."""

ASSERTING_HELPERS = {
    # helpers of these tests (each is checked below to assert itself)
    "usage_error", "one_line_error", "run_page", "run_twins", "_cli_evaluates",
    "_step_warns_once_and_falls_back",
    # PettingZoo's and Stable-Baselines3's checkers: they assert (or raise) on every violation
    "api_test", "parallel_api_test", "parallel_seed_test", "check_env",
}
"""Functions that fail when what they check does not hold, by name."""

EXTERNAL_HELPERS = {"api_test", "parallel_api_test", "parallel_seed_test", "check_env"}
"""The :data:`ASSERTING_HELPERS` defined outside ``tests/``."""


def _called_name(call: ast.Call) -> str | None:
    f = call.func
    if isinstance(f, ast.Attribute):
        return f.attr
    if isinstance(f, ast.Name):
        return f.id
    return None


def _checks(fn: ast.AST, helpers: set[str]) -> bool:
    """Whether the body of ``fn`` asserts: an ``assert``, an expecting ``pytest`` call, an
    ``assert_*`` call or a call of one of ``helpers``."""
    for node in ast.walk(fn):
        if isinstance(node, ast.Assert):
            return True
        if isinstance(node, ast.Call):
            name = _called_name(node) or ""
            if name in EXPECTING or name in helpers or name.lstrip("_").startswith("assert"):
                return True
    return False


def _functions() -> dict[Path, list[ast.FunctionDef | ast.AsyncFunctionDef]]:
    out = {}
    for path in sorted(TESTS.glob("*.py")):
        tree = ast.parse(path.read_text(), str(path))
        out[path] = [n for n in ast.walk(tree)
                     if isinstance(n, (ast.FunctionDef, ast.AsyncFunctionDef))]
    return out


FUNCTIONS = _functions()


def test_the_scan_sees_the_tests():
    names = {f.name for fns in FUNCTIONS.values() for f in fns}
    assert "test_every_test_asserts" in names
    assert sum(n.startswith("test_") for n in names) > 500


def test_every_test_asserts():
    bare = [f"{path.name}:{f.lineno}:{f.name}"
            for path, fns in FUNCTIONS.items() for f in fns
            if f.name.startswith("test_") and not _checks(f, ASSERTING_HELPERS)]
    assert not bare, "tests that assert nothing:\n" + "\n".join(bare)


def test_the_asserting_helpers_assert():
    """Each helper of :data:`ASSERTING_HELPERS` and each ``assert_*`` function of ``tests/``
    asserts itself (directly, or through another such helper), and every listed helper of
    ``tests/`` exists."""
    local = ASSERTING_HELPERS - EXTERNAL_HELPERS
    defined = {}
    for path, fns in FUNCTIONS.items():
        for f in fns:
            if f.name in local or f.name.lstrip("_").startswith("assert"):
                defined.setdefault(f.name, []).append((path, f))
    assert local <= set(defined), f"listed but not defined in tests/: {local - set(defined)}"
    bare = [f"{path.name}:{f.lineno}:{name}" for name, defs in defined.items()
            for path, f in defs if not _checks(f, ASSERTING_HELPERS - {name})]
    assert not bare, "asserting helpers that assert nothing:\n" + "\n".join(bare)


def test_the_scan_flags_a_test_without_assertions():
    lenient = ast.parse("def test_x():\n    y = compute()\n    print(y)\n").body[0]
    strict = [ast.parse(src).body[0] for src in (
        "def test_x():\n    assert compute()\n",
        "def test_x():\n    with pytest.raises(ValueError):\n        compute()\n",
        "def test_x():\n    np.testing.assert_array_equal(compute(), 1)\n",
        "def test_x():\n    usage_error(*run())\n",
    )]
    assert not _checks(lenient, ASSERTING_HELPERS)
    assert all(_checks(f, ASSERTING_HELPERS) for f in strict)


@pytest.mark.parametrize("name", sorted(EXTERNAL_HELPERS))
def test_the_external_checkers_are_used(name):
    """An external name of :data:`ASSERTING_HELPERS` that no test calls any more is dropped from
    the list, so that it cannot excuse a new test by accident."""
    calls = {_called_name(n) for fns in FUNCTIONS.values() for f in fns
             if f.name.startswith("test_") for n in ast.walk(f) if isinstance(n, ast.Call)}
    assert name in calls
