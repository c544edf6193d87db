"""Checks of the JAX camera (`envs.camera`) against C MuJoCo, and what its pixels resolve.

Owns `compare_with_mujoco_renderer` (our views beside MuJoCo's GL renderer on one instance, with
`agree_up_to_silhouettes` as the per-pixel criterion; `GLUnavailable` where no GL context exists),
`shift_pixels` (how many pixels a fixture shift spans at the mouth per camera and resolution) and the command
line behind them: `python -m envs.camera_check --compare out.png | --shift-pixels`. Apart from
`envs.camera` because it builds the environment (`envs.insertion`), which itself uses the camera.
"""

from __future__ import annotations

import argparse
import json
import sys

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from mujoco import mjx

from envs.camera import BACKGROUND_ID, SceneCameras, Views, project, render_views
from envs.insertion import EnvConfig, InsertionEnv, c_model_with_params
from envs.scene import HOME_TIP_HEIGHT_M, SceneConfig, build_mjcf
from envs.tasks import sample_task


# ------------------------------------------------------------------ comparison with MuJoCo's GL renderer


def agree_up_to_silhouettes(ours, theirs) -> np.ndarray:
    """(H, W) bool: the ids agree, or the other image's id occurs among the pixel's 8 neighbours (in ours,
    or ours among theirs): a disagreement that only a ray grazing an edge can cause."""
    ours, theirs = np.asarray(ours), np.asarray(theirs)
    height, width = ours.shape
    pad_ours, pad_theirs = np.pad(ours, 1, constant_values=-2), np.pad(theirs, 1, constant_values=-2)
    near = np.zeros(ours.shape, bool)
    for dr in (-1, 0, 1):
        for dc in (-1, 0, 1):
            window = (slice(1 + dr, 1 + dr + height), slice(1 + dc, 1 + dc + width))
            near |= (pad_ours[window] == theirs) | (pad_theirs[window] == ours)
    return (ours == theirs) | near


def _id_colours(ids) -> np.ndarray:
    """A fixed pseudo-random colour per geom id, black for the background."""
    ids = np.asarray(ids)
    palette = np.random.default_rng(7).integers(40, 256, (int(max(ids.max(), 0)) + 2, 3)).astype(np.uint8)
    return np.where((ids >= 0)[..., None], palette[np.maximum(ids, 0)], 0).astype(np.uint8)


class GLUnavailable(RuntimeError):
    """MuJoCo's renderer could not make a GL context here."""


def compare_with_mujoco_renderer(*, num_ports: int = 3, size: int = 64, seed: int = 0):
    """Render one random instance with ours and with `mujoco.Renderer` (same cameras, same state; sites
    hidden, as they are not geoms). Returns (per-camera agreement dict, image rows for a figure).

    Needs a GL context: MuJoCo reads `MUJOCO_GL` when it is imported, so set it (egl) before Python starts.
    """


    env = InsertionEnv(EnvConfig(scene=SceneConfig(num_ports=num_ports)))
    params = sample_task(jax.random.key(seed), env.config.scene, "hard")
    rng = np.random.default_rng(seed)
    params = params._replace(port_pos=params.port_pos + jnp.asarray(np.append(rng.uniform(-3e-3, 3e-3, 2), 0),
                                                                    params.port_pos.dtype))
    target = np.asarray(params.port_pos)[int(params.target_port)]
    qpos = np.concatenate([target[:2] + rng.uniform(-2e-3, 2e-3, 2), [0.002 - HOME_TIP_HEIGHT_M],
                           rng.uniform(-0.02, 0.02, 3)])
    cameras = SceneCameras.of(env.mj_model, width=size, height=size)

    @jax.jit
    def views_at(params, qpos):
        model = env.model(params)
        data = mjx.make_data(model)
        data = data.replace(qpos=data.qpos.at[:6].set(qpos.astype(data.qpos.dtype)), mocap_pos=env.mocap_positions(params, 0.0, params.target_port).astype(data.qpos.dtype))
        data = mjx.camlight(model, mjx.kinematics(model, data))  # what a camera reads of mjx.forward
        return data, render_views(cameras, model, data)

    data, ours = views_at(params, jnp.asarray(qpos))

    c_model = c_model_with_params(env, params)
    c_data = mujoco.MjData(c_model)
    c_data.qpos[:] = np.asarray(data.qpos, np.float64)
    c_data.mocap_pos[:] = np.asarray(data.mocap_pos, np.float64)
    mujoco.mj_forward(c_model, c_data)
    option = mujoco.MjvOption()
    option.sitegroup[:] = 0
    try:
        renderer = mujoco.Renderer(c_model, height=size, width=size)
    except Exception as error:  # MuJoCo raises FatalError, EGL/GLFW/PyOpenGL their own types
        raise GLUnavailable(f"{type(error).__name__}: {error}") from error
    results, rows = {}, []
    try:
        for name, frame in zip(Views._fields, ours):
            renderer.update_scene(c_data, camera=name, scene_option=option)
            rgb = renderer.render().copy()
            renderer.enable_segmentation_rendering()
            segmentation = renderer.render().copy()
            renderer.disable_segmentation_rendering()
            renderer.enable_depth_rendering()
            depth = renderer.render().copy()
            renderer.disable_depth_rendering()
            gl_ids = np.where(segmentation[..., 1] == mujoco.mjtObj.mjOBJ_GEOM, segmentation[..., 0], BACKGROUND_ID)
            our_ids, our_depth = np.asarray(frame.segmentation), np.asarray(frame.depth)
            same = (gl_ids == our_ids) & (our_ids >= 0)
            relative = np.abs(our_depth[same] - depth[same]) / depth[same]
            results[name] = dict(
                segmentation_agreement=float(np.mean(gl_ids == our_ids)),
                segmentation_agreement_off_silhouettes=float(np.mean(agree_up_to_silhouettes(our_ids, gl_ids))),
                depth_relative_error_median=float(np.median(relative)) if relative.size else 0.0,
                depth_relative_error_p99=float(np.quantile(relative, 0.99)) if relative.size else 0.0,
                geoms_seen=int(len(np.unique(our_ids[our_ids >= 0]))), pixels=int(our_ids.size))
            mismatch = np.where((gl_ids != our_ids)[..., None], np.array([255, 0, 255], np.uint8), 0).astype(np.uint8)
            rows.append([np.asarray(frame.rgb), rgb, _id_colours(our_ids), _id_colours(gl_ids), mismatch])
    finally:
        renderer.close()
    return results, rows


def _save_figure(path, rows, scale: int = 4):
    """ours | MuJoCo | our ids | MuJoCo's ids | where they differ, one row per camera, scaled up."""
    from PIL import Image

    gap = 4
    height, width = rows[0][0].shape[:2]
    canvas = np.full((len(rows) * (height * scale + gap), len(rows[0]) * (width * scale + gap), 3), 255, np.uint8)
    for r, row in enumerate(rows):
        for c, tile in enumerate(row):
            big = np.repeat(np.repeat(tile, scale, axis=0), scale, axis=1)
            top, left = r * (height * scale + gap), c * (width * scale + gap)
            canvas[top:top + height * scale, left:left + width * scale] = big
    Image.fromarray(canvas).save(path)


def shift_pixels(*, sizes=(32, 64), port_counts=(1, 3, 6), shift_m: float = 0.002) -> list:
    """How many pixels a fixture shift of `shift_m` along x and along y spans at the port mouth, per camera
    and image size: the overview at the middle port (its nearest to the image centre) and at the outermost;
    the wrist camera above the mouth at the hover height, the mouth gap (aligned) and full depth."""
    config = EnvConfig()
    rows = []
    for num_ports in port_counts:
        scene = SceneConfig(num_ports=num_ports)
        mj_model = mujoco.MjModel.from_xml_string(build_mjcf(scene))
        ports = scene.default_port_positions()
        for size in sizes:
            cameras = SceneCameras.of(mj_model, width=size, height=size)
            cases = [("overview", "middle port", ports[num_ports // 2], None),
                     ("overview", "outer port", ports[-1], None)]
            if num_ports == port_counts[0]:  # the wrist camera does not depend on the layout
                cases += [("wrist", f"tip {name}", ports[0], height) for name, height in
                          (("hovering 4 mm above", config.reference.hover_height_m), ("aligned 0.5 mm above", config.reference.mouth_gap_m),
                           ("4.5 mm deep", -0.0045))]
            for name, where, mouth, height in cases:
                data = mujoco.MjData(mj_model)
                data.mocap_pos[:] = np.vstack([ports, ports[:1]])  # every slot, then the collider
                if height is not None:
                    data.qpos[:3] = mouth + np.array([0.0, 0.0, height - HOME_TIP_HEIGHT_M])
                mujoco.mj_forward(mj_model, data)
                camera = getattr(cameras, f"{name}_id")
                spans = []
                for axis in range(2):
                    ends = np.asarray(project(getattr(cameras, name), data.cam_xpos[camera],
                                              data.cam_xmat[camera].reshape(3, 3),
                                              np.stack([mouth, mouth + shift_m * np.eye(3)[axis]])))
                    spans.append(float(np.linalg.norm(ends[1] - ends[0])))
                rows.append(dict(camera=name, ports=num_ports if name == "overview" else None, where=where,
                                 size=size, pixels_x=spans[0], pixels_y=spans[1]))
    return rows


def main(argv=None) -> int:

    parser = argparse.ArgumentParser(description="The scene's cameras: --compare writes ours beside MuJoCo's GL "
                                     "renderer (set MUJOCO_GL=egl for headless) and prints one JSON line; "
                                     "--shift-pixels prints how many pixels a 2 mm fixture shift spans.")
    parser.add_argument("--compare", metavar="PNG", help="where to write the side-by-side figure")
    parser.add_argument("--shift-pixels", action="store_true", help="print the 2 mm shift table (Markdown)")
    parser.add_argument("--ports", type=int, default=3)
    parser.add_argument("--size", type=int, default=64, help="square image size, pixels")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    if not (args.compare or args.shift_pixels):
        parser.error("give --compare PNG and/or --shift-pixels")
    if args.shift_pixels:
        print("| camera | ports | where | image | 2 mm along x, pixels | 2 mm along y, pixels |")
        print("|---|---|---|---|---|---|")
        for row in shift_pixels():
            print(f"| {row['camera']} | {row['ports'] or 'any'} | {row['where']} | {row['size']}x{row['size']} | "
                  f"{row['pixels_x']:.1f} | {row['pixels_y']:.1f} |")
    if not args.compare:
        return 0
    try:
        results, rows = compare_with_mujoco_renderer(num_ports=args.ports, size=args.size, seed=args.seed)
    except GLUnavailable as error:  # say so on stdout, for scripts and tests, and fail
        print(json.dumps(dict(skipped=str(error))))
        return 2
    _save_figure(args.compare, rows)
    print("rows: overview, wrist; columns: ours, MuJoCo, our ids, MuJoCo's ids, where the ids differ",
          file=sys.stderr)
    print(json.dumps(dict(image=str(args.compare), size=args.size, ports=args.ports, seed=args.seed, **results)))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
