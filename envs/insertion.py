"""The connector-insertion environment under the shield: pure `reset`, `step` and `observe`.

Owns `EnvConfig`, the state (`EnvState`, `Metrics`), the per-sample record (`SampleRecord`), the per-trial
result (`Outcome`, `Failure`) and `InsertionEnv`. What a source sees is `paco_jax.observation.Observation`
(`InsertionEnv.observe`, with the task's truth attached for oracles only); what it sends is a `Proposal` or an
`envs.interface.Command`. The loop that runs a source on the environment is `envs.rollout`.

One 250 Hz control sample (`InsertionEnv.step`):

1. the wrist force/torque (MuJoCo sensors at the flange site, with noise, bias and a first-order filter
   run at the physics rate) is tared, turned into the contact wrench on the connector and moved to the
   tip (the TCP), in world-aligned axes;
2. `paco_jax.shield_step` gates the proposal, runs the governor, recovery, projection and tank (or, for a
   classical controller on the DIRECT route, `paco_jax.direct.direct_step`: box clip, governor as a monitor;
   a direct task-space policy on the POSE route runs under `direct_step` too, and its `pose_delta` moves the
   task reference in step 3 with the port held at rest: the servo tracks the policy's pose target itself);
3. Eq. 1 is integrated with the applied schedule (`paco_jax.admittance_step`) around the task reference,
   which moves toward the committed stage's goal over the committed binding's believed port position, at
   the stage's speed times the governor's velocity scale (and backs off upward in RETREAT);
4. reference + compliant offset is the pose target of a stiff servo (position actuators on the carrier's
   six joints) that tracks it over `substeps` physics steps;
5. depth and lateral error against the true target port, peak forces and governor events are accumulated,
   and the sample is audited for Theorem 1 by `paco_jax.audit` (`audited_sample`: the switch at k and the
   port's own interval [k-1, k], recorded in `SampleRecord.port_*`; Viol. = box or Eq. 3 margin, Contract
   = any conclusion); a trial ends (and its state is frozen) on insertion to depth, insertion into another
   port, a safety stop, or the time limit.

The admittance state (x, v) the shield sees is the port's own compliant offset and velocity, so the Eq. 6
residual the auditor checks is the residual of the integrator that drives the servo. Everything is one instance;
`envs.rollout` scans and vmaps. Joint coordinates: the carrier's slides are the tip's displacement from
its home point, the hinges a small-angle rotation about the tip.
"""

from __future__ import annotations

import dataclasses
import enum
from typing import NamedTuple

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from mujoco import mjx

from envs import contact
from envs.camera import RolloutCamera, SceneCameras, Views, part_finish, render_views, sensed
from envs.interface import Route, as_command
from envs.model import SceneIndex, instance_model
from envs.scene import HOME_TIP_HEIGHT_M, MATERIALS, SceneConfig, build_mjcf, compile_scene
from envs.tasks import SHIFT_DURATION_S, TaskParams
from paco_jax.admittance import admittance_step
from paco_jax.audit import AuditSample, audit_sample, default_tolerances
from paco_jax.config import GovernorEvent, GovernorMode, ShieldConfig
from paco_jax.constants import Stage, TaskReference
from paco_jax.direct import direct_step
from paco_jax.observation import Observation, TaskTruth
from paco_jax.shield import missing_proposal, shield_init, shield_step
from paco_jax.types import ShieldInput, ShieldState, Trace


class Failure(enum.IntEnum):
    """Why a trial failed, in the order the checks are made (the first that applies is reported).

    Passivity is not among them: the paper's task success is depth, lateral tolerance and no safety stop, and
    an applied passivity violation counts against safety success (`Outcome.safety_success`).
    """

    NONE = 0  # success
    SAFETY_STOP = 1  # governor stop (hard threshold, invalid state, held too long)
    WRONG_PORT = 2  # inserted into a port the instruction did not name
    LATERAL_ERROR = 3  # reached depth with the lateral error beyond tolerance
    NO_PROPOSAL = 4  # the time ran out and no proposal was ever accepted
    TIMEOUT = 5  # the time ran out (jammed, or too slow)
    PART_OVERLOAD = 6  # the contact force passed the part's admissible force (its material): the part is damaged



HARD_EVENTS = int(GovernorEvent.HARD_FORCE | GovernorEvent.HARD_TORQUE)
# A part is overloaded by a contact force held above its admissible force for this many control samples
# (12 ms): a static load limit. A single-sample blip of the box contacts (a corner passed at the chamfer's
# foot) is not a load the part carries.
OVERLOAD_SAMPLES = 3


@dataclasses.dataclass(frozen=True)
class EnvConfig:
    """Static environment parameters (hashable). Speeds in m/s and rad/s, lengths in m."""

    scene: SceneConfig = SceneConfig()
    shield: ShieldConfig = ShieldConfig()
    substeps: int = 4  # physics steps per control sample: substeps * timestep = 1 / control rate
    reference: TaskReference = TaskReference()  # stage goals and speeds, shared with the robot loop
    max_time_s: float = 3.0
    wrong_port_depth_m: float = 0.001  # this deep into another port is a wrong-port insertion
    sensor_noise: tuple = (0.05, 0.05, 0.05, 0.002, 0.002, 0.002)  # std per physics step, N and N m
    sensor_cutoff_hz: float = 200.0  # first-order filter of the 1 kHz sensor stream
    # F/T link dropouts: at each sample a burst starts with this probability, during which no new wrench
    # arrives (the last one and its stamp stay), for this many samples; 0 and 0: a perfect link.
    ft_dropout_probability: float = 0.0
    ft_dropout_samples: int = 0
    # The cameras inside the rollout (envs.camera.RolloutCamera); None: no camera, Observation.frames None.
    camera: RolloutCamera | None = None

    def __post_init__(self):
        def fail(field, limit, value):
            raise ValueError(f"EnvConfig.{field} must be {limit}, got {value!r}")

        if not (isinstance(self.substeps, int) and self.substeps >= 1):
            fail("substeps", "an integer >= 1", self.substeps)
        control_dt = self.substeps * self.scene.timestep_s
        if abs(control_dt - self.shield.dt_s) > 1e-9:
            fail("substeps", f"such that substeps * scene.timestep_s = shield dt {self.shield.dt_s} s "
                 f"(timestep {self.scene.timestep_s} s)", self.substeps)
        for name in ("max_time_s", "wrong_port_depth_m", "sensor_cutoff_hz"):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and value > 0 and value < float("inf")):
                fail(name, "a finite number > 0", value)
        if len(self.sensor_noise) != 6 or not all(0 <= v < float("inf") for v in self.sensor_noise):
            fail("sensor_noise", "6 finite numbers >= 0", self.sensor_noise)
        if not (isinstance(self.ft_dropout_probability, (int, float)) and 0 <= self.ft_dropout_probability <= 1):
            fail("ft_dropout_probability", "in [0, 1]", self.ft_dropout_probability)
        if not (isinstance(self.ft_dropout_samples, int) and self.ft_dropout_samples >= 0):
            fail("ft_dropout_samples", "an integer >= 0", self.ft_dropout_samples)
        if self.camera is not None:
            if not isinstance(self.camera, RolloutCamera):
                fail("camera", "None or an envs.camera.RolloutCamera", self.camera)
            self.camera.period_samples(control_dt)

    @property
    def control_dt_s(self) -> float:
        return self.substeps * self.scene.timestep_s

    @property
    def max_steps(self) -> int:
        return int(round(self.max_time_s / self.control_dt_s))


class Metrics(NamedTuple):
    """Per-trial accumulators, updated every sample until the trial is done."""

    peak_lateral_force: jax.Array  # N, |(Fx, Fy)| of the measured contact wrench
    peak_force: jax.Array  # N, |F| of the measured contact force
    recent_force: jax.Array  # (OVERLOAD_SAMPLES,) N, |F| of the last samples (a sustained load, not a blip)
    peak_held_force: jax.Array  # N, the largest |F| held for OVERLOAD_SAMPLES samples (what overloads a part)
    peak_torque: jax.Array  # N m, |T| at the tip
    overload: jax.Array  # bool: |F| held above the part's admissible force (the trial ends: PART_OVERLOAD)
    events: jax.Array  # int32 OR of every governor event mask
    hard_events: jax.Array  # int32 samples with a hard force/torque event
    violations: jax.Array  # int32 applied samples the audit finds breaking Eq. 3 or the box (`AuditResult.viol`)
    contract_violations: jax.Array  # int32 applied samples breaking any conclusion of Theorem 1 (`.contract`)
    accepted_any: jax.Array  # bool: some proposal passed the gate
    insert_time_s: jax.Array  # first time the target depth was reached (inf: never)
    depth: jax.Array  # m into the target port (mouth to tip)
    lateral_error: jax.Array  # m, tip to the target port's axis
    wrong_port: jax.Array  # bool
    done: jax.Array  # bool
    failure: jax.Array  # int32 Failure, valid once done
    steps: jax.Array  # int32 samples taken
    contact_overflow: jax.Array  # int32 substeps where more collider boxes could touch than `collide_pairs` collide


class SampleRecord(NamedTuple):
    """What one sample did, for traces and recordings."""

    shield: Trace
    wrench: jax.Array  # (6,) contact wrench at the tip fed to the shield
    pose: jax.Array  # (6,) tip pose (world position, small-angle rotation)
    reference: jax.Array  # (6,) task reference (joint coordinates)
    command: jax.Array  # (6,) servo target (joint coordinates)
    depth: jax.Array
    lateral_error: jax.Array
    done: jax.Array
    active_port: jax.Array  # int32 the port the collider stood on in this sample
    port_position: jax.Array  # (6,) x_k, the port's state where it began integrating [k, k+1] (the shield saw it)
    port_velocity: jax.Array  # (6,) v_k
    port_force: jax.Array  # (6,) the wrench it integrated over [k, k+1] (zero where it held for a non-finite one,
    #                        and on the POSE route, where the port is held at rest)


class EnvState(NamedTuple):
    data: mjx.Data
    shield: ShieldState
    port_position: jax.Array  # (6,) admittance offset x
    port_velocity: jax.Array  # (6,) v
    reference: jax.Array  # (6,) joint coordinates
    sensor: jax.Array  # (6,) filtered raw sensor reading (site frame, with bias)
    tare: jax.Array  # (6,) reading at rest before contact (weight + bias), subtracted as a real tare does
    wrench: jax.Array  # (6,) contact wrench at the tip, world axes, for the next sample (as the F/T link delivered)
    wrench_stamp_s: jax.Array  # when that wrench was measured (older than now during an F/T dropout)
    ft_dropout: jax.Array  # int32 samples of the current F/T dropout still to come
    active_port: jax.Array  # int32 the port the collider stands on (the present port nearest the connector)
    time_s: jax.Array
    key: jax.Array
    params: TaskParams
    metrics: Metrics
    last: SampleRecord




class Outcome(NamedTuple):
    success: jax.Array
    safety_success: jax.Array  # no stop, no hard threshold event, no part overload, no passivity violation
    failure: jax.Array  # int32 Failure
    depth: jax.Array
    lateral_error: jax.Array
    peak_lateral_force: jax.Array
    peak_force: jax.Array  # N, |F|
    peak_held_force: jax.Array  # N, the largest |F| held for OVERLOAD_SAMPLES samples (compared with the limit)
    peak_torque: jax.Array
    part_overload: jax.Array  # bool: |F| passed the part's own admissible force (its material): PART_OVERLOAD
    governor_events: jax.Array
    hard_events: jax.Array
    passivity_violations: jax.Array  # applied samples breaking Eq. 3 or the parameter box (the paper's Viol.)
    contract_violations: jax.Array  # applied samples breaking any conclusion of Theorem 1 (boxes, margin, tank
    #                                 bounds, Eq. 7 storage with the tank in the loop, Eq. 6 residual)
    time_to_insert_s: jax.Array  # inf where not inserted
    steps: jax.Array
    binding: jax.Array  # int32 the binding the shield committed at the end (-1: no proposal ever accepted); it
    #                     locks at `ShieldConfig.binding_lock_stage`, so it is the port the trial acted on
    accepted_any: jax.Array  # bool: some proposal passed the gate during the trial
    contact_overflow: jax.Array  # int32 physics substeps where a collider box left out by `SceneConfig.collide_pairs`
    #                              could touch the connector (0: the culled contacts were exact throughout)





def _cross(a, b):
    return jnp.cross(a, b)


def audited_sample(config: ShieldConfig, theta_prev, tank_prev, trace: Trace, last: SampleRecord, position,
                   velocity, dt_s, first, direct) -> AuditSample:
    """The `paco_jax.audit.AuditSample` of one environment sample k, from the port's own records.

    `theta_prev`, `tank_prev` are the runtime's theta_{k-1} and E_{k-1}, `trace` the sample's record (theta_k,
    E_k, beta), `last` the record of sample k-1 (where the port's interval [k-1, k] began, and the wrench it
    integrated), `position`, `velocity` the port's state x_k, v_k at the switch, `first` whether k is the
    trial's first sample (no interval yet), `direct` whether a classical controller ran it on the DIRECT
    route (then it does not claim Alg. 3's tank, and E_k is its own level or E_{k-1} where it has none). A
    sample is applied unless the runtime stopped (terminated) or refused its dt, as in Theorem 1.
    """
    dtype = trace.theta.mass.dtype
    return AuditSample(
        theta_prev=theta_prev, theta=trace.theta, tank_prev=tank_prev, tank=trace.tank_energy, beta=trace.beta,
        dt_s=jnp.asarray(dt_s, dtype), position_prev=last.port_position, velocity_prev=last.port_velocity,
        position=position, velocity=velocity, force=last.port_force, has_interval=~jnp.asarray(first),
        applied=~trace.terminated & trace.dt_ok, shield_tank=~jnp.asarray(direct) & config.enable_tank)


def trace_audit_samples(config: EnvConfig, records: SampleRecord, direct) -> AuditSample:
    """The AuditSamples of one trial's per-sample records (`envs.rollout.rollout`'s, leading axis: samples),
    rebuilt from the records alone as `InsertionEnv.step` audits them in the loop; the frozen copies after
    the sample that ended the trial are not applied. `direct`: the trial's route was DIRECT (bool, or one per
    sample). vmap for a batch."""
    initial = shield_init(config.shield, records.shield.theta.mass.dtype)
    shift = lambda first, values: jnp.concatenate([jnp.asarray(first)[None], values[:-1]])  # noqa: E731
    theta_prev = jax.tree.map(shift, initial.theta, records.shield.theta)
    tank_prev = shift(initial.tank_energy, records.shield.tank_energy)
    last = jax.tree.map(lambda values: shift(values[0], values), records)
    steps = records.done.shape[0]
    first = jnp.arange(steps) == 0
    sample = audited_sample(config.shield, theta_prev, tank_prev, records.shield, last, records.port_position,
                            records.port_velocity, jnp.full(steps, config.control_dt_s, records.port_force.dtype),
                            first,
                            jnp.broadcast_to(jnp.asarray(direct), (steps,)))
    live = shift(True, ~records.done)  # up to and including the sample that ended the trial
    return sample._replace(applied=sample.applied & live)


class InsertionEnv:
    """Static scene and configs, with pure functions over `EnvState`. Build once; jit the methods' users."""

    def __init__(self, config: EnvConfig = EnvConfig()):
        self.config = config
        self.mj_model = compile_scene(config.scene)
        self.index = SceneIndex.of(self.mj_model, config.scene)
        # This process's own first device: MJX's default (jax.devices()[0]) belongs to process 0 on a multi-host run.
        self.base_model = mjx.put_model(self.mj_model, device=jax.local_devices()[0])
        self.dtype = self.base_model.geom_size.dtype
        mass = float(self.mj_model.body_subtreemass[self.index.connector_body])
        self.connector_mass_kg = mass
        filter_tc = 1.0 / (2 * jnp.pi * config.sensor_cutoff_hz)
        self._alpha = float(config.scene.timestep_s / (config.scene.timestep_s + filter_tc))
        self._force_limits = jnp.asarray([m.force_limit_n for m in MATERIALS], self.dtype)
        self.cameras = None
        if config.camera is not None:
            self.cameras = SceneCameras.of(self.mj_model, width=config.camera.width, height=config.camera.height)

    @property
    def camera_period_samples(self) -> int | None:
        """Control samples between two frames (None without a camera)."""
        camera = self.config.camera
        return None if camera is None else camera.period_samples(self.config.control_dt_s)

    def render(self, state: "EnvState") -> Views:
        """Both camera views of one instance now, as a source sees them (`envs.camera.SensedFrame`s: colour
        and depth): the instance's own layout, colours and fixture pose, the part's finish by its material."""
        if self.cameras is None:
            raise ValueError("InsertionEnv.render needs EnvConfig.camera (an envs.camera.RolloutCamera), got None")
        model = self.model(state.params, state.active_port)
        specular, shininess = part_finish(self.cameras, [self.index.peg_geom], state.params.material,
                                          dtype=state.data.geom_xpos.dtype)
        return sensed(render_views(self.cameras, model, state.data, geom_specular=specular,
                                   geom_shininess=shininess))

    # ------------------------------------------------------------------------------------------ geometry

    def model(self, params: TaskParams, active=None):
        """The instance's MJX model with the collider on port `active` (default the target)."""
        return instance_model(self.base_model, self.config.scene, self.index, params, active)

    def physics_step(self, model, data):
        """One physics step of the scene as the environment takes it: `mjx.step`, or with
        `SceneConfig.collide_pairs` the culled step of `envs.contact` (C MuJoCo's twin is `mujoco.mj_step`)."""
        return contact.step(model, data, self.index.peg_geom, self.config.scene.pairs_collided)

    def believed_ports(self, params: TaskParams):
        return params.port_pos + params.belief_error

    def port_positions(self, params: TaskParams, time_s):
        """True mouth positions at `time_s` (the fixture moves linearly over SHIFT_DURATION_S)."""
        progress = jnp.clip((time_s - params.shift_time_s) / SHIFT_DURATION_S, 0, 1)
        progress = jnp.where(jnp.isfinite(params.shift_time_s), progress, 0)
        return params.port_pos + progress * params.shift

    def mocap_positions(self, params: TaskParams, time_s, active):
        """Every port slot's mouth, then the collider's (on port `active`)."""
        ports = self.port_positions(params, time_s)
        return jnp.concatenate([ports, ports[active][None]])

    def success_depth(self, params: TaskParams, port):
        """Depth below the mouth that counts as inserted: `insertion_depth` of engaged length below the
        port's chamfer (the bevel guides, it does not hold)."""
        chamfer = params.chamfer[port] if self.config.scene.chamfered else 0.0
        return params.insertion_depth + chamfer

    def nearest_present_port(self, params: TaskParams, ports, xy):
        """The present port (of `ports`, (P, 3)) nearest the point `xy` in the plane."""
        distance = jnp.where(params.port_present, jnp.hypot(*(ports[:, :2] - xy[None, :2]).T), jnp.inf)
        return jnp.argmin(distance).astype(jnp.int32)

    def context_at(self, params: TaskParams, time_s):
        """The task context now: `context_after` from `context_switch_s` on."""
        return jnp.where(time_s >= params.context_switch_s, params.context_after, params.context_id).astype(jnp.int32)

    def tip_pose(self, data):
        q = data.qpos[:6]
        home = jnp.asarray([0, 0, HOME_TIP_HEIGHT_M], q.dtype)
        return jnp.concatenate([home + q[:3], q[3:6]])

    def _raw_sensor(self, data):
        i = self.index
        return jnp.concatenate([data.sensordata[i.force_adr:i.force_adr + 3], data.sensordata[i.torque_adr:i.torque_adr + 3]])

    def contact_wrench(self, data, reading, tare):
        """The environment's wrench on the connector, at the tip, world axes, from a tared flange reading."""
        rotation = data.site_xmat[self.index.wrist_site].reshape(3, 3)
        local = -(reading - tare)
        force = rotation @ local[:3]
        torque_site = rotation @ local[3:]
        lever = data.site_xpos[self.index.wrist_site] - data.site_xpos[self.index.tip_site]
        return jnp.concatenate([force, torque_site + _cross(lever, force)])

    def insertion_state(self, params: TaskParams, data, time_s):
        """(depth into the target, lateral error to it, deepest insertion into any other port)."""
        tip = data.site_xpos[self.index.tip_site]
        ports = self.port_positions(params, time_s)
        depth_all = ports[:, 2] - tip[2]
        lateral_all = jnp.linalg.norm(tip[None, :2] - ports[:, :2], axis=1)
        inside = (jnp.abs(tip[None, :2] - ports[:, :2]) <= params.hole_half).all(axis=1) & params.port_present
        target = params.target_port
        others = jnp.arange(ports.shape[0]) != target
        other_depth = jnp.max(jnp.where(others & inside, depth_all, -jnp.inf))
        return depth_all[target], lateral_all[target], other_depth

    # ----------------------------------------------------------------------------------------- reset/step

    def reset(self, params: TaskParams, key) -> EnvState:
        """A settled start: the tip at the hover point above `params.home` plus `start_offset`."""
        cfg, dtype = self.config, self.dtype
        home = params.home.astype(dtype)
        start = jnp.concatenate([home[:2], home[2:3] + cfg.reference.hover_height_m - HOME_TIP_HEIGHT_M,
                                 jnp.zeros(3, dtype)]) + params.start_offset.astype(dtype)
        active = self.nearest_present_port(params, self.port_positions(params, 0.0), start[:2])
        model = self.model(params, active)
        data = mjx.make_data(model)
        data = data.replace(qpos=data.qpos.at[:6].set(start), ctrl=start,
                            mocap_pos=self.mocap_positions(params, 0.0, active).astype(dtype))
        data = contact.forward(model, data, self.index.peg_geom, cfg.scene.pairs_collided)
        tare = self._raw_sensor(data) + params.sensor_bias.astype(dtype)
        shield = shield_init(cfg.shield, dtype)
        zeros6 = jnp.zeros(6, dtype)
        inf = jnp.asarray(jnp.inf, dtype)
        depth, lateral, _ = self.insertion_state(params, data, 0.0)
        metrics = Metrics(peak_lateral_force=jnp.zeros((), dtype), peak_force=jnp.zeros((), dtype),
                          recent_force=jnp.zeros(OVERLOAD_SAMPLES, dtype), peak_held_force=jnp.zeros((), dtype),
                          peak_torque=jnp.zeros((), dtype), overload=jnp.asarray(False),
                          events=jnp.int32(0), hard_events=jnp.int32(0), violations=jnp.int32(0), contract_violations=jnp.int32(0),
                          accepted_any=jnp.asarray(False), insert_time_s=inf, depth=depth, lateral_error=lateral,
                          wrong_port=jnp.asarray(False), done=jnp.asarray(False), failure=jnp.int32(Failure.NONE),
                          steps=jnp.int32(0), contact_overflow=jnp.int32(0))
        placeholder = self._placeholder_trace(shield)
        last = SampleRecord(shield=placeholder, wrench=zeros6, pose=self.tip_pose(data), reference=start,
                            command=start, depth=depth, lateral_error=lateral, done=jnp.asarray(False),
                            active_port=active, port_position=zeros6, port_velocity=zeros6, port_force=zeros6)
        return EnvState(data=data, shield=shield, port_position=zeros6, port_velocity=zeros6, reference=start,
                        sensor=tare, tare=tare, wrench=zeros6, wrench_stamp_s=jnp.zeros((), dtype),
                        ft_dropout=jnp.int32(0), active_port=active, time_s=jnp.zeros((), dtype), key=key,
                        params=params, metrics=metrics, last=last)

    def _placeholder_trace(self, shield: ShieldState) -> Trace:
        """A trace-shaped record for before the first sample (the structure `scan` needs)."""
        zero = jnp.zeros((), self.dtype)
        inputs = self._shield_input(shield, missing_proposal(self.dtype), jnp.zeros(6, self.dtype), zero,
                                    jnp.zeros(6, self.dtype), jnp.zeros(6, self.dtype), zero, jnp.int32(0), 1)
        _, trace = shield_step(self.config.shield, shield, inputs)
        return jax.tree.map(jnp.zeros_like, trace)

    def _shield_input(self, shield, proposal, wrench, wrench_stamp_s, position, velocity, time_s, context_id,
                      num_ports):
        dtype = self.dtype
        return ShieldInput(proposal=proposal, wrench=wrench, wrench_stamp_s=wrench_stamp_s, position=position,
                           velocity=velocity, state_stamp_s=time_s, time_s=time_s,
                           dt_s=jnp.asarray(self.config.control_dt_s, dtype), context_id=context_id,
                           num_bindings=jnp.int32(num_ports))

    def stage_goal(self, params: TaskParams, stage, binding, reference, target_offset=None):
        """The reference's goal (joint coordinates) for a committed stage and binding, the binding's believed
        port moved by its committed target correction."""
        ref = self.config.reference
        P = self.config.scene.num_ports
        believed = self.believed_ports(params)[jnp.clip(binding, 0, P - 1)]
        if target_offset is not None:
            believed = believed + target_offset.astype(believed.dtype)
        depth = self.success_depth(params, jnp.clip(binding, 0, P - 1))
        z_offset = jnp.select([stage == Stage.APPROACH, stage == Stage.ALIGN],
                              [ref.hover_height_m, ref.mouth_gap_m], -(depth + ref.push_depth_m))
        goal = jnp.concatenate([believed[:2], believed[2:3] + z_offset - HOME_TIP_HEIGHT_M,
                                jnp.zeros(3, reference.dtype)]).astype(reference.dtype)
        hold = (binding < 0) | (stage >= Stage.DONE)
        return jnp.where(hold, reference, goal)

    def _move_reference(self, reference, goal, stage, retreat_mode, velocity_scale, force_axes):
        """Toward the goal at the stage's speed times the velocity scale; up in retreat; held on force axes."""
        ref, dt = self.config.reference, self.config.control_dt_s
        speed = jnp.select([stage == Stage.APPROACH, stage == Stage.ALIGN], [ref.approach_speed, ref.align_speed],
                           ref.insert_speed) * velocity_scale
        delta = goal[:3] - reference[:3]
        distance = jnp.linalg.norm(delta)
        step = jnp.where(distance > speed * dt, delta * (speed * dt / jnp.maximum(distance, 1e-12)), delta)
        angular = jnp.clip(goal[3:] - reference[3:], -ref.angular_speed * dt * velocity_scale,
                           ref.angular_speed * dt * velocity_scale)
        moved = reference + jnp.concatenate([step, angular])
        retreat = reference + jnp.asarray([0, 0, ref.retreat_speed * dt, 0, 0, 0], reference.dtype)
        return jnp.where(force_axes, reference, jnp.where(retreat_mode, retreat, moved))

    def observe(self, state: EnvState) -> Observation:
        """What a source sees now: the sensed observation, with the task's truth attached (the runner strips it
        for every source that is not an oracle: `envs.interface.for_source`)."""
        params = state.params
        stage, binding = state.shield.stage, state.shield.binding
        goal = self.stage_goal(params, stage, binding, state.reference, state.shield.target_offset)
        believed = self.believed_ports(params)
        tip = self.tip_pose(state.data)
        nearest = self.nearest_present_port(params, believed, tip[:2])
        port = jnp.where(binding >= 0, binding, jnp.where(params.program_target >= 0, params.program_target, nearest))
        mouth = believed[port] + jnp.where(binding >= 0, state.shield.target_offset, 0).astype(believed.dtype)
        ports_now = self.port_positions(params, state.time_s).astype(self.dtype)
        truth = TaskTruth(target_port=params.target_port, material=params.material,
                          force_limit_n=self._force_limits[params.material], port_positions=ports_now,
                          fixture_shift=(ports_now - params.port_pos)[params.target_port],
                          instruction_valid=params.instruction_valid)
        goal_tolerance = self.config.reference.goal_tolerance_m
        return Observation(
            time_s=state.time_s, dt_s=jnp.asarray(self.config.control_dt_s, self.dtype), wrench=state.wrench,
            wrench_stamp_s=state.wrench_stamp_s, pose=tip, reference=state.reference,
            port_position=state.port_position, port_velocity=state.port_velocity, theta=state.shield.theta,
            stage=stage, binding=binding,
            goal_reached=(binding >= 0) & (jnp.linalg.norm(goal[:3] - state.reference[:3]) <= goal_tolerance),
            depth_estimate=mouth[2] - tip[2], governor_mode=state.shield.governor.mode,
            tank_energy=state.shield.tank_energy, believed_ports=believed, port_present=params.port_present,
            program_target=params.program_target, context_id=self.context_at(params, state.time_s), truth=truth,
            instruction_tokens=params.instruction_tokens, instruction_embedding=params.instruction_embedding)

    def step(self, state: EnvState, command) -> EnvState:
        """One control sample (see the module docstring) for a `Proposal` (through the shield) or a `Command`.

        Both runtimes are evaluated and the command's route selects one, so a batch may mix them under one
        compile; the shield costs far less than the physics. A finished trial is returned unchanged.
        """
        cfg, dtype, params = self.config, self.dtype, state.params
        command = as_command(command)
        P = cfg.scene.num_ports
        time_s = state.time_s
        inputs = self._shield_input(state.shield, command.proposal, state.wrench, state.wrench_stamp_s,
                                    state.port_position, state.port_velocity, time_s,
                                    self.context_at(params, time_s), P)
        direct = command.route != Route.SHIELD  # DIRECT and POSE: the governor as a monitor
        posed = command.route == Route.POSE  # a task-space policy moves the pose target; the port is bypassed
        shielded = shield_step(cfg.shield, state.shield, inputs)
        unshielded = direct_step(cfg.shield, state.shield, inputs, command.tank_energy)
        shield, trace = jax.tree.map(lambda d, s: jnp.where(direct, d, s), unshielded, shielded)
        force_axes = command.force_axes
        setpoint = jnp.where(force_axes & jnp.all(jnp.isfinite(command.force_setpoint)), command.force_setpoint, 0)
        port_force = state.wrench - setpoint
        port = admittance_step(trace.theta, state.port_position, state.port_velocity, port_force,
                               cfg.control_dt_s, trace.velocity_scale)
        port = jax.tree.map(lambda p: jnp.where(posed, jnp.zeros_like(p), p), port)
        # What the port integrated (admittance_step holds, with no force, where any of its inputs is not finite;
        # on the POSE route the port is held at rest and integrates nothing).
        integrated = (jnp.all(jnp.isfinite(port_force)) & jnp.all(jnp.isfinite(state.port_position))
                      & jnp.all(jnp.isfinite(state.port_velocity))) & ~posed
        port_force = jnp.where(integrated, port_force, 0)
        goal = self.stage_goal(params, shield.stage, shield.binding, state.reference, shield.target_offset)
        retreat_mode = (trace.governor_mode == GovernorMode.RETREAT) & ~direct
        reference = self._move_reference(state.reference, goal, shield.stage, retreat_mode, trace.velocity_scale,
                                         force_axes)
        pose_delta = jnp.where(jnp.all(jnp.isfinite(command.pose_delta)), command.pose_delta, 0).astype(dtype)
        reference = jnp.where(posed, state.reference + pose_delta * trace.velocity_scale, reference)
        command = reference + port.position
        command = jnp.where(jnp.all(jnp.isfinite(command)), command, state.last.command)  # never a non-finite target

        # The collider stands on the present port nearest the connector (true positions; see envs.scene).
        tip = self.tip_pose(state.data)
        active = self.nearest_present_port(params, self.port_positions(params, time_s), tip[:2])
        model = self.model(params, active)
        noise_std = jnp.asarray(cfg.sensor_noise, dtype)
        bias = params.sensor_bias.astype(dtype)

        pairs, peg = cfg.scene.pairs_collided, self.index.peg_geom
        boxes = tuple(range(self.index.collider_geom_start, self.index.collider_geom_start + self.index.geoms_per_port))

        def substep(carry, substep_key):
            data, sensor, overflow = carry
            data = data.replace(ctrl=command, mocap_pos=self.mocap_positions(params, data.time, active).astype(dtype))
            data = self.physics_step(model, data)
            if pairs:  # data's geom poses are those its collision used (kinematics runs before the integration)
                overflow = overflow + (contact.unchecked_boxes(model, data, peg, boxes, pairs) > 0).astype(jnp.int32)
            raw = self._raw_sensor(data) + bias + noise_std * jax.random.normal(substep_key, (6,), dtype)
            sensor = sensor + self._alpha * (raw - sensor)
            return (data, sensor, overflow), None

        key, noise_key, dropout_key = jax.random.split(state.key, 3)
        (data, sensor, overflow), _ = jax.lax.scan(substep, (state.data, state.sensor, state.metrics.contact_overflow),
                                                   jax.random.split(noise_key, cfg.substeps))
        measured = self.contact_wrench(data, sensor, state.tare)
        new_time = time_s + jnp.asarray(cfg.control_dt_s, dtype)
        wrench, wrench_stamp, ft_dropout = self._ft_link(state, measured, new_time, dropout_key)

        depth, lateral, other_depth = self.insertion_state(params, data, new_time)
        m = state.metrics
        lateral_force = jnp.linalg.norm(measured[:2])
        contact_force = jnp.linalg.norm(measured[:3])
        recent = jnp.concatenate([m.recent_force[1:], contact_force[None]])
        held = jnp.min(recent)
        overload = m.overload | (held > self._force_limits[params.material])
        # Theorem 1 on this sample, by the one auditor: the switch at k and the port's interval [k-1, k].
        audit = audit_sample(cfg.shield, audited_sample(cfg.shield, state.shield.theta, state.shield.tank_energy,
                                                        trace, state.last, state.port_position,
                                                        state.port_velocity, cfg.control_dt_s, m.steps == 0,
                                                        direct),
                             default_tolerances(dtype))
        violation, contract_violation = audit.viol, audit.contract
        reached = depth >= self.success_depth(params, params.target_port)
        wrong = other_depth >= cfg.wrong_port_depth_m
        terminated = shield.terminated
        timeout = m.steps + 1 >= cfg.max_steps
        violations = m.violations + violation.astype(jnp.int32)
        done = reached | wrong | terminated | overload | timeout
        accepted_any = m.accepted_any | trace.accepted
        failure = jnp.select(
            [terminated, overload, wrong, reached & (lateral <= cfg.reference.lateral_tolerance_m), reached,
             ~accepted_any],
            [Failure.SAFETY_STOP, Failure.PART_OVERLOAD, Failure.WRONG_PORT, Failure.NONE, Failure.LATERAL_ERROR,
             Failure.NO_PROPOSAL], Failure.TIMEOUT).astype(jnp.int32)
        metrics = Metrics(
            peak_lateral_force=jnp.maximum(m.peak_lateral_force, lateral_force),
            peak_force=jnp.maximum(m.peak_force, contact_force), recent_force=recent,
            peak_held_force=jnp.maximum(m.peak_held_force, held),
            peak_torque=jnp.maximum(m.peak_torque, jnp.linalg.norm(measured[3:])), overload=overload,
            events=m.events | trace.governor_events, hard_events=m.hard_events + ((trace.governor_events & HARD_EVENTS) != 0),
            violations=violations, contract_violations=m.contract_violations + contract_violation.astype(jnp.int32),
            accepted_any=accepted_any,
            insert_time_s=jnp.where(reached & ~jnp.isfinite(m.insert_time_s), new_time, m.insert_time_s),
            depth=depth, lateral_error=lateral, wrong_port=wrong, done=done, failure=failure, steps=m.steps + 1,
            contact_overflow=overflow)
        record = SampleRecord(shield=trace, wrench=state.wrench, pose=self.tip_pose(data), reference=reference,
                              command=command, depth=depth, lateral_error=lateral, done=done,
                              active_port=active, port_position=state.port_position,
                              port_velocity=state.port_velocity, port_force=port_force)
        new_state = EnvState(data=data, shield=shield, port_position=port.position, port_velocity=port.velocity,
                             reference=reference, sensor=sensor, tare=state.tare, wrench=wrench,
                             wrench_stamp_s=wrench_stamp, ft_dropout=ft_dropout, active_port=active, time_s=new_time,
                             key=key, params=params, metrics=metrics, last=record)
        finished = state.metrics.done
        return jax.tree.map(lambda old, new: jnp.where(finished, old, new), state, new_state)

    def _ft_link(self, state: EnvState, measured, now, key):
        """(wrench, its stamp, dropout samples left) as the F/T link delivers them: during a dropout the last
        wrench and its stamp stay, so the shield sees the sample age (and holds past 0.05 s)."""
        cfg = self.config
        if cfg.ft_dropout_probability == 0 or cfg.ft_dropout_samples == 0:
            return measured, now, state.ft_dropout
        starts = (state.ft_dropout == 0) & (jax.random.uniform(key, ()) < cfg.ft_dropout_probability)
        dropped = (state.ft_dropout > 0) | starts
        left = jnp.where(starts, cfg.ft_dropout_samples - 1, jnp.maximum(state.ft_dropout - 1, 0)).astype(jnp.int32)
        return (jnp.where(dropped, state.wrench, measured), jnp.where(dropped, state.wrench_stamp_s, now), left)

    # ------------------------------------------------------------------------------------------ results

    def outcome(self, state: EnvState) -> Outcome:
        """The trial's verdict. The part's admissible contact force (`MATERIALS[...].force_limit_n`) is a
        termination threshold of that part: passing it ends the trial (PART_OVERLOAD) and is a safety failure,
        as the governor's hard threshold is."""
        m = state.metrics
        failure = jnp.where(m.done, m.failure, jnp.int32(Failure.TIMEOUT))
        overload = m.overload
        return Outcome(success=m.done & (failure == Failure.NONE),
                       safety_success=((failure != Failure.SAFETY_STOP) & (m.hard_events == 0) & ~overload
                                       & (m.violations == 0)),
                       failure=failure, depth=m.depth, lateral_error=m.lateral_error,
                       peak_lateral_force=m.peak_lateral_force, peak_force=m.peak_force,
                       peak_held_force=m.peak_held_force, peak_torque=m.peak_torque,
                       part_overload=overload,
                       governor_events=m.events, hard_events=m.hard_events, passivity_violations=m.violations,
                       contract_violations=m.contract_violations,
                       time_to_insert_s=m.insert_time_s, steps=m.steps, binding=state.shield.binding,
                       accepted_any=m.accepted_any, contact_overflow=m.contact_overflow)


def c_model_with_params(env: InsertionEnv, params: TaskParams, active=None) -> mujoco.MjModel:
    """A C MuJoCo model of one instance (parity tests, rendering, recordings), the collider on port `active`
    (default the target; put the mocap bodies where `env.mocap_positions` says).

    Compiled from a spec whose geoms carry the instance's values, so C MuJoCo's bounding volumes (aabb,
    rbound, BVH), which cull its collision pairs, are recomputed for the instance's geometry; writing the
    values into an already compiled model would leave them stale and miss contacts at tight clearances.
    """
    model = env.model(params, active)
    spec = mujoco.MjSpec.from_string(build_mjcf(env.config.scene))
    fields = {"size": "geom_size", "pos": "geom_pos", "quat": "geom_quat", "rgba": "geom_rgba",
              "friction": "geom_friction", "solref": "geom_solref", "solimp": "geom_solimp"}
    values = {name: np.asarray(getattr(model, field), dtype=np.float64) for name, field in fields.items()}
    for geom_id in range(env.mj_model.ngeom):
        geom = spec.geom(mujoco.mj_id2name(env.mj_model, mujoco.mjtObj.mjOBJ_GEOM, geom_id))
        for name in fields:
            setattr(geom, name, values[name][geom_id])
    return spec.compile()
