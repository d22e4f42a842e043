"""Render one clip: scene → per-frame drone and sky → H.264 file, with its ground truth."""

from __future__ import annotations

import json
import math
from dataclasses import asdict
from pathlib import Path

import cv2
import numpy as np

from skytrace.eval.synth.mesh import aircraft_mesh, drone_mesh
from skytrace.eval.synth.scene import (
    SceneConfig,
    attitude,
    camera_path,
    camera_rotation,
    nose_first,
    trajectory,
)
from skytrace.eval.synth.sky import Distractors, SkyRenderer
from skytrace.eval.synth.truth import GroundTruth, sidecar, truth_path
from skytrace.geometry.camera import (
    from_hfov,
    intrinsics_to_metadata,
    normalized,
)
from skytrace.io.files import VideoWriter, atomic_path
from skytrace.types import Intrinsics


def render(path: str | Path, cfg: SceneConfig = SceneConfig()) -> GroundTruth:
    """Render ``cfg`` to an mp4 at ``path``; write ``<path>.truth.csv/json``; return the truth."""
    rng = np.random.default_rng(cfg.seed)
    k = from_hfov(cfg.width_px, cfg.height_px, cfg.hfov_deg)
    k = Intrinsics(k.fx, k.fy, k.cx, k.cy, k.width_px, k.height_px, "given")
    r_cw = camera_rotation(cfg.pitch_deg)
    n = int(round(cfg.duration_s * cfg.fps))
    t = np.arange(n) / cfg.fps
    pos_w, vel_w = trajectory(cfg, k, r_cw, rng, t)
    cam_deg = camera_path(cfg, t, np.random.default_rng([cfg.seed, 1]))
    # Yaw follows the direction of travel with a 1 s lag; while hovering it keeps its last value.
    yaw = np.zeros(n)
    yaw[0] = rng.uniform(-np.pi, np.pi)
    alpha = 1.0 - math.exp(-1.0 / cfg.fps)
    for i in range(1, n):
        if np.linalg.norm(vel_w[i, :2]) > 0.5:
            target = math.atan2(vel_w[i, 1], vel_w[i, 0])
            err = (target - yaw[i - 1] + np.pi) % (2 * np.pi) - np.pi
            yaw[i] = yaw[i - 1] + alpha * err
        else:
            yaw[i] = yaw[i - 1]
    if cfg.aircraft is None:
        mesh = drone_mesh(cfg.drone)
    else:
        mesh = aircraft_mesh(
            cfg.aircraft, cfg.aircraft_span_m, np.random.default_rng([cfg.seed, 3])
        )
    normals_body = []
    for pts, _, _ in mesh:
        nrm = np.cross(pts[1] - pts[0], pts[2] - pts[0])
        normals_body.append(nrm / (np.linalg.norm(nrm) + 1e-12))
    sky = SkyRenderer(cfg, rng)
    cv2.setRNGSeed(cfg.seed)  # sensor noise comes from cv2.randn, seeded for reproducibility
    noise = np.zeros((cfg.height_px, cfg.width_px), np.float32)
    boxes = np.full((n, 4), np.nan)
    visible = np.zeros(n, bool)
    moving = None
    if cfg.camera_motion != "static":
        moving = np.stack([camera_rotation(cfg.pitch_deg + p, y, r) for y, p, r in cam_deg])
    out = Path(path)
    effects = Distractors(cfg, np.random.default_rng([cfg.seed, 2]))
    writer = VideoWriter(
        out,
        cfg.width_px,
        cfg.height_px,
        cfg.fps,
        crf=cfg.crf,
        metadata=intrinsics_to_metadata(k),
        bitrate=cfg.bitrate_kbps * 1000 if cfg.bitrate_kbps else None,
    )
    with writer:
        for i in range(n):
            image = sky.view(t[i], cam_deg[i])
            r_i = r_cw if moving is None else moving[i]
            if cfg.aircraft == "airplane":
                body_to_world = nose_first(vel_w[i], yaw[i])
            else:
                body_to_world = attitude(yaw[i], vel_w[i])
            polys = [(((r_i @ (body_to_world @ p.T)).T + r_i @ pos_w[i]), a, o) for p, a, o in mesh]
            normals = [body_to_world @ nb for nb in normals_body]
            blur = None
            if (
                cfg.motion_blur
            ):  # image motion of the drone's centre over half a frame (1/60 s at 30 fps)
                c0 = r_i @ pos_w[i]
                c1 = r_i @ (pos_w[i] + vel_w[i] / cfg.fps * 0.5)
                blur = (
                    np.array([k.fx, k.fy]) * (normalized(c1) - normalized(c0))
                    if c0[2] > 0.1 and c1[2] > 0.1
                    else None
                )
            box = sky.draw_drone(image, polys, normals, k, blur) if cfg.draw_drone else None
            if box is not None:
                boxes[i], visible[i] = box, True
            image = effects.apply(image, t[i])
            # OpenCV's stubs want arrays for mean and stddev; scalars are documented and work.
            cv2.randn(noise, 0.0, cfg.noise_sigma)  # type: ignore[call-overload]
            image = cv2.add(image, cv2.merge([noise] * 3))
            writer.write(cv2.convertScaleAbs(image))  # rounds and saturates to uint8
    if moving is None:
        pos_c = pos_w @ r_cw.T
        vel_c = vel_w @ r_cw.T
    else:  # the camera frame turns with the camera; velocity is the drone's own, in that frame
        pos_c = np.einsum("tij,tj->ti", moving, pos_w)
        vel_c = np.einsum("tij,tj->ti", moving, vel_w)
    world_from_camera = np.eye(4)
    world_from_camera[:3, :3] = r_cw.T
    truth = GroundTruth(
        np.arange(n),
        t,
        pos_c,
        vel_c,
        pos_w,
        boxes,
        visible,
        yaw,
        cfg.aircraft or cfg.drone,
        k,
        cfg.pitch_deg,
        world_from_camera,
        cam_deg,
    )
    truth.save(truth_path(out))
    with atomic_path(sidecar(truth_path(out), ".scene.json")) as tmp:
        tmp.write_text(json.dumps(asdict(cfg), indent=2))
    return truth
