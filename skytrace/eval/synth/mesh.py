"""Meshes the renderer draws: drones built from the catalog's dimensions (body, arms, motors,
rotor discs, landing gear), and airplanes and helicopters for the classes a drone is told from."""

from __future__ import annotations

import math

import numpy as np

from skytrace.eval.synth.scene import AIRCRAFT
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


def aircraft_mesh(
    kind: str, span_m: float, rng: np.random.Generator
) -> list[tuple[np.ndarray, float, float]]:
    """Polygons of a fixed-wing airplane or a helicopter in the body frame (x forward, y right,
    z down, metres), like :func:`drone_mesh`; ``span_m`` is the wingspan or the main rotor's
    diameter. Proportions and paint are drawn from ``rng``, so every clip shows another
    airframe: a swept or straight wing, engines or none, skids or none."""
    if kind == "airplane":
        return _airplane(span_m, rng)
    if kind == "helicopter":
        return _helicopter(span_m, rng)
    raise ValueError(f"aircraft must be one of {', '.join(AIRCRAFT)}, got {kind!r}")


def _airplane(span: float, rng: np.random.Generator) -> list[tuple[np.ndarray, float, float]]:
    paint = float(rng.choice([rng.uniform(0.75, 0.95), rng.uniform(0.15, 0.5)], p=[0.7, 0.3]))
    length = span * rng.uniform(0.75, 1.1)
    girth = length * rng.uniform(0.07, 0.11)
    polys = [(q, paint, 1.0) for q in _box_parts(np.zeros(3), np.array([length, girth, girth]))]
    chord = span * rng.uniform(0.09, 0.17)
    sweep = span / 2 * rng.uniform(0.0, 0.6)  # how far back the tip's leading edge sits
    root_x = length * rng.uniform(0.0, 0.15)
    taper = rng.uniform(0.35, 1.0)
    for side in (-1, 1):
        wing = np.array(
            [
                [root_x, 0.0, 0.0],
                [root_x - sweep, side * span / 2, -0.02 * span],
                [root_x - sweep - taper * chord, side * span / 2, -0.02 * span],
                [root_x - chord, 0.0, 0.0],
            ]
        )
        polys.append((wing, paint * 0.95, 1.0))
        tail_span = span * rng.uniform(0.14, 0.2)
        tail_x = -length / 2 + chord * 0.5
        tail = np.array(
            [
                [tail_x, 0.0, 0.0],
                [tail_x - 0.3 * chord, side * tail_span, 0.0],
                [tail_x - 0.7 * chord, side * tail_span, 0.0],
                [tail_x - 0.6 * chord, 0.0, 0.0],
            ]
        )
        polys.append((tail, paint * 0.9, 1.0))
    fin_h = span * rng.uniform(0.1, 0.18)
    fin_x = -length / 2 + 0.9 * chord
    fin = np.array(
        [
            [fin_x, 0.0, -girth / 2],
            [fin_x - 0.6 * chord, 0.0, -girth / 2 - fin_h],
            [fin_x - 1.0 * chord, 0.0, -girth / 2 - fin_h],
            [-length / 2, 0.0, -girth / 2],
        ]
    )
    polys.append((fin, paint * 0.9, 1.0))
    if rng.random() < 0.5:  # an airliner's engines under the wings
        engine = np.array([0.35 * chord, 0.8 * girth, 0.8 * girth])
        for side in (-1, 1):
            # Hung below the wing's leading edge, a third of the way out.
            at = np.array([root_x - 0.36 * sweep - 0.1 * chord, side * span * 0.18, girth * 0.4])
            polys += [(q, 0.3, 1.0) for q in _box_parts(at, engine)]
    return polys


def _helicopter(rotor: float, rng: np.random.Generator) -> list[tuple[np.ndarray, float, float]]:
    paint = float(rng.uniform(0.15, 0.9))
    cabin = rotor * np.array(
        [rng.uniform(0.28, 0.38), rng.uniform(0.1, 0.15), rng.uniform(0.13, 0.18)]
    )
    cabin_x = rotor * 0.06
    polys = [(q, paint, 1.0) for q in _box_parts(np.array([cabin_x, 0.0, 0.0]), cabin)]
    boom_len = rotor * rng.uniform(0.4, 0.5)
    boom_end = cabin_x - cabin[0] / 2 - boom_len
    boom = np.array([boom_len, 0.04 * rotor, 0.04 * rotor])
    boom_at = np.array([boom_end + boom_len / 2, 0.0, -cabin[2] * 0.2])
    polys += [(q, paint * 0.9, 1.0) for q in _box_parts(boom_at, boom)]
    fin_h = rotor * rng.uniform(0.1, 0.14)
    fin = np.array(
        [
            [boom_end + 0.08 * rotor, 0.0, boom_at[2]],
            [boom_end + 0.02 * rotor, 0.0, boom_at[2] - fin_h],
            [boom_end - 0.03 * rotor, 0.0, boom_at[2] - fin_h],
            [boom_end, 0.0, boom_at[2]],
        ]
    )
    polys.append((fin, paint * 0.9, 1.0))
    theta = np.linspace(0, 2 * np.pi, drones.ROTOR_RIM_POINTS, endpoint=False)
    # Spinning blades blur into discs: the main rotor above the cabin, the tail rotor on the
    # boom's side, both seen through.
    hub_z = -cabin[2] / 2 - 0.05 * rotor
    mast = np.array([0.03 * rotor, 0.03 * rotor, 0.05 * rotor])
    polys += [
        (q, 0.2, 1.0) for q in _box_parts(np.array([cabin_x, 0.0, hub_z / 2 - cabin[2] / 4]), mast)
    ]
    disc = np.column_stack(
        [cabin_x + rotor / 2 * np.cos(theta), rotor / 2 * np.sin(theta), np.full(len(theta), hub_z)]
    )
    polys.append((disc, 0.3, float(rng.uniform(0.25, 0.5))))
    tail_r = rotor * rng.uniform(0.07, 0.1)
    tail = np.column_stack(
        [
            boom_end + tail_r * np.cos(theta),
            np.full(len(theta), 0.03 * rotor),
            boom_at[2] - 0.5 * fin_h + tail_r * np.sin(theta),
        ]
    )
    polys.append((tail, 0.3, 0.35))
    if rng.random() < 0.7:  # landing skids
        for side in (-1, 1):
            skid = np.array([cabin[0] * 1.1, 0.015 * rotor, 0.015 * rotor])
            at = np.array([cabin_x, side * cabin[1] * 0.7, cabin[2] / 2 + 0.06 * rotor])
            polys += [(q, 0.2, 1.0) for q in _box_parts(at, skid)]
    return polys
