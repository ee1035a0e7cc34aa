"""The package boundaries of ARCHITECTURE.md: what a controller, estimator or policy calls never pulls in the
simulator or the world, so the same code drives a real hand."""

from __future__ import annotations

import subprocess
import sys

import pytest

FORBIDDEN = ("kinesoft.sim", "kinesoft.world", "kinesoft.devices.virtual", "kinesoft.tasks")


@pytest.mark.parametrize("package", ["kinesoft.sensing", "kinesoft.shape", "kinesoft.align", "kinesoft.control",
                                     "kinesoft.policy", "kinesoft.devices"])
def test_package_does_not_import_the_simulator_or_the_world(package):
    skip = ("kinesoft.devices.virtual", "kinesoft.devices.emulators")  # the simulator's stand-ins themselves
    code = (f"import sys, importlib, pkgutil; pkg = importlib.import_module({package!r}); "
            "[importlib.import_module(m.name) for m in pkgutil.walk_packages(getattr(pkg, '__path__', []), "
            f"{package!r} + '.') if not m.name.startswith({skip!r})]; "
            f"bad = sorted(m for m in sys.modules if m.startswith({FORBIDDEN!r})); print(bad)")
    out = subprocess.run([sys.executable, "-c", code], check=True, capture_output=True, text=True).stdout.strip()
    assert out == "[]", f"{package} imports {out}"
