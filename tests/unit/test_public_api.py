"""The public API: every exported name resolves, and ``import hevmpc`` stays light."""

from __future__ import annotations

import subprocess
import sys

import pytest

import hevmpc


@pytest.mark.parametrize("name", [n for n in hevmpc.__all__ if n != "__version__"])
def test_every_exported_name_resolves_and_has_a_docstring(name):
    value = getattr(hevmpc, name)
    assert value.__doc__, name


def test_unknown_name_is_an_attribute_error():
    with pytest.raises(AttributeError, match="no attribute 'nope'"):
        _ = hevmpc.nope  # type: ignore[attr-defined]


def test_import_hevmpc_loads_neither_casadi_nor_torch():
    code = "import sys, hevmpc; hevmpc.Vehicle; print(sorted({'casadi', 'torch'} & set(sys.modules)))"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "[]"


def test_all_is_the_lazy_table():
    assert set(hevmpc.__all__) == {"__version__", *hevmpc._EXPORTS}
