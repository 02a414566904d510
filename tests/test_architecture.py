"""Architecture rules checked on the source: import direction, SDK seams, no unsafe loading."""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

import pytest

PACKAGE = Path(__file__).resolve().parents[1] / "hapticpose"

#: Which project subpackages each subpackage may import (imports point down only; errors.py and
#: provenance.py are leaves every floor may use).
ALLOWED = {
    "data": {"data", "errors", "provenance"},
    "factors": {"factors", "errors", "provenance", "parallel"},
    "estimation": {"estimation", "data", "factors", "errors", "provenance", "parallel"},
    "drivers": {"drivers", "data", "errors", "provenance", "parallel"},
    "control": {"control", "estimation", "drivers", "data", "factors", "errors", "provenance",
                "parallel"},
}
#: Vendor SDKs and the only subpackage folders allowed to import each.
SDK_HOMES = {
    "mujoco": ("drivers/sim",),
    "dynamixel_sdk": ("drivers/dynamixel", "drivers/emulators"),
    "serial": ("drivers/flx", "drivers/emulators", "drivers/dynamixel", "drivers/hardware_hand.py"),
    "gtsam": ("factors", "estimation/smoothers", "estimation/filters"),
    "mcap": ("data/mcap_bag.py",),
    "mcap_ros2": ("data/mcap_bag.py",),
    "rosbags": ("data/mcap_bag.py",),
    "rerun": ("viz/rerun_view.py",),
    "gymnasium": ("gym.py",),
    "dask": ("parallel.py",),
    "distributed": ("parallel.py",),
    "joblib": ("parallel.py",),
}
#: Top-level modules that join the floors for users (they may import any floor); no floor, and
#: no other top-level module but the CLI, may import them.
TOP_LEVEL = ("hapticpose.gym", "hapticpose.export", "hapticpose.viz")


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
def test_top_level_modules_sit_above_the_floors(path):
    rel = path.relative_to(PACKAGE)
    if rel.parts[0] in ("_cli", "cli.py") or str(rel) in ("gym.py", "export.py") \
            or rel.parts[0] == "viz":
        return
    for name in _imports(path):
        assert not any(name == t or name.startswith(t + ".") for t in TOP_LEVEL), \
            f"{rel} imports {name}: the interop modules sit above every floor"


def test_viz_imports_only_the_data_layer():
    for path in (PACKAGE / "viz").rglob("*.py"):
        for name in _imports(path):
            parts = name.split(".")
            if parts[0] == "hapticpose" and len(parts) > 1:
                assert parts[1] in ("viz", "data", "errors"), f"{path.name} imports {name}"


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
            "print(sorted(m for m in ('mujoco','dynamixel_sdk','serial','gymnasium','mcap',"
            "'mcap_ros2','rerun') if m in sys.modules))")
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
