"""Killing a child process mid-run, for the sweeps' kill-and-resume tests: start a command, SIGKILL it the
moment a file it writes appears (its first saved chunk), and check that the kill is what ended it."""

import os
import signal
import subprocess
import time
from pathlib import Path


def kill_when_written(argv: list, written: Path, *, cwd, env: dict, timeout_s: float) -> None:
    """Run `argv`; SIGKILL it (its whole session) as soon as `written` exists; fail if it ended first, or if
    `written` did not appear within `timeout_s`."""
    process = subprocess.Popen(argv, cwd=cwd, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                               start_new_session=True)
    try:
        deadline = time.monotonic() + timeout_s
        while not written.exists():
            assert process.poll() is None, "the sweep ended before writing a chunk"
            assert time.monotonic() < deadline, f"no chunk file within {timeout_s:.0f} s"
            time.sleep(0.02)
        os.kill(process.pid, signal.SIGKILL)
    finally:
        if process.poll() is None:
            os.kill(process.pid, signal.SIGKILL)
        process.wait()
    assert process.returncode == -signal.SIGKILL
