"""Figures of the ZED2-like head camera (docs/sim.md): ``python -m services.sim.measure_sensor``.

1. OpenCV semi-global matching on the rendered pair of a task scene: how much of it finds no
   match (the twin's flat colours) — why the depth is a disparity-domain model.
2. SGBM on a randomly textured plane: the sub-pixel disparity error it reaches where it can match.
3. The model on a plane at several distances: depth error vs distance.
4. The model on task scenes: hole fraction; and the time of each part at 640x360.
"""

from __future__ import annotations

import tempfile
import time
from pathlib import Path

import cv2
import numpy as np
import pybullet as p

from services.sim import sensor as zed
from services.sim.camera import render
from services.sim.variation import frame_rng
from services.sim.world import SimWorld
from shared.geometry import make_transform
from shared.objects.scenes import make_scene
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
        (lrgb, ldepth), (_, rdepth) = render(c, K, T_LEFT, W, H), render(c, K, T_RIGHT, W, H)
        gray = cv2.cvtColor(lrgb, cv2.COLOR_RGB2GRAY)
        m = zed.stereo_depth(ldepth, rdepth, gray, K, HEAD_CAMERA.baseline, +1, np.random.default_rng(1))
        centre = (slice(90, 270), slice(200, 440))
        mm, tt = m[centre], ldepth[centre]
        ok = mm > 0
        e = mm[ok] - tt[ok]
        print(f"model, flat plane at {z} m: holes {1 - ok.mean():.1%}, error robust std {robust_std(e) * 1000:.1f} mm "
              f"({robust_std(e) / z:.2%} of range), median {np.median(e) * 1000:+.1f} mm")
        p.removeBody(wall, physicsClientId=c)
    p.disconnect(c)

    # 4. timings
    world = SimWorld()
    world.reset(make_scene("grasp_cup", "in", 1000))
    poses = {n: world.camera_poses(n)[1] for n in ("left", "right")}
    def timed(fn, n=10):
        fn()
        t = time.perf_counter()
        for _ in range(n):
            out = fn()
        return (time.perf_counter() - t) / n * 1000, out
    ms_left, (lrgb, ldepth) = timed(lambda: world._render(poses["left"]))
    ms_right, (_, rdepth) = timed(lambda: world._render(poses["right"]))
    frng = frame_rng(world.scene, "left", 0)
    ms_rgb, _ = timed(lambda: zed.apply_rgb(lrgb, world.exposure, frng))
    gray = cv2.cvtColor(lrgb, cv2.COLOR_RGB2GRAY)
    ms_depth, _ = timed(lambda: zed.stereo_depth(ldepth, rdepth, gray, world.K, HEAD_CAMERA.baseline, 1, frng))
    ms_sgbm, _ = timed(lambda: sgbm(lrgb, lrgb))
    ms_all, _ = timed(lambda: world.render_cameras(("left",), 0))
    print(f"640x360, {world.renderer}: render left {ms_left:.1f} ms, render right {ms_right:.1f} ms, "
          f"RGB effects {ms_rgb:.1f} ms, stereo depth model {ms_depth:.1f} ms (SGBM itself: {ms_sgbm:.1f} ms); "
          f"a left frame in all {ms_all:.1f} ms")
    world.close()


if __name__ == "__main__":
    main()
