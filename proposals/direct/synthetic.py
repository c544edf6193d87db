"""A synthetic stand-in for the simulator's demonstrations: coloured ports, an instruction naming one, an expert.

Owns `SyntheticTask` (its geometry and expert gains), `generate_episodes` and `write_synthetic_shards`. It
produces exactly the `proposals.direct.data` format, so every policy, the trainer and the runner can be
tested before the real demonstrations exist, on a task that needs both vision and language:

* the scene: one port of each of `colours` (red, green, blue by default) at random, well-separated places in
  a square workspace; the end effector (EE) starts at a random place above it with a small tilt;
* each layout is used `targets_per_layout` times, instructed to a different port each time (the paired
  "same geometry, different instruction" design of the semantic tables), so images alone cannot tell the
  action;
* the instruction names the colour of one port ("insert the peg into the red port", three phrasings); its
  embedding is a fixed random unit vector per colour plus a smaller one per phrasing (a frozen embedding model
  maps paraphrases close together), its tokens index a 20-word vocabulary;
* cameras: an overview of the whole workspace (ports, and the EE as a white dot) and a wide wrist view
  centred on the EE (every port stays in view, offset from the image centre as it is from the EE); the
  depth channel is the distance from each camera (ports stand 20 mm proud);
* proprio: wrench (a contact force once the peg is below the port's mouth, plus sensor noise), TCP pose,
  time in trial, committed stage (1 once the EE has been aligned over the target);
* the expert: move laterally toward the instructed port (proportional, `gain`, under a speed limit), hold
  the hover height, level the tilt; once aligned, descend at `descent_per_step_m` to the insertion depth.
  Execution adds noise, so states off the expert's path appear in the data.

Only the instructed port's position (from the images, selected by the language) and the EE state (proprio)
determine the lateral action: a policy that ignores either predicts the wrong direction.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np

from proposals.direct.data import (DEFAULT_PROPRIO_NAMES, DEFAULT_VIEW_NAMES, INSTRUCTION_EMBEDDING_DIM, Episode,
                                   ShardMetadata, quantise_depth, save_shard)

COLOURS = {"red": (220, 40, 40), "green": (40, 200, 60), "blue": (50, 80, 230), "yellow": (230, 210, 40)}
PHRASINGS = ("insert the peg into the {colour} port",
             "plug the connector into the {colour} socket",
             "put the plug in the {colour} port")
VOCABULARY = ("<pad>",) + tuple(sorted({w for p in PHRASINGS for w in p.format(colour="").split()} | set(COLOURS)))
INSTRUCTION_LENGTH = 8
DEPTH_RANGE_M = (0.2, 0.7)
_EMBEDDING_SEED = 384  # the "embedding model" is fixed, whatever the data seed


@dataclasses.dataclass(frozen=True)
class SyntheticTask:
    image_size: int = 32
    colours: tuple = ("red", "green", "blue")  # one port of each, shuffled places; COLOURS has a fourth
    targets_per_layout: int = 3  # episodes per port layout, each to a different port (paired instructions)
    episode_steps: int = 14
    workspace_half_width_m: float = 0.05
    port_half_width_m: float = 0.012
    min_port_separation_m: float = 0.035
    wrist_view_half_width_m: float = 0.1  # wide: every port stays in view, seen relative to the EE
    gain: float = 0.5  # lateral and height: fraction of the remaining error per policy period
    max_lateral_step_m: float = 0.01  # the expert's speed limit (10 cm/s at 10 Hz)
    hover_height_m: float = 0.02  # above the port's mouth (z = 0)
    alignment_radius_m: float = 0.004
    descent_per_step_m: float = 0.004
    insertion_depth_m: float = 0.012
    tilt_gain: float = 0.25
    initial_tilt_rad: float = 0.02
    execution_noise_m: float = 0.0015
    contact_stiffness_n_per_m: float = 800.0
    wrench_noise: float = 0.05
    policy_rate_hz: float = 10.0

    def __post_init__(self):
        object.__setattr__(self, "colours", tuple(self.colours))
        if not (self.colours and set(self.colours) <= set(COLOURS) and len(set(self.colours)) == len(self.colours)):
            raise ValueError(f"SyntheticTask.colours must be distinct names from {tuple(COLOURS)}, got {self.colours}")
        if not 1 <= self.targets_per_layout <= len(self.colours):
            raise ValueError(f"SyntheticTask.targets_per_layout must be in [1, {len(self.colours)}], "
                             f"got {self.targets_per_layout}")
        if self.image_size < 8 or self.episode_steps < 2:
            raise ValueError(f"SyntheticTask needs image_size >= 8 and episode_steps >= 2, got {self}")

    def metadata(self) -> ShardMetadata:
        return ShardMetadata(policy_rate_hz=self.policy_rate_hz, depth_range_m=DEPTH_RANGE_M,
                             view_names=DEFAULT_VIEW_NAMES, proprio_names=DEFAULT_PROPRIO_NAMES,
                             vocabulary_size=len(VOCABULARY), instruction_embedding_model="synthetic-random-unit")


def _embedding_table():
    rng = np.random.default_rng(_EMBEDDING_SEED)
    colour_vectors = {c: rng.standard_normal(INSTRUCTION_EMBEDDING_DIM) for c in COLOURS}
    phrasing_vectors = [rng.standard_normal(INSTRUCTION_EMBEDDING_DIM) for _ in PHRASINGS]
    return colour_vectors, phrasing_vectors


def instruction(colour: str, phrasing: int) -> tuple[str, np.ndarray, np.ndarray]:
    """(text, embedding float32 (384,), tokens int32 (INSTRUCTION_LENGTH,)) of one instruction."""
    colour_vectors, phrasing_vectors = _embedding_table()
    text = PHRASINGS[phrasing].format(colour=colour)
    vector = colour_vectors[colour] + 0.5 * phrasing_vectors[phrasing]
    tokens = np.zeros(INSTRUCTION_LENGTH, np.int32)
    words = [VOCABULARY.index(w) for w in text.split()]
    tokens[:len(words)] = words
    return text, (vector / np.linalg.norm(vector)).astype(np.float32), tokens


def _render(task: SyntheticTask, centre_xy, half_width_m, camera_height_m, ports, colours, ee_xyz, draw_ee):
    """One (S, S, 4) uint8 view looking down, centred at `centre_xy`, covering +-half_width_m."""
    size = task.image_size
    pixel_centres = (np.arange(size) + 0.5) / size * 2.0 - 1.0
    xs = centre_xy[0] + half_width_m * pixel_centres[None, :]
    ys = centre_xy[1] + half_width_m * pixel_centres[:, None]
    rgb = np.full((size, size, 3), 90, np.uint8)
    depth = np.full((size, size), camera_height_m, np.float64)
    for (px, py), colour in zip(ports, colours):
        inside = (np.abs(xs - px) <= task.port_half_width_m) & (np.abs(ys - py) <= task.port_half_width_m)
        rgb[inside] = COLOURS[colour]
        depth[inside] = camera_height_m - 0.02
    if draw_ee:
        marker = (np.abs(xs - ee_xyz[0]) <= 0.002) & (np.abs(ys - ee_xyz[1]) <= 0.002)
        rgb[marker] = (255, 255, 255)
        depth[marker] = camera_height_m - 0.02 - max(ee_xyz[2], 0.0) - 0.01
    return np.concatenate([rgb, quantise_depth(depth, DEPTH_RANGE_M)[..., None]], axis=-1)


def _place_ports(task: SyntheticTask, rng) -> np.ndarray:
    limit = task.workspace_half_width_m - task.port_half_width_m - 0.003
    while True:
        ports = rng.uniform(-limit, limit, size=(len(task.colours), 2))
        gaps = np.linalg.norm(ports[:, None] - ports[None, :], axis=-1) + np.eye(len(task.colours))
        if gaps.min() >= task.min_port_separation_m:
            return ports


def generate_episode(task: SyntheticTask, rng: np.random.Generator, ports: np.ndarray, target_index: int) -> Episode:
    """One expert episode in a given port layout, instructed to the port `target_index`."""
    colours = list(task.colours)
    _, embedding, tokens = instruction(colours[target_index], int(rng.integers(len(PHRASINGS))))
    target = ports[target_index]
    position = np.concatenate([rng.uniform(-task.workspace_half_width_m, task.workspace_half_width_m, 2),
                               [task.hover_height_m + rng.uniform(-0.005, 0.01)]])
    tilt = rng.uniform(-task.initial_tilt_rad, task.initial_tilt_rad, 3)
    stage = 0.0
    steps = task.episode_steps
    images, proprio, actions = [], [], []
    for t in range(steps):
        if stage == 0.0 and np.linalg.norm(target - position[:2]) < task.alignment_radius_m:
            stage = 1.0
        lateral = task.gain * (target - position[:2])
        lateral *= min(1.0, task.max_lateral_step_m / max(np.linalg.norm(lateral), 1e-12))
        if stage == 0.0:
            vertical = task.gain * (task.hover_height_m - position[2])
        else:
            vertical = max(-task.descent_per_step_m, -task.insertion_depth_m - position[2])
        action = np.concatenate([lateral, [vertical], -task.tilt_gain * tilt])
        penetration = max(-position[2], 0.0)
        wrench = rng.normal(0.0, task.wrench_noise, 6)
        wrench[2] += task.contact_stiffness_n_per_m * penetration * 0.01  # N: a soft insertion friction
        proprio.append(np.concatenate([wrench, position, tilt, [t / (steps - 1), stage]]))
        images.append(np.stack([
            _render(task, position[:2], task.wrist_view_half_width_m, position[2] + 0.1, ports, colours,
                    position, draw_ee=False),
            _render(task, (0.0, 0.0), task.workspace_half_width_m, 0.5, ports, colours, position, draw_ee=True),
        ]))
        actions.append(action)
        noise = rng.normal(0.0, task.execution_noise_m, 3)
        position = position + action[:3] + noise * np.array([1.0, 1.0, 0.3])
        tilt = tilt + action[3:] + rng.normal(0.0, 0.002, 3)
    return Episode(images=np.stack(images).astype(np.uint8),
                   instruction_embedding=np.repeat(embedding[None], steps, axis=0),
                   instruction_tokens=np.repeat(tokens[None], steps, axis=0),
                   proprio=np.asarray(proprio, np.float32), action=np.asarray(actions, np.float32))


def generate_episodes(task: SyntheticTask, count: int, seed: int) -> list[Episode]:
    """`count` episodes; each port layout serves `targets_per_layout` consecutive episodes with different
    instructed ports (and start states), so the same images call for different actions."""
    rng = np.random.default_rng(seed)
    episodes = []
    while len(episodes) < count:
        ports = _place_ports(task, rng)
        for target_index in rng.permutation(len(task.colours))[:task.targets_per_layout]:
            episodes.append(generate_episode(task, rng, ports, int(target_index)))
    return episodes[:count]


def write_synthetic_shards(directory, *, train_episodes: int, val_episodes: int, seed: int,
                           episodes_per_shard: int = 100, task: SyntheticTask = SyntheticTask(),
                           suffix: str = ".npz") -> tuple[list[Path], list[Path]]:
    """Train and validation shards of independent episodes (separate seed streams); returns both path lists."""
    directory = Path(directory)
    paths = {}
    for split, count, stream in (("train", train_episodes, 0), ("val", val_episodes, 1)):
        if count < 1:
            raise ValueError(f"write_synthetic_shards: {split}_episodes must be >= 1, got {count}")
        episodes = generate_episodes(task, count, seed=np.random.SeedSequence([seed, stream]).generate_state(1)[0])
        paths[split] = [save_shard(directory / f"{split}-{i // episodes_per_shard:04d}{suffix}",
                                   episodes[i:i + episodes_per_shard], task.metadata())
                        for i in range(0, count, episodes_per_shard)]
    return paths["train"], paths["val"]
