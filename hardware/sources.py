"""Proposal sources for the robot loop: the proposal clients, the three Table 4 methods as services, a registry.

Owns how a reply becomes a `paco_jax.types.Proposal`
(`proposal_from_reply`: whatever arrives is delivered as it is, stamped; a reply that is not a proposal at
all becomes one with a NaN schedule, so the gate rejects it as non-finite), the two clients (`AsyncClient`:
a background thread, the robot's; `LockstepClient`: the same contract on the loop's simulated clock, for
fast twin runs), the services of the three methods of Table 4 (`oracle_service`, `nonsemantic_service`,
`energy_tank_service`), the energy-tank baseline's own controller (`EnergyTankState`,
`energy_tank_step`) and `METHODS`, the registry by name. numpy only, no JAX. What a service sees is
`paco_jax.observation.Observation` with numpy values, the same type the simulator's sources see; its `truth`
is None unless the method is `privileged` (the loop enforces it).

A service is any callable `service(observation) -> dict` with keys `binding`, `stage`, `recovery_cue`,
`target_offset` (optional: 3 numbers, m, the bound port's correction of its nominal position; zeros if absent),
`mass`, `damping`, `stiffness` (6 numbers each), and optionally `context_id`, `binding_valid`. It may be
slow, raise, hang, or return garbage: the client never blocks the loop (one call in flight, the newest
observation wins, `take` only swaps a reference under a lock), and the gate judges the result with the
service timeout (0.20 s, issue to receipt) and the stale limit (0.30 s) of `paco_jax.config.ShieldConfig`.

The three methods (all go through the same client, so their proposals are stamped and recorded alike):

* ``oracle``: the oracle script (privileged: it reads the task's truth): stage-scheduled compliance bound to
  the instructed port. APPROACH tracks (moderately stiff), ALIGN is compliant, INSERT uses the compliance
  regime the part's material needs (`paco_jax.constants.REGIME_SCHEDULES`), the target follows the fixture's
  motion, and a recovery cue is raised when the lateral contact force nears the part's admissible force.
  Not a vision-language model: an upper bound (`proposals.oracle` is its JAX twin).
* ``nonsemantic``: the same shield with one task-agnostic schedule for every stage and no language: the
  binding is the believed port nearest the TCP (geometry only), never the instruction.
* ``energy-tank``: a classical variable-impedance controller: stiffness falls with the measured contact
  force (stiff in free space, soft in contact), damping follows for a fixed damping ratio, and every
  increase of stored energy is paid from an energy tank (`energy_tank_step`) that damping refills; it binds
  the workcell program's port (or the nearest believed port), it has no language. In the
  loop it bypasses the PaCo gate, projection, tank and governor actions (see `hardware.loop`): its schedule
  is only clipped into the parameter box (the actuator limits any controller has), and the governor runs as a
  monitor with the same thresholds, its hard-threshold stop and its stale/non-finite hold kept as the
  workcell's safety rules.
"""

from __future__ import annotations

import dataclasses
import math
import threading
import time
from typing import Callable, Mapping, NamedTuple, Optional, Sequence, Union

import numpy as np

from hardware.energy_np import clip_to_box
from hardware.shield_np import missing_proposal
from paco_jax.config import ShieldConfig
from paco_jax.constants import (ENERGY_TANK_DAMPING_RATIO, ENERGY_TANK_FORCE_SCALE_N, ENERGY_TANK_FREE_STIFFNESS,
                                ENERGY_TANK_MASS, MATERIAL_REGIME, NONSEMANTIC_SCHEDULE, ORACLE_SCHEDULES,
                                POLICY_PERIOD_S, RECOVERY_CUE_FRACTION, REGIME_SCHEDULES, SERVICE_LATENCY_S, TASK_REGIMES,
                                SOURCE_IDS, Stage)
from paco_jax.observation import Observation
from paco_jax.types import Proposal, Schedule

# --------------------------------------------------------------------------------------- replies -> proposals

_REPLY_KEYS = ("binding", "stage", "recovery_cue", "mass", "damping", "stiffness")


def _axes6(value) -> np.ndarray:
    array = np.asarray(value, dtype=np.float64)
    if array.shape != (6,):
        raise ValueError(f"expected 6 numbers, got shape {array.shape}")
    return array


def _integer(value) -> int:
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, np.integer)):
        raise ValueError(f"expected an integer, got {value!r}")
    if not -(2 ** 31) <= int(value) < 2 ** 31:
        raise ValueError(f"integer {value} does not fit int32")
    return int(value)


def proposal_from_reply(reply, *, issued_s: float, received_s: float, source_id: int, context_id: int) -> Proposal:
    """The reply as a `Proposal` stamped with `issued_s` / `received_s`. A reply that cannot be read as one
    (not a mapping, a key missing, a wrong shape, a non-number) becomes a present proposal with a NaN schedule,
    binding -1 and stage -1: the gate rejects it (NONFINITE, BINDING, CONTEXT) and the trace shows it arrived.
    A readable one is passed on as it is, NaN, inf, negative or huge values included: judging it is the gate's job."""
    f64, i32 = np.float64, np.int32
    try:
        if not isinstance(reply, Mapping):
            raise ValueError(f"reply is a {type(reply).__name__}, not a mapping")
        missing = [key for key in _REPLY_KEYS if key not in reply]
        if missing:
            raise ValueError(f"reply lacks {missing}")
        theta = Schedule(_axes6(reply["mass"]), _axes6(reply["damping"]), _axes6(reply["stiffness"]))
        binding, stage = _integer(reply["binding"]), _integer(reply["stage"])
        reply_context = _integer(reply.get("context_id", context_id))
        binding_valid = bool(reply.get("binding_valid", True))
        recovery_cue = bool(reply["recovery_cue"])
        target_offset = np.asarray(reply.get("target_offset", (0.0, 0.0, 0.0)), dtype=np.float64)
        if target_offset.shape != (3,):
            raise ValueError(f"target_offset must be 3 numbers, got shape {target_offset.shape}")
    except (ValueError, TypeError, OverflowError):
        nan6 = np.full(6, np.nan)
        return Proposal(present=np.True_, binding=i32(-1), target_offset=np.full(3, np.nan), stage=i32(-1),
                        recovery_cue=np.False_,
                        theta=Schedule(nan6, nan6.copy(), nan6.copy()), issued_s=f64(issued_s),
                        received_s=f64(received_s), context_id=i32(context_id), binding_valid=np.False_,
                        source_id=i32(source_id))
    return Proposal(present=np.True_, binding=i32(binding), target_offset=target_offset, stage=i32(stage),
                    recovery_cue=np.bool_(recovery_cue),
                    theta=theta, issued_s=f64(issued_s), received_s=f64(received_s), context_id=i32(reply_context),
                    binding_valid=np.bool_(binding_valid), source_id=i32(source_id))


# ------------------------------------------------------------------------------------------------ clients

class AsyncClient:
    """The VLA client of the robot: a background thread calls `service` on the newest submitted
    observation at most once per `period_s` (one call in flight), and stamps each reply with the
    observation's time (issued) and the clock on return (received). `take(now)` hands the newest reply
    not yet delivered (each at most once), else the missing proposal; it never waits.

    A slow reply is still delivered (the gate rejects it as TIMING); an exception in the service is counted
    (`errors`) and nothing is delivered; a hung service stalls only the thread (`stop` gives up on it after
    `join_timeout_s`, it is a daemon)."""

    def __init__(self, service: Callable, *, source_id: int, context_id: int, clock: Callable[[], float] = time.monotonic,
                 period_s: float = POLICY_PERIOD_S, join_timeout_s: float = 0.5):
        if not (math.isfinite(period_s) and period_s > 0):
            raise ValueError(f"AsyncClient.period_s must be finite and > 0, got {period_s}")
        self._service = service
        self._source_id, self._context_id = int(source_id), int(context_id)
        self._clock = clock
        self._period_s = float(period_s)
        self._join_timeout_s = join_timeout_s
        self._lock = threading.Lock()
        self._wake = threading.Event()
        self._stopping = threading.Event()
        self._observation: Optional[Observation] = None
        self._reply: Optional[Proposal] = None
        self._counts = {"calls": 0, "replies": 0, "errors": 0, "superseded": 0, "delivered": 0}
        self._thread: Optional[threading.Thread] = None

    def start(self) -> None:
        if self._thread is not None:
            raise RuntimeError("AsyncClient already started")
        self._stopping.clear()
        self._thread = threading.Thread(target=self._run, name="vla-client", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        self._stopping.set()
        self._wake.set()
        if self._thread is not None:
            self._thread.join(timeout=self._join_timeout_s)
            self._thread = None

    def submit(self, observation: Observation) -> None:
        with self._lock:
            self._observation = observation
        self._wake.set()

    def take(self, now: float) -> Proposal:
        with self._lock:
            reply, self._reply = self._reply, None
            if reply is not None:
                self._counts["delivered"] += 1
        return missing_proposal() if reply is None else reply

    def counters(self) -> dict:
        with self._lock:
            return dict(self._counts)

    def _run(self) -> None:
        next_call = -math.inf
        while not self._stopping.is_set():
            self._wake.wait(0.05)
            self._wake.clear()
            pause = next_call - self._clock()
            if pause > 0:
                self._stopping.wait(pause)
                continue
            with self._lock:
                observation, self._observation = self._observation, None
            if observation is None:
                continue
            next_call = self._clock() + self._period_s
            with self._lock:
                self._counts["calls"] += 1
            try:
                reply = self._service(observation)
            except Exception:  # noqa: BLE001 - a failing service delivers nothing; the gate sees MISSING
                with self._lock:
                    self._counts["errors"] += 1
                continue
            proposal = proposal_from_reply(reply, issued_s=observation.time_s, received_s=self._clock(),
                                           source_id=self._source_id, context_id=self._context_id)
            with self._lock:
                self._counts["replies"] += 1
                if self._reply is not None:
                    self._counts["superseded"] += 1
                self._reply = proposal


Latency = Union[float, Callable[[int], float]]


class LockstepClient:
    """`AsyncClient`'s contract on the loop's own (simulated) clock, deterministic: `submit` calls the
    service inline once per `period_s` of observation time, and the reply is received `latency_s` later
    (a number, or a function of the call index: the fault tests make calls late). `take(now)` delivers the
    newest reply received by `now`; older ones it passes over are counted as superseded."""

    def __init__(self, service: Callable, *, source_id: int, context_id: int, period_s: float = POLICY_PERIOD_S,
                 latency_s: Latency = SERVICE_LATENCY_S):
        if not (math.isfinite(period_s) and period_s > 0):
            raise ValueError(f"LockstepClient.period_s must be finite and > 0, got {period_s}")
        self._service = service
        self._source_id, self._context_id = int(source_id), int(context_id)
        self._period_s = float(period_s)
        self._latency = latency_s if callable(latency_s) else (lambda _index, value=float(latency_s): value)
        self._pending: list = []  # (received_s, proposal), in issue order
        self._next_issue_s = -math.inf
        self._counts = {"calls": 0, "replies": 0, "errors": 0, "superseded": 0, "delivered": 0}

    def start(self) -> None:
        pass

    def stop(self) -> None:
        pass

    def submit(self, observation: Observation) -> None:
        if observation.time_s < self._next_issue_s:
            return
        self._next_issue_s = observation.time_s + self._period_s - 1e-9
        index = self._counts["calls"]
        self._counts["calls"] += 1
        try:
            reply = self._service(observation)
        except Exception:  # noqa: BLE001 - as AsyncClient: nothing is delivered
            self._counts["errors"] += 1
            return
        received_s = observation.time_s + float(self._latency(index))
        self._pending.append((received_s, proposal_from_reply(reply, issued_s=observation.time_s, received_s=received_s,
                                                              source_id=self._source_id, context_id=self._context_id)))
        self._counts["replies"] += 1

    def take(self, now: float) -> Proposal:
        arrived = [item for item in self._pending if item[0] <= now]
        if not arrived:
            return missing_proposal()
        self._pending = [item for item in self._pending if item[0] > now]
        self._counts["superseded"] += len(arrived) - 1
        self._counts["delivered"] += 1
        return arrived[-1][1]

    def counters(self) -> dict:
        return dict(self._counts)


# ------------------------------------------------------------------------------------------------ services

def _schedule(mass, damping, stiffness) -> dict:
    return {"mass": tuple(float(v) for v in mass), "damping": tuple(float(v) for v in damping),
            "stiffness": tuple(float(v) for v in stiffness)}


def scripted_stage(observation: Observation) -> int:
    """The next stage once the reference reached the current stage's goal; INSERT is the last one asked."""
    if observation.binding >= 0 and observation.goal_reached and observation.stage < Stage.INSERT:
        return int(observation.stage) + 1
    return int(observation.stage)


def oracle_service(observation: Observation) -> dict:
    """The oracle script's proposal (needs `observation.truth`): the instructed port, the scripted stage, the
    stage's compliant schedule scaled for the part's material, and a recovery cue when the lateral contact force
    nears the part's limit."""
    truth = observation.truth
    stage = scripted_stage(observation)
    if stage >= Stage.INSERT:
        schedule = REGIME_SCHEDULES[TASK_REGIMES[MATERIAL_REGIME[int(truth.material)]]]
    else:
        schedule = ORACLE_SCHEDULES[stage]
    lateral = math.hypot(observation.wrench[0], observation.wrench[1])
    cue = bool(math.isfinite(lateral) and lateral > RECOVERY_CUE_FRACTION * float(truth.force_limit_n))
    shift = np.zeros(3) if truth.fixture_shift is None else np.asarray(truth.fixture_shift, np.float64)
    return {"binding": int(truth.target_port), "stage": int(stage), "recovery_cue": cue, "binding_valid": True,
            "target_offset": tuple(float(v) for v in shift), **_schedule(*schedule)}


def nearest_port(observation: Observation) -> int:
    ports = np.asarray(observation.believed_ports, dtype=np.float64)
    distances = np.hypot(*(ports[:, :2] - np.asarray(observation.pose)[None, :2]).T)
    return int(np.argmin(np.where(np.asarray(observation.port_present, bool), distances, np.inf)))


def workcell_target(observation: Observation) -> int:
    """The workcell program's port where it has one, else the believed port nearest the TCP (no language)."""
    return int(observation.program_target) if observation.program_target >= 0 else nearest_port(observation)


def nonsemantic_service(observation: Observation) -> dict:
    """The nonsemantic shield's proposal: one fixed schedule, the port nearest the TCP, no cue."""
    return {"binding": nearest_port(observation), "stage": int(scripted_stage(observation)), "recovery_cue": False,
            "binding_valid": True, **_schedule(*NONSEMANTIC_SCHEDULE)}


def energy_tank_desired(config: ShieldConfig, wrench) -> Schedule:
    """The energy-tank baseline's desired impedance: stiff in free space, softer as the contact force on each
    axis grows, damping for a fixed ratio above the damping box's floor (`proposals.energy_tank` in JAX)."""
    load = np.abs(np.nan_to_num(np.asarray(wrench, dtype=np.float64), nan=0.0))
    stiffness = np.asarray(ENERGY_TANK_FREE_STIFFNESS) / (1.0 + load / np.asarray(ENERGY_TANK_FORCE_SCALE_N))
    mass = np.asarray(ENERGY_TANK_MASS)
    damping = np.maximum(2.0 * ENERGY_TANK_DAMPING_RATIO * np.sqrt(stiffness * mass), np.asarray(config.damping_min))
    return Schedule(mass, damping, stiffness)


def energy_tank_service(config: ShieldConfig) -> Callable[[Observation], dict]:
    """The energy-tank baseline's service for the loop's shield `config`: its desired impedance for the
    workcell's port and the scripted stage."""

    def service(observation: Observation) -> dict:
        return {"binding": workcell_target(observation), "stage": int(scripted_stage(observation)),
                "recovery_cue": False, "binding_valid": True,
                **_schedule(*energy_tank_desired(config, observation.wrench))}

    return service


# ------------------------------------------------------------------------------ the energy-tank controller

class EnergyTankState(NamedTuple):
    theta: Schedule  # applied over the interval ending now
    tank_energy: float  # J


class EnergyTankResult(NamedTuple):
    state: EnergyTankState
    theta: Schedule  # applied from now
    fraction: float  # share of the desired change the tank paid for (1: all of it)
    change_cost: float  # J drawn from the tank (negative: released into it)
    damping_credit: float  # J the held damping dissipated over the interval


def _stored(theta: Schedule, position, velocity) -> float:
    return 0.5 * float(np.dot(theta.mass, velocity**2)) + 0.5 * float(np.dot(theta.stiffness, position**2))


def energy_tank_init(config: ShieldConfig, theta: Schedule) -> EnergyTankState:
    return EnergyTankState(theta=theta, tank_energy=float(config.tank_initial))


def energy_tank_step(config: ShieldConfig, state: EnergyTankState, desired: Schedule, position, velocity,
                     dt_s: float) -> EnergyTankResult:
    """One sample of the classical tank-based variable impedance (no PaCo projection, no margin):

    the tank gains the energy the held damping dissipated, `dt v^T D v`, then pays the change of the port's
    stored energy `V(desired) - V(prev)` at the current (x, v); if that would drain it below `tank_min`
    only the affordable fraction of the change is applied (V is affine in the schedule, so the fraction is
    exact), and the tank is capped at `tank_max` (what does not fit is dissipated). The desired schedule is
    clipped into the parameter box first; a non-finite one keeps the previous schedule."""
    box = Schedule(np.clip(desired.mass, config.mass_min, config.mass_max),
                   np.clip(desired.damping, config.damping_min, config.damping_max),
                   np.clip(desired.stiffness, config.stiffness_min, config.stiffness_max))
    previous = state.theta
    if not all(np.all(np.isfinite(part)) for part in box):
        box = previous
    credit = float(dt_s * np.dot(previous.damping, velocity**2))
    energy = min(state.tank_energy + credit, config.tank_max)
    cost = _stored(box, position, velocity) - _stored(previous, position, velocity)
    fraction = 1.0
    if cost > 0 and energy - cost < config.tank_min:
        fraction = max(0.0, (energy - config.tank_min) / cost)
    # The interpolation of two schedules in the box is in the box; the clip absorbs its rounding (1.0 + (0.1 -
    # 1.0) is one ulp below 0.1: the audit of the robot's records found it), as the actuator limits would.
    theta = clip_to_box(config, Schedule(*(p + fraction * (b - p) for p, b in zip(previous, box))))
    energy = min(max(energy - fraction * cost, config.tank_min), config.tank_max)
    return EnergyTankResult(EnergyTankState(theta, energy), theta, fraction, fraction * cost, credit)


# ------------------------------------------------------------------------------------------------ registry

@dataclasses.dataclass(frozen=True)
class Method:
    """One row of Table 4: the CLI name, the name its records carry (`hardware.report.METHOD_ORDER`), a
    factory of its proposal service for the loop's shield config, its source id, the supervisor the loop runs
    (`shield` or `energy_tank`), and whether it is an oracle that may receive the task's truth."""

    name: str
    record_name: str
    make_service: Callable[[ShieldConfig], Callable[[Observation], dict]]
    supervisor: str
    privileged: bool = False

    @property
    def source_id(self) -> int:
        return SOURCE_IDS[self.name]


def _fixed(service: Callable[[Observation], dict]) -> Callable[[ShieldConfig], Callable[[Observation], dict]]:
    """A service factory for a service that needs nothing from the config."""
    return lambda config: service


METHODS: Mapping[str, Method] = {
    "oracle": Method("oracle", "oracle", _fixed(oracle_service), "shield", privileged=True),
    "nonsemantic": Method("nonsemantic", "nonsemantic_shield", _fixed(nonsemantic_service), "shield"),
    "energy-tank": Method("energy-tank", "energy_tank", energy_tank_service, "energy_tank"),
}


def method(name: str) -> Method:
    if name not in METHODS:
        raise ValueError(f"unknown method {name!r}; choose one of: {', '.join(METHODS)}")
    return METHODS[name]


def method_names(names: Sequence[str]) -> list:
    """Expand `all` and check every name."""
    expanded = []
    for name in names:
        for item in (METHODS if name == "all" else [name]):
            method(item)
            if item not in expanded:
                expanded.append(item)
    return expanded
