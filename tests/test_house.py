"""The house rules of the source tree (``benchmarks/house_checks.py``): short functions, no
import cycles, no private names across modules, every cited document in the repository."""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

import pytest

_PATH = Path(__file__).resolve().parents[1] / "benchmarks" / "house_checks.py"
_SPEC = importlib.util.spec_from_file_location("house_checks", _PATH)
assert _SPEC is not None and _SPEC.loader is not None
house = importlib.util.module_from_spec(_SPEC)
sys.modules["house_checks"] = house
_SPEC.loader.exec_module(house)


@pytest.mark.parametrize("title", list(house.CHECKS))
def test_house_rule(title):
    problems = house.CHECKS[title]()
    assert not problems, f"{title}:\n" + "\n".join(problems)


def test_the_checks_catch_what_they_look_for(tmp_path):
    source = "def f():\n" + "".join(f"    x{i} = {i}\n" for i in range(81)) + "\n    # note\n"
    import ast

    node = ast.parse(source).body[0]
    assert house._code_lines(node, source.splitlines()) == 81
    docstring = 'def g():\n    """Doc.\n\n    More.\n    """\n    return 1\n'
    node = ast.parse(docstring).body[0]
    assert house._code_lines(node, docstring.splitlines()) == 1


def test_public_api_exports_the_types_of_its_signatures():
    import macif

    for name in ("PlotConfig", "MacifParams", "StemIsolation", "StemFrame", "StemResult"):
        assert name in macif.__all__
        assert getattr(macif, name).__name__ == name
