"""Shared fixtures: run a test in float32 and again in float64 (`jax_enable_x64`), restoring the flag."""

import jax
import pytest


@pytest.fixture(params=[False, True], ids=["float32", "float64"])
def x64(request):
    """The test body runs with `jax_enable_x64` set to the parameter; the previous value is restored."""
    previous = jax.config.jax_enable_x64
    jax.config.update("jax_enable_x64", request.param)
    yield request.param
    jax.config.update("jax_enable_x64", previous)
