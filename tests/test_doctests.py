"""Every docstring example in the installed package runs (DESIGN.md section 7)."""

from __future__ import annotations

import doctest
import importlib
import pkgutil

import pytest

import capo_rl


def _modules() -> list[str]:
    names = [capo_rl.__name__]
    for info in pkgutil.walk_packages(capo_rl.__path__, prefix="capo_rl."):
        names.append(info.name)
    return sorted(names)


@pytest.mark.parametrize("name", _modules())
def test_docstring_examples_run(name):
    module = importlib.import_module(name)
    result = doctest.testmod(module, optionflags=doctest.ELLIPSIS | doctest.NORMALIZE_WHITESPACE)
    assert result.failed == 0, f"{result.failed} doctest failure(s) in {name}"


def test_public_modules_document_examples():
    """The optimizer's public modules each carry an Examples block."""
    for name in ("capo_rl.optim", "capo_rl.optim.interior_point", "capo_rl.optim.cg", "capo_rl.optim.result"):
        assert "Examples:" in (importlib.import_module(name).__doc__ or ""), name
