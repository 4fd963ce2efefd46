"""Every docstring example in the installed package runs (ARCHITECTURE.md, "Conventions": examples are doctested)."""

from __future__ import annotations

import doctest
import importlib
import pkgutil

import pytest

import capo_rl
import capo_rl.algos
import capo_rl.benchmarks
import capo_rl.envs

SUBPACKAGES = (capo_rl, capo_rl.algos, capo_rl.benchmarks, capo_rl.envs)
"""envs/, algos/ and benchmarks/ install into capo_rl through package_dir: an editable install does
not put them under ``capo_rl.__path__``, so each is walked on its own."""


def _modules() -> list[str]:
    names = {capo_rl.__name__}
    for package in SUBPACKAGES:
        names.add(package.__name__)
        for info in pkgutil.walk_packages(package.__path__, prefix=package.__name__ + "."):
            names.add(info.name)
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
