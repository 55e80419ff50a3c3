"""What is special about a method is in its registry entry; the registry has no import circle."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

from station.odometry import registry
from station.odometry.calibrated import fit as fit_calibrated
from station.odometry.registry import METHODS, Method, fitted_method, needs_fit

ODOMETRY = Path(__file__).resolve().parents[1] / "station" / "odometry"


def _imports(path: Path) -> set[str]:
    """Every module ``path`` imports, at the top or inside a function."""
    found: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.ImportFrom) and node.module:
            found.add(node.module)
        elif isinstance(node, ast.Import):
            found.update(a.name for a in node.names)
    return found


@pytest.mark.parametrize("module", ["registry.py", "slam_methods.py"])
def test_no_import_of_the_methods_table(module: str) -> None:
    assert "station.odometry.methods" not in _imports(ODOMETRY / module)


def test_the_fitted_method_is_the_one_whose_entry_has_a_fit() -> None:
    method, fit = fitted_method()
    assert method.name == "calibrated" and fit is fit_calibrated
    assert [m.name for m in METHODS.values() if m.fit is not None] == ["calibrated"]
    assert needs_fit(["rotary", "calibrated"]) and not needs_fit(["rotary", "icp"])


def test_a_new_method_with_a_fit_is_special_by_its_entry_alone(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    rotary = METHODS["rotary"]
    fitted = Method("fitted-rotary", "rotary, fitted", rotary.params, rotary.fn, fit=len)
    monkeypatch.setitem(registry.METHODS, fitted.name, fitted)
    assert needs_fit(["rotary", "fitted-rotary"])
    with pytest.raises(ValueError):  # two fitted methods: the one calibration cannot say whose
        fitted_method()
