"""The camera side of the robot runtime imports no JAX (the robot PC runs it), like the rest of `hardware`."""

import pathlib
import subprocess
import sys

ROOT = pathlib.Path(__file__).resolve().parents[1]

PROBE = """
import sys
import hardware.cameras, hardware.camera_clock, hardware.realsense, hardware.realsense_software
import hardware.video, hardware.vision_client, hardware.camera_calibration, hardware.camera_cli, hardware.trial_view
hardware.realsense.import_sdk()
print(sorted(name for name in sys.modules if name == "jax" or name.startswith(("jax.", "jaxlib"))))
"""


def test_camera_modules_import_no_jax():
    result = subprocess.run([sys.executable, "-c", PROBE], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert result.returncode == 0, result.stderr
    assert result.stdout.strip() == "[]", f"JAX modules pulled in: {result.stdout.strip()}"
