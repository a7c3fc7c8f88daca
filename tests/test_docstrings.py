"""Every ``>>>`` example in the library runs, and every public name is documented."""

from __future__ import annotations

import doctest
import importlib
import inspect
import pkgutil

import pytest

import manipagents

MODULES = sorted(
    info.name for info in pkgutil.walk_packages(manipagents.__path__, prefix="manipagents.")
)
PACKAGES = ["manipagents"] + sorted(
    info.name
    for info in pkgutil.walk_packages(manipagents.__path__, prefix="manipagents.")
    if info.ispkg
)


def _examples(module_name: str) -> list[doctest.DocTest]:
    module = importlib.import_module(module_name)
    tests = doctest.DocTestFinder(exclude_empty=True).find(module, module_name)
    return [t for t in tests if t.examples]


DOCTESTS = [(name, test) for name in MODULES for test in _examples(name)]


@pytest.mark.parametrize("test", [t for _, t in DOCTESTS], ids=[t.name for _, t in DOCTESTS])
def test_docstring_example_runs(test):
    runner = doctest.DocTestRunner(optionflags=doctest.ELLIPSIS | doctest.NORMALIZE_WHITESPACE)
    result = runner.run(test, out=lambda text: print(text, end=""))
    assert result.failed == 0, f"{result.failed} of {result.attempted} examples failed in {test.name}"


def test_losses_and_modules_have_examples():
    names = {t.name.rsplit(".", 1)[0] for _, t in DOCTESTS} | {t.name for _, t in DOCTESTS}
    import manipagents.losses as losses

    for public in losses.__all__:
        obj = getattr(losses, public)
        if inspect.isclass(obj) and public.endswith("Loss"):
            assert any(n.endswith(f".{public}") for n in names), f"{public} has no >>> example"


@pytest.mark.parametrize("package", PACKAGES)
def test_public_names_are_documented(package):
    module = importlib.import_module(package)
    assert module.__doc__, f"{package} has no module docstring"
    exported = getattr(module, "__all__", None)
    assert exported is not None, f"{package} defines no __all__"
    for name in exported:
        obj = getattr(module, name)
        if inspect.isclass(obj) or inspect.isfunction(obj):
            assert inspect.getdoc(obj), f"{package}.{name} has no docstring"
