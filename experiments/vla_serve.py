"""The learned proposal model served to the robot: the "paco-vla" source of `paco serve proposal`, and its mounts.

Owns the served source's entry (`ENTRY`, registered in `hardware.served_sources` when this module is imported:
`paco serve proposal --plugin experiments.vla_serve --source paco-vla --checkpoint CKPT`), its loader
(`load_served`: `proposals.vla.robot_inputs.RobotVLA` on the checkpoint, torch on the CPU, as a batched
`ServedSource`), `camera_mounts` (the checkpoint's camera poses as `hardware.cameras.RigidTransform`s in the
robot's frames) and the command `python -m experiments.vla_serve mounts --checkpoint CKPT --out FILE`, which
writes them for `paco robot run --cameras --camera-mounts FILE`: the twin's D415 then stands where the model's
overview camera stood, its D435i where the model's wrist camera was (the scene's wrist bracket already is).
It sits in `experiments/` because it joins the two sides (`proposals/` may not import `hardware/`, nor the
other way round); the robot process imports none of it.

Not an oracle: the entry says `oracle=False`, so the proposal server refuses any request carrying the task's
truth before the source is called (`hardware.wire.decode_observation`), and the source itself replaces
`Observation.truth` by None before it reads anything (`RobotVLA.inputs`). The replies: see
`proposals.vla.robot_inputs` (an abstention, for bad input or where the model's validity is below one half,
is a proposal with `binding_valid` False, which the gate rejects).
"""

from __future__ import annotations

import argparse
import logging
import sys
from pathlib import Path
from typing import Optional, Sequence

import numpy as np

from hardware.cameras import RigidTransform
from hardware.served_sources import SOURCES, ServedSource, SourceEntry, register_source
from hardware.twin_cameras import save_mounts
from paco_jax.config import ShieldConfig
from proposals.vla.checkpoint import DEFAULT_CHECKPOINT, read_metadata
from proposals.vla.geometry import CameraGeometry
from proposals.vla.robot_inputs import RobotVLA, VIEW_ROLES, checkpoint_geometry

NAME = "paco-vla"
LOG = logging.getLogger("paco.serve.vla")
_MJ_TO_OPTICAL = np.diag([1.0, -1.0, -1.0])  # MuJoCo camera axes (x right, y up, z back) -> optical (x, y down, z fwd)
OPTICAL_FRAME = "camera_color_optical"


def served_source(model: RobotVLA) -> ServedSource:
    """`model` as a batched `ServedSource`: one `propose_batch` call is one forward pass over every request of
    the batch that is not refused; each kind of refusal is logged once."""
    warned: set = set()

    def propose_batch(requests) -> list:
        replies = model.propose_batch([request.observation for request in requests],
                                      [request.instruction for request in requests])
        if model.last_refusal is not None:
            code = model.last_refusal.split(":", 1)[0]
            if code not in warned:  # once per kind: a stream of stale frames would flood the log
                warned.add(code)
                LOG.warning("paco-vla abstains: %s", model.last_refusal)
        return replies

    return ServedSource(name=NAME, oracle=False, propose_batch=propose_batch, batched=True,
                        description=f"the learned proposal model {model.path.name} (torch, CPU), never an oracle")


def load_served(checkpoint: Optional[Path], config: ShieldConfig) -> ServedSource:
    """The served source of `checkpoint` for the server's shield `config` (its schedules checked against the
    boxes), with the frozen MiniLM encoder loaded and one torch thread."""
    return served_source(RobotVLA(checkpoint, config))


ENTRY = SourceEntry(name=NAME, oracle=False, method=NAME, takes_checkpoint=True,
                    load=load_served,
                    description="the learned vision-language proposal model on the robot's RealSense frames")
if NAME not in SOURCES:
    register_source(ENTRY)


def camera_mounts(geometry: CameraGeometry) -> dict:
    """role -> RigidTransform: the model's cameras in the robot's frames (the overview in the base frame, which
    is the twin's world; the wrist camera in the tool frame, whose origin is the TCP = the carrier's tip)."""
    parents = {"overview": "base", "wrist": "tool"}
    mounts = {}
    for view, role in VIEW_ROLES.items():
        camera = getattr(geometry, view)
        mounts[role] = RigidTransform(np.asarray(camera.xmat) @ _MJ_TO_OPTICAL, np.asarray(camera.position),
                                      parents[view], OPTICAL_FRAME)
    return mounts


def main(argv: Optional[Sequence[str]] = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m experiments.vla_serve",
                                     description="The learned model's camera mounts, for the twin's cameras.")
    commands = parser.add_subparsers(dest="action", required=True)
    sub = commands.add_parser("mounts", help="write the checkpoint's camera poses as a camera mounts file")
    sub.add_argument("--checkpoint", type=Path, default=DEFAULT_CHECKPOINT)
    sub.add_argument("--out", type=Path, required=True)
    args = parser.parse_args(argv)
    try:
        geometry = checkpoint_geometry(read_metadata(args.checkpoint), args.checkpoint)
    except (OSError, ValueError) as error:
        parser.exit(2, f"vla_serve: error: --checkpoint {args.checkpoint}: {error}\n")
    path = save_mounts(args.out, camera_mounts(geometry),
                       note=f"the camera poses of {args.checkpoint.name} (its training data's cameras)")
    print(f"wrote {path}: external and wrist camera mounts of {args.checkpoint}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
