"""Drone meshes built from the catalog's dimensions: body, arms, motors, rotor discs, landing gear."""

from __future__ import annotations

import math

import numpy as np

from skytrace.labelling import drones


def _box_parts(center: np.ndarray, size: np.ndarray) -> list[np.ndarray]:
    """The 6 quads (each (4, 3)) of an axis-aligned box in the body frame."""
    c = (
        np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)]) * size / 2
        + center
    )
    faces = [(0, 1, 3, 2), (4, 5, 7, 6), (0, 1, 5, 4), (2, 3, 7, 6), (0, 2, 6, 4), (1, 3, 7, 5)]
    return [c[list(f)] for f in faces]


def drone_mesh(slug: str) -> list[tuple[np.ndarray, float, float]]:
    """Polygons of a drone in the body frame: (vertices (N, 3), reflectance, opacity)."""
    d = drones.get(slug)
    body_l, body_w = drones.body_dims(d)
    gear = 0.45 * d.height_m if d.landing_gear else 0.0
    body_h = d.height_m - gear
    white = slug.startswith("dji-phantom") or slug.startswith("dji-inspire")
    albedo = 0.85 if white else 0.22
    polys: list[tuple[np.ndarray, float, float]] = []
    for q in _box_parts(np.zeros(3), np.array([body_l, body_w, body_h])):
        polys.append((q, albedo, 1.0))
    arm_t = max(0.012, 0.06 * d.diagonal_m)
    motor = max(0.015, 0.12 * d.prop_m)
    # The propellers spin on the motors' tops, level with the body's top: nothing stands
    # above the discs, so the drone is the catalog's height and its outline is that of
    # drones.silhouette_points, which the box model predicts (motors centred on the rotor
    # plane stood 6 % of a propeller above it: boxes 10-16 % taller than predicted).
    rotor_z = -body_h / 2
    for mx, my in d.motor_xy_m:
        n = math.hypot(mx, my)
        mid = np.array([mx / 2, my / 2, rotor_z + arm_t])
        # An arm is a thin box rotated to point at its motor.
        ang = math.atan2(my, mx)
        rot = drones.yaw_rotation(ang)
        for q in _box_parts(np.zeros(3), np.array([n, arm_t, arm_t])):
            polys.append(((rot @ q.T).T + mid, albedo * 0.8, 1.0))
        motor_centre = np.array([mx, my, rotor_z + motor / 2])
        for q in _box_parts(motor_centre, np.array([motor, motor, motor])):
            polys.append((q, 0.15, 1.0))
        theta = np.linspace(0, 2 * np.pi, drones.ROTOR_RIM_POINTS, endpoint=False)
        disc = np.column_stack(
            [
                mx + d.prop_m / 2 * np.cos(theta),
                my + d.prop_m / 2 * np.sin(theta),
                np.full(len(theta), rotor_z),
            ]
        )
        polys.append((disc, 0.3, 0.45))
    if d.landing_gear:
        for sy in (-1, 1):
            leg = np.array(
                [
                    [-body_l / 2, sy * d.width_m * 0.35, body_h / 2 + gear],
                    [body_l / 2, sy * d.width_m * 0.35, body_h / 2 + gear],
                    [body_l / 2, sy * body_w / 2, body_h / 2],
                    [-body_l / 2, sy * body_w / 2, body_h / 2],
                ]
            )
            polys.append((leg, albedo * 0.9, 1.0))
    return polys
