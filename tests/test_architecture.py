"""Architecture rules checked on the source: import direction, SDK seams, no unsafe loading."""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

import pytest

PACKAGE = Path(__file__).resolve().parents[1] / "hapticpose"

#: Which project subpackages each subpackage may import (DESIGN.md §2: imports point down only).
ALLOWED = {
    "data": {"data", "errors"},
    "factors": {"factors", "errors"},
    "estimation": {"estimation", "data", "factors", "errors", "parallel"},
    "drivers": {"drivers", "data", "errors", "parallel"},
    "control": {"control", "estimation", "drivers", "data", "factors", "errors", "parallel"},
}
#: Vendor SDKs and the only subpackage folders allowed to import each.
SDK_HOMES = {
    "mujoco": ("drivers/sim",),
    "dynamixel_sdk": ("drivers/dynamixel", "drivers/emulators"),
    "serial": ("drivers/flx", "drivers/emulators", "drivers/dynamixel", "drivers/hardware_hand.py"),
    "gtsam": ("factors", "estimation/smoothers", "estimation/filters"),
    "dask": ("parallel.py",),
    "distributed": ("parallel.py",),
    "joblib": ("parallel.py",),
}


def _modules() -> list[Path]:
    return sorted(p for p in PACKAGE.rglob("*.py") if "__pycache__" not in p.parts)


def _imports(path: Path) -> list[str]:
    tree = ast.parse(path.read_text(), filename=str(path))
    names = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names += [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            names.append(node.module)
    return names


@pytest.mark.parametrize("path", _modules(), ids=lambda p: str(p.relative_to(PACKAGE)))
def test_imports_point_down(path):
    rel = path.relative_to(PACKAGE)
    top = rel.parts[0] if len(rel.parts) > 1 else None
    for name in _imports(path):
        parts = name.split(".")
        if parts[0] == "hapticpose" and top in ALLOWED and len(parts) > 1:
            assert parts[1] in ALLOWED[top], \
                f"{rel} imports {name}: {top} may not import {parts[1]}"
        if parts[0] in SDK_HOMES:
            homes = SDK_HOMES[parts[0]]
            assert any(str(rel).startswith(h) for h in homes), \
                f"{rel} imports {parts[0]}; only {homes} may (vendor SDKs stay behind their seam)"


@pytest.mark.parametrize("path", _modules(), ids=lambda p: str(p.relative_to(PACKAGE)))
def test_nothing_unpickles(path):
    rel = str(path.relative_to(PACKAGE))
    text = path.read_text()
    assert "allow_pickle=True" not in text, rel
    if rel != "data/published.py":
        for pattern in ("pickle.load(", "pickle.loads(", "torch.load(", "joblib.load("):
            assert pattern not in text, f"{rel} uses {pattern}"


def test_core_imports_without_vendor_sdks():
    code = ("import sys, hapticpose.data, hapticpose.drivers, hapticpose.estimation, "
            "hapticpose.control, hapticpose.cli;"
            "print(sorted(m for m in ('mujoco','dynamixel_sdk','serial') if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "[]"


def test_backends_resolve_lazily_from_the_drivers_package():
    code = ("import sys, hapticpose.drivers as d;"
            "before = 'serial' in sys.modules or 'mujoco' in sys.modules;"
            "names = (d.HardwareHand.__name__, d.SimHand.__name__);"
            "print(before, 'mujoco' in sys.modules, *names)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.split() == ["False", "True", "HardwareHand", "SimHand"]
