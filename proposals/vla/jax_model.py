"""The proposal model's forward pass in JAX: what runs inside the batched simulator sweep (no torch there).

Owns `params_from_torch` (a torch `state_dict`, or the numpy arrays of a checkpoint, -> the params pytree: a
dict of float32 JAX arrays under the torch names) and `apply(params, inputs, config) -> outputs`, the same
function as `model.ProposalModel.forward` on the same input and output dicts (batch-first), written name for
name after `model.py` (`image_channels`, `bilinear_sample`, `glimpse_points`, `slot_geometry`,
`proprio_features`, `conv_encoder`, `attention`, `block`). Pure and float32: `jax.jit(apply,
static_argnames="config")` and `jax.vmap` (over a leading axis in front of the batch) both work.
tests/test_vla_model.py holds it to torch on random inputs and on a trained checkpoint (relative 1e-4).

Imports neither torch nor the model module: a checkpoint's arrays come from `checkpoint.load_weights`.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np

from proposals.vla.config import CAMERAS, NUM_REGIMES, NUM_SLOTS, NUM_STAGES, VLAConfig

MIN_DEPTH_M = 1e-3


def params_from_torch(state_dict) -> dict:
    """{name: float32 jax array} of a torch state_dict (tensors) or of a checkpoint's numpy arrays."""
    def convert(value):
        array = value.detach().cpu().numpy() if hasattr(value, "detach") else np.asarray(value)
        return jnp.asarray(array, jnp.float32)
    return {name: convert(value) for name, value in state_dict.items()}


# ------------------------------------------------------------------------------------------ feature functions


def image_channels(rgb, depth, config: VLAConfig):
    """(N, 5, H, W): rgb / 255 - 0.5, centred log-depth x `depth_contrast` (clipped to +-5), log-depth / 3."""
    colour = jnp.transpose(rgb.astype(jnp.float32), (0, 3, 1, 2)) / 255.0 - 0.5
    log_depth = jnp.log(jnp.maximum(depth.astype(jnp.float32), MIN_DEPTH_M))
    centred = log_depth - log_depth.mean(axis=(1, 2), keepdims=True)
    relief = jnp.clip(centred * config.depth_contrast, -5.0, 5.0)
    return jnp.concatenate([colour, relief[:, None], log_depth[:, None] / 3.0], axis=1)


def bilinear_sample(features, points):
    """(N, S, C) bilinear samples of `features` (N, C, Hf, Wf) at feature-pixel coordinates `points`
    (N, S, 2) = (column, row), pixel c spanning [c, c + 1); zero outside the map."""
    N, C, Hf, Wf = features.shape
    x = points[..., 0] - 0.5
    y = points[..., 1] - 0.5
    x0, y0 = jnp.floor(x), jnp.floor(y)
    flat = features.reshape(N, C, Hf * Wf)
    out = jnp.zeros((N, points.shape[1], C), features.dtype)
    for dx, dy in ((0, 0), (1, 0), (0, 1), (1, 1)):
        xi, yi = x0 + dx, y0 + dy
        weight = (1 - jnp.abs(x - xi)) * (1 - jnp.abs(y - yi))
        inside = (xi >= 0) & (xi <= Wf - 1) & (yi >= 0) & (yi <= Hf - 1)
        index = (jnp.clip(yi, 0, Hf - 1) * Wf + jnp.clip(xi, 0, Wf - 1)).astype(jnp.int32)
        gathered = jnp.take_along_axis(flat, index[:, None, :], axis=2)  # (N, C, S)
        out = out + jnp.transpose(gathered * (weight * inside)[:, None, :], (0, 2, 1))
    return out


def glimpse_offsets(config: VLAConfig) -> list:
    G = config.glimpse
    steps = [(i - (G - 1) / 2) * config.glimpse_spacing for i in range(G)]
    return [(dx, dy) for dy in steps for dx in steps]


def glimpse_points(slot_pixels, image_size: tuple, feature_size: tuple, config: VLAConfig):
    (H, W), (Hf, Wf) = image_size, feature_size
    centre = slot_pixels * jnp.asarray([Wf / W, Hf / H], jnp.float32)
    offsets = jnp.asarray(glimpse_offsets(config), jnp.float32)
    return (centre[:, :, None, :] + offsets[None, None]).reshape(slot_pixels.shape[0], -1, 2)


def slot_geometry(inputs: dict, config: VLAConfig):
    parts = []
    for camera in CAMERAS:
        H, W = config.image_size(camera)
        pixels = inputs[f"{camera}_slot_pixels"].astype(jnp.float32)
        unit = pixels / jnp.asarray([W, H], jnp.float32) * 2 - 1
        inside = ((unit > -1) & (unit < 1)).all(axis=-1, keepdims=True).astype(jnp.float32)
        parts += [jnp.clip(unit, -2.0, 2.0), inside]
    relative = inputs["believed_ports"].astype(jnp.float32)
    parts += [relative / config.coarse_length_m, jnp.arcsinh(relative / config.fine_length_m)]
    return jnp.concatenate(parts, axis=-1)


def proprio_features(inputs: dict, config: VLAConfig):
    wrench = inputs["wrench"].astype(jnp.float32)
    scale = jnp.asarray([config.force_scale_n] * 3 + [config.torque_scale_nm] * 3, jnp.float32)
    pose = inputs["pose"].astype(jnp.float32)
    pose_scale = jnp.asarray([config.pose_length_m] * 3 + [config.pose_angle_rad] * 3, jnp.float32)
    stage = jax.nn.one_hot(jnp.clip(inputs["stage"], 0, NUM_STAGES - 1), NUM_STAGES, dtype=jnp.float32)
    bound = (inputs["binding"] >= 0).astype(jnp.float32)[:, None]
    goal = inputs["goal_reached"].astype(jnp.float32)[:, None]
    age = jnp.clip(inputs["frames_age_s"].astype(jnp.float32) / config.frames_age_scale_s, 0.0, 10.0)[:, None]
    age = age if config.use_frames_age else jnp.zeros_like(age)
    return jnp.concatenate([jnp.arcsinh(wrench / scale), pose / pose_scale, stage, bound, goal, age], axis=-1)


# --------------------------------------------------------------------------------------------------- modules


def linear(params: dict, name: str, x):
    return x @ params[f"{name}.weight"].T + params[f"{name}.bias"]


def layer_norm(params: dict, name: str, x, eps: float):
    mean = x.mean(axis=-1, keepdims=True)
    variance = jnp.square(x - mean).mean(axis=-1, keepdims=True)
    return (x - mean) / jnp.sqrt(variance + eps) * params[f"{name}.weight"] + params[f"{name}.bias"]


def gelu(x):
    return jax.nn.gelu(x, approximate=False)  # torch's default GELU (erf)


def conv_encoder(params: dict, name: str, x, config: VLAConfig):
    for index, (_, stride) in enumerate(config.conv):
        weight, bias = params[f"{name}.convs.{index}.weight"], params[f"{name}.convs.{index}.bias"]
        x = jax.lax.conv_general_dilated(x, weight, window_strides=(stride, stride), padding=((1, 1), (1, 1)),
                                         dimension_numbers=("NCHW", "OIHW", "NCHW"),
                                         precision=jax.lax.Precision.HIGHEST)
        x = gelu(x + bias[None, :, None, None])
    return x


def attention(params: dict, name: str, x, key_mask, heads: int):
    N, T, D = x.shape
    qkv = linear(params, f"{name}.qkv", x).reshape(N, T, 3, heads, D // heads)
    q, k, v = jnp.transpose(qkv, (2, 0, 3, 1, 4))
    bias = jnp.where(key_mask, 0.0, -1e9).astype(x.dtype)[:, None, None, :]
    scores = q @ jnp.swapaxes(k, -1, -2) / math.sqrt(D // heads) + bias
    mixed = jax.nn.softmax(scores, axis=-1) @ v
    return linear(params, f"{name}.out", jnp.swapaxes(mixed, 1, 2).reshape(N, T, D))


def block(params: dict, name: str, x, key_mask, config: VLAConfig):
    eps = config.layer_norm_eps
    x = x + attention(params, f"{name}.attention", layer_norm(params, f"{name}.norm1", x, eps), key_mask,
                      config.heads)
    hidden = gelu(linear(params, f"{name}.fc1", layer_norm(params, f"{name}.norm2", x, eps)))
    return x + linear(params, f"{name}.fc2", hidden)


def apply(params: dict, inputs: dict, config: VLAConfig) -> dict:
    """The outputs of `model.ProposalModel.forward` for batch-first `inputs` (data.input_spec's fields)."""
    N = inputs["wrench"].shape[0]
    slot = jnp.zeros((N, NUM_SLOTS, config.width), jnp.float32)
    views = []
    for camera in CAMERAS:
        features = conv_encoder(params, f"encoders.{camera}",
                                image_channels(inputs[f"{camera}_rgb"], inputs[f"{camera}_depth"], config), config)
        Hf, Wf = features.shape[-2:]
        points = glimpse_points(inputs[f"{camera}_slot_pixels"].astype(jnp.float32), config.image_size(camera),
                                (Hf, Wf), config)
        sampled = bilinear_sample(features, points).reshape(N, NUM_SLOTS, -1)
        slot = slot + linear(params, f"glimpse.{camera}", sampled)
        views.append(linear(params, f"pooled.{camera}", features.mean(axis=(2, 3))))
    present = inputs["port_present"].astype(bool)
    binding_in = inputs["binding"]
    committed = jax.nn.one_hot(jnp.clip(binding_in, 0, NUM_SLOTS - 1), NUM_SLOTS, dtype=jnp.float32)
    committed = committed * (binding_in >= 0)[:, None]
    flags = jnp.stack([present.astype(jnp.float32), committed], axis=-1)
    slot = slot + linear(params, "slot_geometry", jnp.concatenate([slot_geometry(inputs, config), flags], axis=-1))

    tokens = inputs["instruction_tokens"]
    words = params["word.weight"][tokens] + params["position"][None]
    word_mask = tokens != 0
    for index in range(config.language_layers):
        words = block(params, f"language.{index}", words, word_mask, config)
    sentence = linear(params, "sentence", inputs["instruction_embedding"].astype(jnp.float32))

    types = params["types"]
    summary = jnp.broadcast_to(types[0], (N, config.width))
    sequence = jnp.concatenate([
        summary[:, None], (linear(params, "proprio", proprio_features(inputs, config)) + types[1])[:, None],
        (sentence + types[2])[:, None], (views[0] + types[3])[:, None], (views[1] + types[4])[:, None],
        slot + types[5], words + types[6]], axis=1)
    mask = jnp.concatenate([jnp.ones((N, 5 + NUM_SLOTS), bool), word_mask], axis=1)
    for index in range(config.fusion_layers):
        sequence = block(params, f"fusion.{index}", sequence, mask, config)
    sequence = layer_norm(params, "norm", sequence, config.layer_norm_eps)
    summary_out, slot_out = sequence[:, 0], sequence[:, 5:5 + NUM_SLOTS]

    binding = linear(params, "binding_head", slot_out)[..., 0]
    binding = jnp.where(present, binding, -jnp.inf)
    weights = jax.nn.softmax(jnp.where(present, binding, -1e30), axis=-1) * present
    shift_mm = (weights[..., None] * linear(params, "shift_head", slot_out)).sum(axis=1)
    heads = linear(params, "summary_head", summary_out)
    return {"binding_logits": binding, "regime_logits": heads[:, :NUM_REGIMES],
            "stage_logits": heads[:, NUM_REGIMES:NUM_REGIMES + NUM_STAGES],
            "recovery_logit": heads[:, -2], "valid_logit": heads[:, -1], "shift": shift_mm / 1000.0}
