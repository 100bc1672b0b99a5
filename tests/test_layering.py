"""Imports go one way: core ← drivers ← slcapture (DESIGN.md). Checked on the source, so a
lazy import inside a function counts as much as one at the top of a module."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parent.parent
FORBIDDEN = {"core": {"drivers", "slcapture"}, "drivers": {"slcapture"}}


def _imported_packages(path: Path) -> set[str]:
    tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
    found: set[str] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            found.update(alias.name.split(".")[0] for alias in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            found.add(node.module.split(".")[0])
    return found


@pytest.mark.parametrize("package", sorted(FORBIDDEN))
def test_imports_go_one_way(package):
    offenders = {
        str(path.relative_to(REPO)): sorted(_imported_packages(path) & FORBIDDEN[package])
        for path in sorted((REPO / package).rglob("*.py"))
    }
    offenders = {k: v for k, v in offenders.items() if v}
    assert not offenders, f"{package} must not import {sorted(FORBIDDEN[package])}: {offenders}"


def test_core_touches_no_devices_threads_or_sockets():
    banned = {"threading", "socket", "subprocess", "usb", "openni", "ctypes"}
    allowed = {"core/_memory.py": {"ctypes"}}  # glibc allocator tuning, no device access
    offenders = {}
    for path in sorted((REPO / "core").rglob("*.py")):
        rel = str(path.relative_to(REPO))
        bad = (_imported_packages(path) & banned) - allowed.get(rel, set())
        if bad:
            offenders[rel] = sorted(bad)
    assert not offenders, offenders
