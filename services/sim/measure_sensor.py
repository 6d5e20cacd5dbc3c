"""Figures of the ZED2-like head camera (docs/sim.md): ``python -m services.sim.measure_sensor``.

1. OpenCV semi-global matching on the rendered pair of a task scene: how much of it finds no
   match (the twin's flat colours) — why the depth is a disparity-domain model.
2. SGBM on a randomly textured plane: the sub-pixel disparity error it reaches where it can match.
3. The model on a plane at several distances: depth error vs distance.
4. Occlusion: which pixels the partner camera cannot see, from its render and as the sim
   computes it (from the camera's own render, continued past the border), on every task.
5. The time of each part at 640x360 (``--timing``: this part only).
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np
import pybullet as p

from services.sim import sensor as zed
from services.sim.camera import render
from services.sim.variation import frame_rng
from services.sim.world import SimWorld, keep_freed_memory
from shared.config import CAMERA_HZ, PHYSICS_HZ
from shared.geometry import make_transform
from shared.objects.scenes import make_scene, tasks
from shared.robot import description as d
from shared.robot.description import HEAD_CAMERA, camera_intrinsics

W, H = 640, 360
K = camera_intrinsics(W, H)
FB = K[0, 0] * HEAD_CAMERA.baseline
R_CAM = np.column_stack([[0, -1, 0], [0, 0, -1], [1, 0, 0]])
T_LEFT = make_transform(R_CAM, [0, 0, 1.0])
T_RIGHT = make_transform(R_CAM, [0, -HEAD_CAMERA.baseline, 1.0])


def sgbm(left_rgb, right_rgb, max_disparity=128, block=5):
    matcher = cv2.StereoSGBM_create(minDisparity=0, numDisparities=max_disparity, blockSize=block,
                                    P1=8 * block * block, P2=32 * block * block, disp12MaxDiff=1,
                                    uniquenessRatio=10, speckleWindowSize=100, speckleRange=2)
    gl, gr = (cv2.cvtColor(x, cv2.COLOR_RGB2GRAY) for x in (left_rgb, right_rgb))
    return matcher.compute(gl, gr).astype(np.float32) / 16


def robust_std(x):
    return 1.4826 * np.median(np.abs(x - np.median(x)))


def main():
    world = SimWorld()
    print(f"renderer {world.renderer}")
    # 1. SGBM on task scenes
    for task, split in (("grasp_cup", "in"), ("take_mug", "background")):
        world.reset(make_scene(task, split, 1000))
        images = world.render_cameras(("left", "right"), 0)
        truth = world._render(world.camera_poses("left")[1])[1]
        disparity = sgbm(images["left"].rgb, images["right"].rgb)
        seen = truth > 0
        ok = seen & (disparity > 0)
        z = np.where(ok, FB / np.maximum(disparity, 1e-6), 0)
        err = np.abs(z - truth)[ok]
        model_holes = 1 - (seen & (images["left"].depth > 0)).sum() / seen.sum()
        print(f"{task}/{split}: SGBM holes {1 - ok.sum() / seen.sum():.1%}, median |error| {np.median(err) * 100:.1f} cm, "
              f"p90 {np.percentile(err, 90) * 100:.0f} cm; the model's holes {model_holes:.1%}")
    world.close()

    c = p.connect(p.DIRECT)
    # 2. SGBM on a textured plane
    rng = np.random.default_rng(0)
    texture = cv2.resize(rng.integers(0, 255, (256, 256, 3), dtype=np.uint8), (1024, 1024),
                         interpolation=cv2.INTER_NEAREST)
    with tempfile.TemporaryDirectory() as tmp:
        path = str(Path(tmp) / "noise.png")
        cv2.imwrite(path, texture)
        tex = p.loadTexture(path, physicsClientId=c)
    for z in (0.6, 1.2):
        shape = p.createVisualShape(p.GEOM_BOX, halfExtents=[0.01, 1.5, 1.5], physicsClientId=c)
        wall = p.createMultiBody(0, -1, shape, basePosition=[z + 0.01, 0, 1], physicsClientId=c)
        p.changeVisualShape(wall, -1, textureUniqueId=tex, physicsClientId=c)
        (lrgb, ldepth), (rrgb, _) = render(c, K, T_LEFT, W, H), render(c, K, T_RIGHT, W, H)
        disparity = sgbm(lrgb, rrgb)
        centre = (slice(90, 270), slice(200, 440))
        d, t = disparity[centre], ldepth[centre]
        ok = d > 0
        print(f"SGBM, textured plane at {z} m: matched {ok.mean():.1%}, disparity error (robust std) "
              f"{robust_std(d[ok] - FB / t[ok]):.2f} px")
        p.removeBody(wall, physicsClientId=c)
    # 3. the model on a flat-coloured plane
    for z in (0.6, 0.8, 1.0, 1.2, 1.5, 2.0, 3.0):
        shape = p.createVisualShape(p.GEOM_BOX, halfExtents=[0.01, 4, 4], rgbaColor=[0.8, 0.6, 0.4, 1],
                                    physicsClientId=c)
        wall = p.createMultiBody(0, -1, shape, basePosition=[z + 0.01, 0, 1], physicsClientId=c)
        lrgb, ldepth = render(c, K, T_LEFT, W, H)
        gray = cv2.cvtColor(lrgb, cv2.COLOR_RGB2GRAY)
        m = zed.stereo_depth(ldepth, None, gray, K, HEAD_CAMERA.baseline, +1, np.random.default_rng(1))
        centre = (slice(90, 270), slice(200, 440))
        mm, tt = m[centre], ldepth[centre]
        ok = mm > 0
        e = mm[ok] - tt[ok]
        print(f"model, flat plane at {z} m: holes {1 - ok.mean():.1%}, error robust std {robust_std(e) * 1000:.1f} mm "
              f"({robust_std(e) / z:.2%} of range), median {np.median(e) * 1000:+.1f} mm")
        p.removeBody(wall, physicsClientId=c)
    p.disconnect(c)


def occlusion():
    """Pixels the partner cannot see: from the partner's render vs reconstructed (sensor.matchable)."""
    world = SimWorld(sensor="ideal")
    w = world.camera_size[0]
    m = round(zed.BEYOND_FRACTION * w)
    rng = np.random.default_rng(0)
    seen = rendered = reconstructed = only_rendered = only_reconstructed = 0
    for task in sorted(tasks()):
        for seed in (1000, 1001):
            world.reset(make_scene(task, "in", seed))
            for pose in range(3):   # the initial pose and two with the arms moved by up to 0.5 rad
                q = d.initial_configuration().copy()
                if pose:
                    for side in d.SIDES:
                        arm = d.arm_slice(side)
                        q[arm] += rng.uniform(-0.5, 0.5, arm.stop - arm.start)
                    world.teleport(q)
                images = world.render_cameras(("left", "right"))
                for name, partner, side in (("left", "right", 1), ("right", "left", -1)):
                    depth = images[name].depth
                    wide = world._render(world.camera_poses(name)[1], side * m)[1]
                    beyond = wide[:, w:] if side > 0 else wide[:, :m]
                    disparity = np.zeros_like(depth)
                    np.divide(np.float32(FB), depth, out=disparity, where=depth > 0)
                    a = ~zed.matchable(disparity, depth, images[partner].depth, FB, side) & (depth > 0)
                    b = ~zed.matchable(disparity, depth, None, FB, side, beyond) & (depth > 0)
                    seen += (depth > 0).sum()
                    rendered, reconstructed = rendered + a.sum(), reconstructed + b.sum()
                    only_rendered, only_reconstructed = only_rendered + (a & ~b).sum(), only_reconstructed + (b & ~a).sum()
    world.close()
    print(f"occlusion, {len(tasks())} tasks x 2 seeds x 3 poses x 2 cameras: the partner cannot see "
          f"{rendered / seen:.2%} of the pixels by its render, {reconstructed / seen:.2%} reconstructed; "
          f"only by its render {only_rendered / seen:.3%}, only reconstructed {only_reconstructed / seen:.3%}")


def pair_frame(world: SimWorld, seq: int):
    """A zed2 left frame from both cameras' renders, with fresh per-frame noise."""
    (rgb, depth), (_, right) = (world._render(world.camera_poses(n)[1]) for n in ("left", "right"))
    rng = frame_rng(world.scene, "left", seq)
    gray = cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY)
    return (zed.apply_rgb(rgb, world.exposure, rng),
            zed.stereo_depth(depth, right, gray, world.K, HEAD_CAMERA.baseline, 1, rng))


def timings(reps: int = 30):
    """Each part of a camera frame at 640x360, interleaved, median (min) of ``reps``: wall time on
    a shared machine wanders, so every figure comes from the same loop. "with the right render
    and fresh noise" is a left frame the way the twin made it before the partner's view was
    reconstructed and the noise came from a per-scene field (today's functions otherwise)."""
    keep_freed_memory()   # as the sim service does
    zed2, ideal = SimWorld(), SimWorld(sensor="ideal")
    for world in (zed2, ideal):
        world.reset(make_scene("grasp_cup", "in", 1000))
    w = zed2.camera_size[0]
    m = round(zed.BEYOND_FRACTION * w)
    left, right = (zed2.camera_poses(n)[1] for n in ("left", "right"))
    wide = zed2._render(left, m)
    lrgb, ldepth, beyond = np.ascontiguousarray(wide[0][:, :w]), np.ascontiguousarray(wide[1][:, :w]), wide[1][:, w:]
    gray = cv2.cvtColor(lrgb, cv2.COLOR_RGB2GRAY)
    frng = frame_rng(zed2.scene, "left", 0)
    rgb_noise, depth_noise = zed2.noise_field().sample(frng)
    parts = {
        "render left": lambda: zed2._render(left),
        f"render left + {m} px past the border": lambda: zed2._render(left, m),
        "render right": lambda: zed2._render(right),
        "RGB effects": lambda: zed.apply_rgb(lrgb, zed2.exposure, rgb_noise),
        "depth model": lambda: zed.stereo_depth(ldepth, None, gray, zed2.K, HEAD_CAMERA.baseline, 1, frng,
                                                noise=depth_noise, beyond=beyond),
        "SGBM itself": lambda: sgbm(lrgb, lrgb),
        "a zed2 left frame": lambda: zed2.render_cameras(("left",), 0),
        "a zed2 left frame with the right render and fresh noise": lambda: pair_frame(zed2, 0),
        "an ideal left frame": lambda: ideal.render_cameras(("left",), 0),
    }
    steps = PHYSICS_HZ // CAMERA_HZ

    def periods(world, depth_every=1):
        """Three camera periods of the realtime sim (physics steps, the left frame, the right frame
        every third period, depth_every as the sim's), per period."""
        for k in range(3):
            world.step(steps)
            for name in ("left", "right") if k == 0 else ("left",):
                world.render_cameras((name,), k, reuse_depth=k % depth_every != 0)

    parts.update({
        f"a realtime camera period ({steps} physics steps, the left frame, a right frame every third), zed2 x3":
            lambda: periods(zed2),
        "the same with depth_every 2, x3": lambda: periods(zed2, 2),
        "the same, ideal, x3": lambda: periods(ideal),
    })
    times = {name: [] for name in parts}
    for fn in parts.values():
        fn()
    for _ in range(reps):
        for name, fn in parts.items():
            t = time.perf_counter()
            fn()
            times[name].append((time.perf_counter() - t) * 1000)
    for name, v in times.items():
        if name.endswith("x3"):   # per camera period
            times[name] = [t / 3 for t in v]
    print(f"640x360, {zed2.renderer}, median (min) of {reps}; a camera period has {1000 / CAMERA_HZ:.1f} ms: " + "; ".join(
        f"{name.removesuffix(', x3')} {np.median(v):.1f} ({min(v):.1f}) ms" for name, v in times.items()))
    for world in (zed2, ideal):
        world.close()


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--timing", action="store_true", help="the timings only")
    args = parser.parse_args()
    if not args.timing:
        main()
        occlusion()
    timings()
