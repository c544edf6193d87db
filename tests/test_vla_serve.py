"""The learned proposal model served to the robot ("paco-vla", experiments/vla_serve.py, proposals/vla/robot_inputs.py).

What these tests prove:

* parity: for one twin scene, the adapter's model inputs from the twin's rendered RealSense frames (160 x 120,
  D400 intrinsics, uint16 mm depth, sent through the wire) equal the inputs the simulator's sensed path gives
  the model (`envs.camera.render_views` at 32 x 32 on the same C MuJoCo state, `proposals.vla.source.
  inputs_from_observation`), within stated tolerances (images: point sampling of a finer pinhole lands
  within 0.15 model pixel of the model's ray, so only pixels on an edge may differ; depth is quantised to
  1 mm by the camera);
* the model's camera poses (`camera_mounts`) put the twin's cameras exactly where the checkpoint's views
  were rendered from;
* the source is not an oracle and never reads the truth: the server refuses a request with it before the
  source runs, and a truth that raises on any access does not disturb the source;
* bad input (no frames, one view, stale or future frames, skewed views, a non-finite wrench / pose / layout /
  depth scale, a distorted or too narrow camera, no instruction) gives `binding_valid` False, which the
  shield's gate rejects, and the model is not run on it;
* through the real server and the real client (`RemoteService`) the learned source answers a twin frame with
  a proposal the gate accepts;
* a twin trial on the learned source (`paco robot run --vla`) runs end to end and the report has its
  PaCo-VLA row (slow).
"""

from __future__ import annotations

import dataclasses
import math
import types

import numpy as np
import pytest

mujoco = pytest.importorskip("mujoco")  # the twin needs the sim extra
torch = pytest.importorskip("torch")  # the model needs the learn extra

from envs.camera import SceneCameras, part_finish, render_views, sensed  # noqa: E402
from envs.scene import HOME_TIP_HEIGHT_M, camera_mounts as scene_camera_mounts  # noqa: E402
from experiments import vla_serve  # noqa: E402
from hardware import robot_runs, served_sources, wire  # noqa: E402
from hardware.cameras import FrameLimits, Intrinsics, RGBDFrame  # noqa: E402
from hardware.shield_np import gate, shield_init  # noqa: E402
from hardware.sources import proposal_from_reply  # noqa: E402
from hardware.twin import Twin, TwinTask, matrix_to_xyz_euler  # noqa: E402
from hardware.twin_cameras import DEPTH_SCALE_M, open_rig  # noqa: E402
from paco_jax.config import GateReason, ShieldConfig  # noqa: E402
from paco_jax.constants import ORACLE_SCHEDULES  # noqa: E402
from paco_jax.observation import Observation, TaskTruth  # noqa: E402
from paco_jax.types import Schedule, ShieldInput  # noqa: E402
from proposals.vla import robot_inputs  # noqa: E402
from proposals.vla.checkpoint import DEFAULT_CHECKPOINT, read_metadata  # noqa: E402
from proposals.vla.geometry import camera_geometry_from_mounts, wrist_camera_pose  # noqa: E402
from proposals.vla.robot_inputs import EMPTY_SLOTS, RobotVLA, checkpoint_geometry, robot_inputs as adapt  # noqa: E402
from proposals.vla.source import inputs_from_observation  # noqa: E402

INSTRUCTION = "careful, the part is hard plastic: put it into the red socket."
TASK = TwinTask(belief_error_m=(0.0004, -0.0003, 0.0), start_offset=(0.0008, -0.0006, 0.001, 0.012, -0.015, 0.02))
SIZE = (160, 120)
CONFIG = ShieldConfig()
# Parity tolerances (measured: see test_parity...): share of model pixels that must agree per view, colour
# within 2 levels per channel and depth within 1.5 mm (the camera's 1 mm quantum plus the slanted surface
# across the 0.15 model pixel the nearest frame pixel may be off), and the geometry's float32 rounding.
AGREE_FRACTION = 0.95
COLOUR_LEVELS = 2
DEPTH_TOLERANCE_M = 0.0015
PIXEL_TOLERANCE = 1e-3


def geometry_of(scene):
    overview, wrist = scene_camera_mounts(scene)
    return camera_geometry_from_mounts(overview, wrist, overview_size=(32, 32), wrist_size=(32, 32))


@pytest.fixture(scope="module")
def twin():
    return Twin(TASK)


def camera_frames(rig, stamp_offset_s: float = 0.0) -> dict:
    """The rig's two frames now, as RGBDFrames (what the vision client hands the proposal client)."""
    stamp, poses, cameras = rig.snapshot()
    images = rig.render_snapshot(poses, cameras)
    return {role: RGBDFrame(role=role, sequence=1, device_frame_number=1, stamp_s=float(stamp) + stamp_offset_s,
                            arrival_s=float(stamp) + 0.03, color=color, depth=depth, depth_scale_m=DEPTH_SCALE_M,
                            intrinsics=rig.specs[role].intrinsics)
            for role, (color, depth) in images.items()}


def robot_observation(twin, frames, *, loop_delay_s: float = 0.02, **changes) -> Observation:
    """The loop's observation of the twin now (task axes = the twin's world), frames attached as the vision
    client attaches them (time = oldest frame stamp, loop time = the sample's)."""
    stamp = min(frame.stamp_s for frame in frames.values()) if frames else float(twin.clock())
    pose = twin.tcp_pose()
    values = dict(time_s=np.float64(stamp), dt_s=np.float64(0.004), wrench=np.array([0.1, -0.2, -0.5, 0.0, 0.001, 0.0]),
                  wrench_stamp_s=np.float64(stamp), pose=pose, reference=pose, port_position=np.zeros(6),
                  port_velocity=np.zeros(6), theta=Schedule(*(np.asarray(p, float) for p in ORACLE_SCHEDULES[0])),
                  stage=np.int32(0), binding=np.int32(-1), goal_reached=False, depth_estimate=0.01,
                  governor_mode=np.int32(0), tank_energy=np.float64(1.0), believed_ports=TASK.believed_port_m[None],
                  port_present=np.ones(1, bool), program_target=np.int32(0), context_id=np.int32(0), truth=None,
                  frames=frames, frames_time_s=stamp, loop_time_s=stamp + loop_delay_s)
    values.update(changes)
    return Observation(**values)


def through_the_wire(observation: Observation) -> Observation:
    data = wire.encode_observation(7, observation, oracle=False, instruction=INSTRUCTION)
    return wire.decode_observation(data, oracle=False).observation


def simulator_observation(twin, tokens, embedding) -> Observation:
    """The same scene as the simulator's sensed path gives it to the model: envs.camera's 32 x 32 views of the
    twin's C MuJoCo state (its MJCF cameras, the part's finish), the carrier's joint pose, the six slots."""
    model, data = twin.model, twin.data
    cameras = SceneCameras.of(model, width=32, height=32)
    peg = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, "peg")
    specular, shininess = part_finish(cameras, [peg], TASK.material)
    state = types.SimpleNamespace(geom_xpos=np.array(data.geom_xpos), geom_xmat=np.array(data.geom_xmat).reshape(-1, 3, 3),
                                  cam_xpos=np.array(data.cam_xpos), cam_xmat=np.array(data.cam_xmat).reshape(-1, 3, 3))
    views = sensed(render_views(cameras, model, state, geom_specular=specular, geom_shininess=shininess))
    q = np.array(data.qpos[:6])
    pose = np.concatenate([q[:3] + np.array([0.0, 0.0, HOME_TIP_HEIGHT_M]), q[3:6]])  # envs.insertion.InsertionEnv.tip_pose
    believed = np.concatenate([TASK.believed_port_m[None], EMPTY_SLOTS[1:]])
    return Observation(time_s=np.float32(1.0), dt_s=np.float32(0.004),
                       wrench=np.array([0.1, -0.2, -0.5, 0.0, 0.001, 0.0], np.float32), wrench_stamp_s=np.float32(1.0),
                       pose=pose.astype(np.float32), reference=pose, port_position=np.zeros(6), port_velocity=np.zeros(6),
                       theta=None, stage=np.int32(0), binding=np.int32(-1), goal_reached=False, depth_estimate=0.0,
                       governor_mode=np.int32(0), tank_energy=1.0, believed_ports=believed.astype(np.float32),
                       port_present=np.arange(6) < 1, program_target=np.int32(0), context_id=np.int32(0),
                       frames=views, frames_time_s=np.float32(1.0), instruction_tokens=tokens,
                       instruction_embedding=embedding)


def test_the_adapters_inputs_for_a_twin_frame_are_the_simulators_for_the_same_scene(twin):
    geometry = geometry_of(twin.scene)  # the twin's MJCF cameras, which the rig's nominal mounts are
    rig = open_rig(twin, width=SIZE[0], height=SIZE[1])
    frames = camera_frames(rig)
    sent = through_the_wire(robot_observation(twin, frames))
    assert isinstance(sent.frames["external"], wire.CameraFrame)
    tokens = np.arange(36, dtype=np.int32) % 7
    embedding = np.linspace(-0.1, 0.1, 384).astype(np.float32)
    resamplers = {view: robot_inputs.ViewResampler(getattr(geometry, view)) for view in ("overview", "wrist")}
    ours = adapt(sent, geometry, resamplers, tokens, embedding)
    theirs = {name: np.asarray(value) for name, value in
              inputs_from_observation(simulator_observation(twin, tokens, embedding), geometry).items()}
    assert set(ours) == set(theirs)
    for name in theirs:
        assert ours[name].dtype == theirs[name].dtype and ours[name].shape == theirs[name].shape, name
    for name in ("port_present", "instruction_tokens", "stage", "binding", "goal_reached"):
        np.testing.assert_array_equal(ours[name], theirs[name], err_msg=name)
    for name in ("instruction_embedding", "wrench"):
        np.testing.assert_allclose(ours[name], theirs[name], rtol=0, atol=1e-7, err_msg=name)
    for name in ("pose", "believed_ports"):  # float32 rounding; the rotation vector converted to hinge angles
        np.testing.assert_allclose(ours[name], theirs[name], rtol=0, atol=1e-6, err_msg=name)
    for name in ("overview_slot_pixels", "wrist_slot_pixels"):
        np.testing.assert_allclose(ours[name], theirs[name], rtol=0, atol=PIXEL_TOLERANCE, err_msg=name)
    for view in ("overview", "wrist"):
        rgb_ours, rgb_theirs = ours[f"{view}_rgb"][0].astype(int), theirs[f"{view}_rgb"][0].astype(int)
        colour_agree = float(np.mean(np.abs(rgb_ours - rgb_theirs).max(axis=-1) <= COLOUR_LEVELS))
        depth_agree = float(np.mean(np.abs(ours[f"{view}_depth"][0] - theirs[f"{view}_depth"][0]) <= DEPTH_TOLERANCE_M))
        print(f"{view}: colour agrees on {colour_agree:.3f}, depth on {depth_agree:.3f} of the pixels")
        assert colour_agree >= AGREE_FRACTION, (view, colour_agree)
        assert depth_agree >= AGREE_FRACTION, (view, depth_agree)
        # what the model reads is not empty: the port and the table are in both views
        assert len(np.unique(rgb_theirs.reshape(-1, 3), axis=0)) > 10


def test_the_model_camera_mounts_put_the_twins_cameras_where_the_checkpoint_saw_from(twin):
    geometry = checkpoint_geometry(read_metadata(DEFAULT_CHECKPOINT), DEFAULT_CHECKPOINT)
    rig = open_rig(twin, width=SIZE[0], height=SIZE[1], mounts=vla_serve.camera_mounts(geometry))
    _, _, cameras = rig.snapshot()  # (position, MuJoCo-axes rotation) of each camera in the world, now
    np.testing.assert_allclose(cameras["external"][0], geometry.overview.position, atol=1e-6)
    np.testing.assert_allclose(cameras["external"][1], geometry.overview.xmat, atol=1e-6)
    pose = twin.tcp_pose()
    tip = np.concatenate([pose[:3], matrix_to_xyz_euler(twin.kinematics()["tip_xmat"])])
    position, xmat = wrist_camera_pose(geometry.wrist, tip)
    np.testing.assert_allclose(cameras["wrist"][0], position, atol=1e-6)
    np.testing.assert_allclose(cameras["wrist"][1], xmat, atol=1e-6)
    # the twin's D400 intrinsics cover both model views at the twin's size (no refusal)
    for view, role in robot_inputs.VIEW_ROLES.items():
        robot_inputs.sample_points(rig.specs[role].intrinsics, getattr(geometry, view))


def test_the_constants_are_those_of_the_camera_rule_and_the_families_scene():
    from envs.families import FAMILY_SCENE

    limits = FrameLimits()
    assert (robot_inputs.MAX_FRAME_AGE_S, robot_inputs.MAX_FUTURE_S, robot_inputs.MAX_VIEW_SKEW_S) == \
        (limits.max_age_s, limits.future_tolerance_s, limits.max_view_skew_s)
    np.testing.assert_array_equal(EMPTY_SLOTS, FAMILY_SCENE.default_port_positions())


# ------------------------------------------------------------------------------------------- the served model

@pytest.fixture(scope="module")
def vla():
    """The committed checkpoint with the frozen MiniLM encoder (both loaded once for the module)."""
    return RobotVLA(DEFAULT_CHECKPOINT, CONFIG)


@pytest.fixture(scope="module")
def model_rig(twin):
    """The twin's cameras where the checkpoint's were (as `paco robot run --camera-mounts` places them)."""
    geometry = checkpoint_geometry(read_metadata(DEFAULT_CHECKPOINT), DEFAULT_CHECKPOINT)
    return open_rig(twin, width=SIZE[0], height=SIZE[1], mounts=vla_serve.camera_mounts(geometry))


@pytest.fixture(scope="module")
def good(twin, model_rig):
    """A twin observation as the server decodes it: both views, fresh, everything finite."""
    return through_the_wire(robot_observation(twin, camera_frames(model_rig)))


def gate_reasons(reply, now: float) -> int:
    """-1 where the shield's gate accepts the reply as a proposal, else its GateReason mask."""
    proposal = proposal_from_reply(reply, issued_s=now, received_s=now + 0.01, source_id=30, context_id=0)
    inputs = ShieldInput(proposal=proposal, wrench=np.zeros(6), wrench_stamp_s=np.float64(now + 0.01),
                         position=np.zeros(6), velocity=np.zeros(6), state_stamp_s=np.float64(now + 0.01),
                         time_s=np.float64(now + 0.01), dt_s=np.float64(0.004), context_id=np.int32(0),
                         num_bindings=np.int32(1))
    result = gate(CONFIG, shield_init(CONFIG), inputs)
    return -1 if bool(result.accepted) else int(result.reasons)


def test_a_fresh_twin_frame_gets_a_proposal_the_gate_accepts(vla, good):
    before = vla.stats["proposals"]
    reply, = vla.propose_batch([good], [INSTRUCTION])
    assert reply["binding_valid"] and vla.stats["proposals"] == before + 1
    assert reply["binding"] == 0 and 0 <= reply["stage"] <= 3  # the one port (the only present slot)
    rows = {robot_inputs.schedule_for(stage, regime) for stage in range(4) for regime in range(3)}
    assert Schedule(reply["mass"], reply["damping"], reply["stiffness"]) in rows
    assert gate_reasons(reply, float(good.time_s)) == -1
    # a batch is one forward pass and answers each request as alone (to float32 rounding)
    pair = vla.propose_batch([good, good._replace(stage=np.int32(1))], [INSTRUCTION, INSTRUCTION])
    assert {k: v for k, v in pair[0].items() if k != "target_offset"} == \
        {k: v for k, v in reply.items() if k != "target_offset"}
    np.testing.assert_allclose(pair[0]["target_offset"], reply["target_offset"], rtol=0, atol=1e-8)


def _frame(observation, role, **changes):
    frames = dict(observation.frames)
    frames[role] = frames[role]._replace(**changes)
    return frames


def refusals(good):
    """(name, observation, instruction, refusal code) of every kind of bad input."""
    stamp = float(good.frames_time_s)
    narrow = Intrinsics(SIZE[0], SIZE[1], 3000.0, 3000.0, SIZE[0] / 2, SIZE[1] / 2)
    distorted = Intrinsics(SIZE[0], SIZE[1], 153.75, 153.75, 79.5, 59.5, "brown_conrady", (0.1, 0.0, 0.0, 0.0, 0.0))
    return [
        ("no frames", good._replace(frames=None), INSTRUCTION, "missing_frames"),
        ("one view", good._replace(frames={"wrist": good.frames["wrist"]}), INSTRUCTION, "missing_frames"),
        ("a plain image", good._replace(frames={**good.frames, "external": good.frames["external"].color}),
         INSTRUCTION, "not_camera_frame"),
        ("no depth", good._replace(frames=_frame(good, "wrist", depth=None)), INSTRUCTION, "not_camera_frame"),
        ("stale", good._replace(loop_time_s=stamp + 0.101), INSTRUCTION, "stale"),
        ("future", good._replace(loop_time_s=stamp - 0.01), INSTRUCTION, "future"),
        ("skewed views", good._replace(frames=_frame(good, "wrist", stamp_s=stamp + 0.06)), INSTRUCTION, "skew"),
        ("stamp not the frames'", good._replace(frames_time_s=stamp - 0.02), INSTRUCTION, "bad_stamp"),
        ("non-finite stamp", good._replace(frames=_frame(good, "wrist", stamp_s=math.nan)), INSTRUCTION, "bad_stamp"),
        ("no wrench measured", through_the_wire(good._replace(wrench=np.full(6, np.nan))), INSTRUCTION, "nonfinite"),
        ("non-finite pose", good._replace(pose=np.array([0, 0, np.nan, 0, 0, 0])), INSTRUCTION, "nonfinite"),
        ("infinite port", good._replace(believed_ports=np.array([[0, np.inf, 0.0]])), INSTRUCTION, "nonfinite"),
        ("NaN depth scale", good._replace(frames=_frame(good, "external", depth_scale_m=math.nan)), INSTRUCTION,
         "nonfinite"),
        ("seven ports", good._replace(believed_ports=np.zeros((7, 3)), port_present=np.ones(7, bool)), INSTRUCTION,
         "layout"),
        ("distorted lens", good._replace(frames=_frame(good, "external", intrinsics=distorted)), INSTRUCTION,
         "distorted"),
        ("too narrow a camera", good._replace(frames=_frame(good, "wrist", intrinsics=narrow)), INSTRUCTION,
         "field_of_view"),
        ("no instruction", good, None, "no_instruction"),
    ]


def test_stale_missing_or_nonfinite_input_abstains_and_the_gate_rejects_it(vla, good):
    ran = vla.stats["proposals"] + vla.stats["abstained_model"]
    for name, observation, text, code in refusals(good):
        before = vla.stats[f"refused_{code}"]
        reply, = vla.propose_batch([observation], [text])
        assert reply["binding_valid"] is False and reply["binding"] == -1, name
        assert vla.stats[f"refused_{code}"] == before + 1, (name, code, vla.last_refusal)
        assert gate_reasons(reply, float(good.time_s)) & int(GateReason.BINDING), name
        assert all(math.isfinite(v) for part in ("mass", "damping", "stiffness") for v in reply[part]), name
    assert vla.stats["proposals"] + vla.stats["abstained_model"] == ran  # the network never ran on any of them
    # one bad request in a batch does not spoil the good one
    bad, fine = vla.propose_batch([good._replace(frames=None), good], [INSTRUCTION, INSTRUCTION])
    assert not bad["binding_valid"] and fine["binding_valid"]


class PoisonTruth:
    """A truth that fails any read: a source that touched it would raise."""

    def __getattr__(self, name):
        raise AssertionError(f"the source read Observation.truth.{name}")

    def __iter__(self):
        raise AssertionError("the source iterated Observation.truth")


def test_the_served_source_is_no_oracle_and_never_receives_or_reads_the_truth(vla, good):
    from hardware.proposal_server import ProposalServer, ServerSettings, ServerThread
    from websockets.sync.client import connect

    entry = served_sources.SOURCES["paco-vla"]
    assert entry.oracle is False and entry.takes_checkpoint and entry.method == "paco-vla"
    reply, = vla.propose_batch([good._replace(truth=PoisonTruth())], [INSTRUCTION])  # never read
    assert reply == vla.propose_batch([good], [INSTRUCTION])[0]
    served = vla_serve.served_source(vla)
    assert served.oracle is False and served.batched
    seen = []

    def spy(requests):
        seen.extend(requests)
        return served.propose_batch(requests)

    watched = served_sources.ServedSource(name="paco-vla", oracle=False, propose_batch=spy, batched=True)
    truth = TaskTruth(target_port=np.int32(0), material=np.int32(1), force_limit_n=np.float64(6.5),
                      port_positions=np.zeros((1, 3)))
    with ServerThread(ProposalServer([watched], ServerSettings(port=0))).start() as thread, \
            connect(thread.url, subprotocols=[wire.SUBPROTOCOL], compression=None, proxy=None, open_timeout=5,
                    close_timeout=1) as connection:
        connection.send(wire.encode_hello(wire.Hello("paco-vla", "test")))
        welcome = wire.decode_welcome(connection.recv(timeout=5))
        assert welcome.oracle is False
        frames = {role: RGBDFrame(role=role, sequence=1, device_frame_number=1, stamp_s=f.stamp_s, arrival_s=f.stamp_s,
                                  color=np.array(f.color), depth=np.array(f.depth), depth_scale_m=f.depth_scale_m,
                                  intrinsics=f.intrinsics) for role, f in good.frames.items()}
        with_truth = wire.encode_observation(3, good._replace(frames=frames, truth=truth), oracle=True,
                                             instruction=INSTRUCTION)  # a client that would send it anyway
        connection.send(with_truth)
        refused = wire.decode_reply(connection.recv(timeout=10))
        assert isinstance(refused, wire.ErrorReply) and refused.code == "privileged" and refused.request_id == 3
        connection.send(wire.encode_observation(4, good._replace(frames=frames, truth=truth), oracle=False,
                                                instruction=INSTRUCTION))
        answered = wire.decode_reply(connection.recv(timeout=10))
    assert isinstance(answered, wire.ProposalReply) and answered.request_id == 4
    assert len(seen) == 1 and seen[0].observation.truth is None  # only the request without the truth got through


def test_through_the_server_and_the_robots_client_a_twin_frame_gets_an_accepted_proposal(vla, twin, model_rig):
    from hardware.proposal_server import ProposalServer, ServerSettings, ServerThread
    from hardware.remote_service import RemoteService, RemoteSettings

    frames = camera_frames(model_rig)
    observation = robot_observation(twin, frames, truth=TaskTruth(np.int32(0), np.int32(1), np.float64(6.5),
                                                                   np.zeros((1, 3))))
    with ServerThread(ProposalServer([vla_serve.served_source(vla)], ServerSettings(port=0))).start() as thread:
        link = RemoteService(thread.url, "paco-vla", settings=RemoteSettings(reply_timeout_s=5.0),
                             instruction=INSTRUCTION).start()
        try:
            assert link.wait_connected(5.0), link.state()
            assert link.welcome.oracle is False  # so the client never puts the truth on the wire
            reply = link(observation)
        finally:
            link.close()
    assert reply["binding_valid"] is True and gate_reasons(reply, float(observation.time_s)) == -1


# ------------------------------------------------------------------------------------------- twin trials

def test_a_lockstep_twin_trial_on_the_learned_source_through_the_server_runs_and_is_recorded(vla, tmp_path):
    """The loop, the twin's rendered cameras at the model's mounts, the vision client and the server's wire, on
    the twin's simulated clock (lock-step: the loaded CI machine cannot pace it in real time; the reply is
    received after the loop's service latency model). `paco robot run --vla` is the real-time one (slow test)."""
    from hardware.loop import LoopContext, LoopSettings, make_supervisor, pose_metrics, run_trial
    from hardware.proposal_server import ProposalServer, ServerSettings, ServerThread
    from hardware.recorder import TrialRecorder, read_trial
    from hardware.remote_service import RemoteService, RemoteSettings
    from hardware.sources import LockstepClient, method
    from hardware.vision_client import VisionClient

    geometry = checkpoint_geometry(read_metadata(DEFAULT_CHECKPOINT), DEFAULT_CHECKPOINT)
    task = robot_runs.twin_task_for(2026, 0)
    session = robot_runs.DirectTwinSession("fast", task, cameras={"width": SIZE[0], "height": SIZE[1],
                                                                  "mounts": vla_serve.camera_mounts(geometry)})
    spec = method("paco-vla")
    try:
        settings = dataclasses.replace(LoopSettings(max_time_s=4.0),
                                       sensor_offset_in_tcp_m=session.sensor_offset_in_tcp_m)
        calibration = robot_runs.run_calibration(session, settings)
        session.reset(task)
        trial_task = robot_runs.twin_trial_task(task)
        with ServerThread(ProposalServer([vla_serve.served_source(vla)], ServerSettings(port=0))).start() as thread:
            link = RemoteService(thread.url, "paco-vla", settings=RemoteSettings(reply_timeout_s=5.0),
                                 instruction=INSTRUCTION).start()
            try:
                assert link.wait_connected(5.0), link.state()
                client = VisionClient(LockstepClient(link, source_id=spec.source_id, context_id=0), session.cameras)
                context = LoopContext(settings, trial_task, calibration, make_supervisor("shield", settings.shield),
                                      pose_metrics(trial_task), privileged=bool(link.welcome.oracle))
                header = {"trial_id": "paco-vla-000", "method": spec.record_name, "pair_id": "p0", "seed": 2026,
                          "config": settings.shield, "supervisor": "shield", "privileged": context.privileged,
                          "proposal_service": link.describe()}
                with TrialRecorder(tmp_path / "paco-vla-000.trial", header) as recorder:
                    result = run_trial(session.robot, session.sensor, client, context, session.pacer(settings),
                                       recorder=recorder)
                counts = link.counters()
            finally:
                link.close()
    finally:
        session.close()
    trial = read_trial(tmp_path / "paco-vla-000.trial")
    assert trial.header["privileged"] is False and trial.header["proposal_service"]["source"] == "paco-vla"
    present = trial.samples["proposal_present"].astype(bool)
    assert counts["replies"] >= 10 and counts["error_replies"] == 0 and present.sum() >= 10
    assert trial.samples["accepted"].sum() >= 1  # the model's proposals reach the shield and some pass the gate
    rejected = trial.samples["gate_reasons"][present & ~trial.samples["accepted"].astype(bool)]
    assert np.all((rejected & ~int(GateReason.BINDING)) == 0)  # the only rejections are its own abstentions
    print(f"lock-step twin trial on paco-vla: {result.stop_reason}, task {result.task_success}, "
          f"{int(present.sum())} proposals, {int(trial.samples['accepted'].sum())} accepted")


@pytest.mark.slow
def test_paco_robot_run_vla_on_the_twin_gives_the_paco_vla_row_of_table_4(tmp_path):
    """`paco robot run --robot twin --direct --realtime --cameras --camera-mounts M --method paco-vla --vla URL
    --instruction TEXT` against `paco serve proposal --plugin experiments.vla_serve --source paco-vla`, then
    the oracle on the same pairs, then `paco robot report`: a PaCo-VLA (remote) row beside the oracle's."""
    import subprocess
    import sys

    from experiments.cli import robot as robot_cli
    from hardware.report import build_table4

    mounts = tmp_path / "mounts.json"
    assert vla_serve.main(["mounts", "--out", str(mounts)]) == 0
    server = subprocess.Popen([sys.executable, "-m", "experiments.cli", "serve", "proposal", "--plugin",
                               "experiments.vla_serve", "--source", "paco-vla", "--checkpoint", str(DEFAULT_CHECKPOINT),
                               "--port", "0", "--quiet"], stdout=subprocess.PIPE, text=True)
    try:
        line = server.stdout.readline()
        assert line.startswith("listening on ") and "paco-vla" in line, line
        url = line.split()[2]
        common = ["run", "--robot", "twin", "--direct", "--realtime", "--cameras", "--camera-size", "160x120",
                  "--camera-mounts", str(mounts), "--trials", "1", "--max-overruns", "10000", "--out", str(tmp_path)]
        assert robot_cli.main(common + ["--method", "paco-vla", "--vla", url, "--instruction", INSTRUCTION]) == 0
        vla_trial, = sorted((tmp_path / "trials").rglob("*.trial"))
        assert robot_cli.main(common + ["--method", "oracle"]) == 0
    finally:
        server.terminate()
        server.wait(10)
    table = build_table4(tmp_path / "trials")
    labels = [row[0] for row in table.rows]
    assert "PaCo-VLA (remote)" in labels and "Oracle script (privileged)" in labels, labels
    # the learned model's trial replays: both videos on the F/T clock, in one rerun recording with the trace
    from hardware import trial_view
    from hardware.recorder import read_trial
    from hardware.video import read_trial_cameras

    trial = read_trial(vla_trial)
    assert trial.header["method"].startswith("paco-vla"), trial.header["method"]
    streams = read_trial_cameras(vla_trial, trial.header)
    time_s = trial.samples["time_s"]
    assert set(streams) == {"wrist", "external"}
    for stream in streams.values():
        stamps = stream.meta["stamp_s"]
        assert not stream.cut and stream.num_frames >= 10
        # real time: the cameras run on their own threads on the loop's clock, from the reset to the close
        assert abs(stamps[0] - time_s[0]) < 0.1 and abs(stamps[-1] - time_s[-1]) < 0.1
        assert abs(np.median(np.diff(stamps)) - 1 / 30) < 2e-3
    summary = trial_view.record_trial_view(vla_trial, tmp_path / "vla_trial.rrd")
    assert summary["frames"] == {role: stream.num_frames for role, stream in streams.items()}
    assert summary["samples"] == trial.num_samples and (tmp_path / "vla_trial.rrd").stat().st_size > 10_000


def test_paco_vla_is_a_method_only_a_server_runs_and_its_options_are_checked(tmp_path, capsys):
    from experiments.cli import robot as robot_cli
    from hardware.remote_service import vla_plan
    from hardware.sources import method, method_names

    assert "paco-vla" not in method_names(["all"]) and method("paco-vla").remote_only
    assert not method("paco-vla").privileged and method("paco-vla").record_name == "paco-vla"
    with pytest.raises(ValueError, match="only through a proposal server"):
        method("paco-vla").make_service(CONFIG)
    assert vla_plan("ws://127.0.0.1:9", ("paco-vla",), None, None, "realtime").sources == (("paco-vla", "paco-vla"),)
    base = ["run", "--robot", "twin", "--direct", "--out", str(tmp_path)]
    for argv, message in ((base + ["--method", "paco-vla"], "needs --vla"),
                          (base + ["--instruction", "insert it"], "--instruction goes with --vla"),
                          (base + ["--camera-mounts", str(tmp_path / "none.json")], "apply with --cameras")):
        with pytest.raises(SystemExit):
            robot_cli.main(argv)
        assert message in capsys.readouterr().err
    bad = tmp_path / "bad.json"
    bad.write_text('{"format": "paco-camera-mounts/1", "mounts": {"wrist": {"rotation": [[1,0,0],[0,1,0],[0,0,1]], '
                   '"translation_m": [0,0,0], "parent": "base", "child": "c"}}}')
    from hardware.twin_cameras import load_mounts

    with pytest.raises(ValueError, match="must have parent 'tool'"):
        load_mounts(bad)
