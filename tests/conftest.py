"""Shared fixtures (float32 and float64 runs of a test) and the no-silent-skips rule of the test suite."""

import jax
import pytest


@pytest.fixture(params=[False, True], ids=["float32", "float64"])
def x64(request):
    """The test body runs with `jax_enable_x64` set to the parameter; the previous value is restored."""
    previous = jax.config.jax_enable_x64
    jax.config.update("jax_enable_x64", request.param)
    yield request.param
    jax.config.update("jax_enable_x64", previous)


# ------------------------------------------------------------------------------------------ no silent skips
#
# The CI command installs every optional dependency the tests use (the dev extra), so a test that skips there
# hides a broken install or a broken test. Only the tests below may skip, each for a reason that a CI machine
# really lacks (a display or a GPU). Any other skip fails the run, and every skip is written to the file named
# by PACO_SKIP_REPORT (`.ci/run` sets it and checks the file after the README's test command).
ALLOWED_SKIPS = {
    "tests/test_recording.py::test_egl_renders_overview_frames_at_10_hz_where_egl_exists": "needs an EGL display",
    "tests/test_camera.py::test_mujoco_gl_renderer_shows_the_same_segmentation_and_depth_where_egl_exists":
        "needs an EGL display (MuJoCo's GL renderer)",
    # -m gpu only (deselected by the CI command): on a machine whose JAX sees no accelerator it says so
    "tests/test_shield_contract.py::test_theorem_1_holds_on_1e8_samples_on_the_accelerator": "needs a GPU",
    # the non-loopback bind is tested inside an unprivileged user + network namespace, which some CI containers
    # forbid (the loopback token tests in the same file run everywhere)
    "tests/test_proposal_service.py::test_a_non_loopback_bind_in_a_private_network_namespace_needs_the_token":
        "needs unprivileged network namespaces (unshare -rn)",
}
_SKIPS: list = []


@pytest.fixture
def one_torch_thread():
    """One torch thread for the test: its tensors are tiny, and on a shared 2-core machine two OpenMP threads
    spin against the other jobs."""
    import torch

    previous = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(previous)


def _allowed(nodeid: str) -> bool:
    return nodeid.split("[")[0] in ALLOWED_SKIPS


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_makereport(item, call):
    """Turn an unlisted skip into a failure naming the test and the reason it gave."""
    outcome = yield
    report = outcome.get_result()
    if report.skipped and not hasattr(report, "wasxfail"):
        reason = str(report.longrepr[-1]) if isinstance(report.longrepr, tuple) else str(report.longrepr)
        _SKIPS.append({"test": item.nodeid, "reason": reason, "allowed": _allowed(item.nodeid)})
        if not _allowed(item.nodeid):
            report.outcome = "failed"
            report.longrepr = (f"{item.nodeid} skipped ({reason}); only {sorted(ALLOWED_SKIPS)} may skip "
                               "(tests/conftest.py: ALLOWED_SKIPS)")


def pytest_collectreport(report):
    """A module that skips at collection (an importorskip) fails the run as well."""
    if report.skipped:
        reason = str(report.longrepr[-1]) if isinstance(report.longrepr, tuple) else str(report.longrepr)
        _SKIPS.append({"test": report.nodeid, "reason": reason, "allowed": False})
        report.outcome = "failed"


def pytest_sessionfinish(session, exitstatus):
    import json
    import os

    path = os.environ.get("PACO_SKIP_REPORT")
    if path:
        with open(path, "w") as handle:
            json.dump(_SKIPS, handle, indent=1)
