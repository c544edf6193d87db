"""The packages import each other in one direction only: paco_jax at the bottom, envs over it, proposals and
hardware side by side over those, experiments on top; the robot side imports only paco_jax's JAX-free
modules; no module imports a private name from another; imports sit at the top of modules except where a
reason is allowed (an optional extra, or JAX after the CLI has chosen the device)."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("paco_jax", "envs", "proposals", "hardware", "experiments")
ALLOWED = {
    "paco_jax": {"paco_jax"},
    "envs": {"paco_jax", "envs"},
    "proposals": {"paco_jax", "envs", "proposals"},
    "hardware": {"paco_jax", "hardware", "envs.scene"},
    "experiments": set(PACKAGES),
}
JAX_FREE_PACO_JAX = {"paco_jax", "paco_jax.config", "paco_jax.types", "paco_jax.constants", "paco_jax.observation",
                     "paco_jax.reporting", "paco_jax.audit"}
# Modules allowed to import inside functions, and why: an optional extra (mujoco, pyaubo_sdk, pyserial,
# rerun, torch, pyrealsense2, websockets) or JAX that must start only after the command line chose the device.
LAZY_IMPORTS_ALLOWED = {"experiments/cli/__init__.py", "experiments/cli/robot.py", "experiments/view_trial.py",
                        "hardware/robot_runs.py", "hardware/twin.py",
                        # `paco robot camera`: each subcommand loads only what it needs of the hardware extra
                        # (pyrealsense2 via hardware.realsense, OpenCV via hardware.camera_calibration, PyAV via
                        # hardware.video), so `list` works where OpenCV is broken and `--help` needs none of them
                        "hardware/camera_cli.py",
                        # the twin's cameras render with the environment's JAX camera, imported when a rig is built
                        "hardware/twin_cameras.py",
                        # `paco figures` imports JAX only after --device is applied, and matplotlib per figure
                        "experiments/figures.py"}
# Modules of the robot side that may import an envs module other than envs.scene, inside functions only: the
# twin may use JAX lazily (the robot's own path never reaches these imports; tests/test_hardware_imports.py).
LAZY_ENVS_ALLOWED = {"hardware/twin_cameras.py": {"envs.camera"}}


def modules():
    for package in PACKAGES:
        for path in sorted((ROOT / package).rglob("*.py")):
            yield package, path


def imported(tree):
    """(module name, imported names, at top level) for every import of the project's packages."""
    top = {id(node) for node in tree.body}
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            if node.module.split(".")[0] in PACKAGES:
                yield node.module, [alias.name for alias in node.names], id(node) in top
        elif isinstance(node, ast.Import):
            for alias in node.names:
                if alias.name.split(".")[0] in PACKAGES:
                    yield alias.name, [], id(node) in top


@pytest.mark.parametrize("package, path", list(modules()), ids=lambda v: str(v.relative_to(ROOT)) if isinstance(v, Path) else v)
def test_every_import_goes_down_and_names_nothing_private(package, path):
    tree = ast.parse(path.read_text())
    relative = str(path.relative_to(ROOT))
    for module, names, at_top in imported(tree):
        allowed = ALLOWED[package]
        if module in LAZY_ENVS_ALLOWED.get(relative, ()):
            assert not at_top, f"{relative} imports {module} at the top (JAX only when a twin camera is built)"
            continue
        assert module.split(".")[0] in allowed or module in allowed or any(
            module.startswith(a + ".") for a in allowed if "." in a), f"{relative} imports {module}"
        if package == "hardware" and module.startswith("paco_jax"):
            assert module in JAX_FREE_PACO_JAX, f"{relative} imports the JAX module {module} (the robot runs no JAX)"
        private = [name for name in names if name.startswith("_") and name != "__future__"]
        assert not private, f"{relative} imports private names {private} from {module}"
        if relative not in LAZY_IMPORTS_ALLOWED and not relative.endswith("__init__.py"):
            assert at_top, f"{relative} imports {module} inside a function"
