"""Fast per-sample numerics of the numpy port: the helpers `hardware/shield_np.py`, `hardware/energy_np.py`
and `hardware/admittance_np.py` share, and the per-(config, dtype) constant cache.

Owns `where`/`where_axes` (selects that pick a branch on one sample instead of allocating), `column` (a
per-sample scalar that broadcasts against per-axis values), `cast`, `logical_not`, `minimum`/`maximum`,
`axis_value`, `finite`, `all_axes`, `dot`, `bit`/`mask` (trace bit masks), and `constants(config, dtype)`
(`Constants`: the config's numbers as read-only arrays and numpy scalars, built once). Every helper gives
the value its plain numpy (and JAX) counterpart gives; they exist because one 250 Hz sample on the robot
must stay far below its 4 ms period. No JAX, no I/O.
"""

from __future__ import annotations

import math

import numpy as np

from paco_jax.config import ShieldConfig

_INF = math.inf
_BOOLS = (bool, np.bool_)
_FLOATS = (np.float32, np.float64)
_TRUE, _FALSE = np.True_, np.False_
_ZERO32 = np.int32(0)


class Constants:
    """The config's numbers in one dtype: read-only (6,) arrays and numpy scalars, built once."""

    _AXES = ("mass_min", "mass_max", "damping_min", "damping_max", "stiffness_min", "stiffness_max",
             "position_limit", "velocity_limit", "position_pad", "velocity_pad", "recovery_mass",
             "recovery_damping", "recovery_stiffness", "hold_mass", "hold_damping", "hold_stiffness")
    _SCALARS = ("service_timeout_s", "stale_proposal_s", "stale_wrench_s", "stale_command_s", "stale_state_s",
                "max_target_offset_m",
                "d_margin", "tank_min", "tank_max", "alpha", "soft_lateral_force_n", "hard_lateral_force_n",
                "soft_torque_nm", "hard_torque_nm", "lateral_impulse_ns", "torque_impulse_nms",
                "impact_rate_n_per_s", "impulse_window_s", "recovery_rate", "hold_rate", "dt_s")

    def __init__(self, config: ShieldConfig, dtype):
        scalar = dtype.type
        for name in self._AXES:
            value = np.asarray(getattr(config, name), dtype)
            value.flags.writeable = False
            setattr(self, name, value)
        for name in self._SCALARS:
            setattr(self, name, scalar(getattr(config, name)))
        self.dtype = dtype
        self.zero, self.one, self.inf = scalar(0), scalar(1), scalar(np.inf)
        self.eps = scalar(np.finfo(dtype).eps)
        self.gate_off = np.bool_(not config.enable_gate)
        self.two_d_margin = 2 * self.d_margin  # as JAX: 2 * _const(d_margin)
        self.zeros6 = np.zeros(6, dtype)
        self.zeros6.flags.writeable = False
        self.scale_table = read_only((1.0, config.soft_velocity_scale, config.impact_velocity_scale,
                                   config.retreat_velocity_scale, 0.0, 0.0), dtype)
        self.dwell_table = read_only((0.0, config.soft_dwell_s, config.impact_dwell_s, config.retreat_dwell_s,
                                   0.0, 0.0), dtype)


def read_only(values, dtype):
    table = np.asarray(values, dtype)
    table.flags.writeable = False
    return table


_CONSTANTS: dict = {}  # (id(config), dtype) -> (config, dtype, Constants); the entry keeps its config alive
_LAST = [(None, None, None)]  # the entry used last: one robot loop asks for the same one every sample


def constants(config: ShieldConfig, dtype) -> Constants:
    """Per-(config, dtype) constants. Keyed on identity (hashing the frozen config costs ~3 us a call)."""
    entry = _LAST[0]
    if entry[0] is config and entry[1] is dtype:
        return entry[2]
    key = (id(config), dtype)
    entry = _CONSTANTS.get(key)
    if entry is None or entry[0] is not config:
        if len(_CONSTANTS) >= 64:
            _CONSTANTS.clear()
        entry = _CONSTANTS[key] = (config, dtype, Constants(config, np.dtype(dtype)))
    _LAST[0] = entry
    return entry[2]


def where(condition, on_true, on_false):
    """`np.where` for a per-sample value; on one sample (a bool) it picks a branch without allocating."""
    kind = type(condition)
    if kind is np.bool_ or kind is bool:
        return on_true if condition else on_false
    return np.where(condition, on_true, on_false)


def where_axes(condition, on_true, on_false):
    """`np.where` of per-axis values under a per-sample condition (the condition gains the axis)."""
    if type(condition) in _BOOLS:
        return on_true if condition else on_false
    return np.where(np.asarray(condition)[..., None], on_true, on_false)




def column(value):
    """A per-sample scalar that broadcasts against per-axis values: a batch (...) becomes (..., 1)."""
    if isinstance(value, np.ndarray) and value.ndim:
        return value[..., None]
    return value


def cast(value, dtype):
    """`jnp.asarray(value, dtype)`, a numpy scalar for one sample (no copy when it already is one)."""
    return value if type(value) is dtype.type else np.asarray(value, dtype)[()]


def logical_not(condition):
    """Logical not, also right for a Python bool (where `~True == -2`); xor with np.True_ is the fast one."""
    return condition ^ _TRUE


def minimum(a, b):
    """`np.minimum` of per-sample values (NaN wins, a tie gives b); on two float scalars without a ufunc."""
    if type(a) in _FLOATS and type(b) is type(a):
        return a if a < b or a != a else b
    return np.minimum(a, b)


def maximum(a, b):
    """`np.maximum` of per-sample values, as `_minimum`."""
    if type(a) in _FLOATS and type(b) is type(a):
        return a if a > b or a != a else b
    return np.maximum(a, b)


def axis_value(values, index):
    """values[..., index]; on one sample a numpy scalar (fast scalar math) rather than a 0-d array."""
    return values[..., index][()]


def is_finite(value):
    """`np.isfinite` of a per-sample scalar: |x| < inf is False exactly for NaN and +-inf."""
    return abs(value) < _INF


def all_axes(values):
    """all(values, axis=-1); on one sample `np.count_nonzero` is the fastest reduction numpy has."""
    if values.ndim == 1:
        return _TRUE if np.count_nonzero(values) == values.shape[0] else _FALSE
    return np.logical_and.reduce(values, axis=-1)


def dot(a, b):
    """sum(a * b, axis=-1) in one call (`np.vecdot`; a sum's order is unspecified in XLA as well).

    On one sample `np.dot`, which is faster and runs the same inner product (the dtype's `dotfunc`) in the
    same order, so the two agree bit for bit.
    """
    if a.ndim == 1 and b.ndim == 1:
        return np.dot(a, b)
    return np.vecdot(a, b)




def flag_bit(condition, flag):
    """`where(condition, int32(flag), 0)` for an int32 `flag` from `_EVENT` / `_REASON`."""
    kind = type(condition)
    if kind is np.bool_ or kind is bool:
        return flag if condition else _ZERO32
    return np.where(condition, flag, _ZERO32)


def bit_mask(*bits):
    """The OR of `flag_bit(condition, flag)` over (condition, flag) pairs, one Python loop instead of a call a bit."""
    total = _ZERO32
    for condition, flag in bits:
        kind = type(condition)
        if kind is np.bool_ or kind is bool:
            if condition:
                total = total | flag
        else:
            total = total | np.where(condition, flag, _ZERO32)
    return total
