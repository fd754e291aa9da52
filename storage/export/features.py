"""The feature arrays: their layout (shapes, names, units, frames), how each stream's messages
are parsed, and one function per feature group that computes its arrays from a window."""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from protocol.features import EYE_FEATURES, FACIAL_FEATURES
from storage import occupancy as occ
from storage.export.options import ExportOptions
from storage.export.recording import WINDOW_KINDS
from storage.export.resample import (
    Brackets,
    Frames,
    StateStream,
    Stream,
    finite,
    lerp,
    lerp_angle,
    wrap,
)
from storage.export.timeline import Steps, Timeline

N_EYE = len(EYE_FEATURES)
N_FACE = len(FACIAL_FEATURES)


def group_layout(options: ExportOptions, *, resnet: bool) -> dict[str, dict[str, Any]]:
    """Every feature array: per-sample shape, dtype, names, units and frame (for the manifest)."""
    t, k, px = options.steps, options.max_people, options.occupancy_px
    pose = ["x", "y", "cos_theta", "sin_theta"]
    layout: dict[str, dict[str, Any]] = {
        "step_wall_ns": {
            "shape": [t],
            "dtype": "int64",
            "units": "ns, server clock",
            "frame": None,
            "names": None,
            "description": "wall time of each step; -1 where the step has no "
            "running time (before the session started)",
        },
        "facial": {
            "shape": [t, 73],
            "dtype": "float32",
            "names": list(FACIAL_FEATURES),
            "units": "as the SRanipal SDK gives them (mm for gaze origin and pupil "
            "diameter, unit vectors, 0..1 for openness, pupil position and "
            "blend shapes)",
            "frame": "headset (SDK)",
            "mask": "facial_mask",
        },
        "facial_mask": {
            "shape": [t, 73],
            "dtype": "bool",
            "names": None,
            "units": None,
            "frame": None,
            "description": "True where the value is data: eye "
            "features need eye_valid, lip features lip_valid",
        },
        "participant_pose": {
            "shape": [t, 4],
            "dtype": "float32",
            "names": [f"participant_pose_{n}" for n in pose],
            "units": "m, m, 1, 1",
            "frame": "robot (x forward, y left)",
            "mask": "participant_pose_mask",
        },
        "participant_pose_mask": {"shape": [t], "dtype": "bool"},
        "nearby_agents_pose": {
            "shape": [t, k, 4],
            "dtype": "float32",
            "names": [f"nearby_agents_pose_{n}" for n in pose],
            "units": "m, m, 1, 1",
            "frame": "robot (x forward, y left)",
            "mask": "nearby_agents_mask",
            "description": f"other pedestrians within {options.radius_m} m "
            f"of the robot (and the field of view, if set), "
            f"nearest first, padded to {k}",
        },
        "nearby_agents_mask": {"shape": [t, k], "dtype": "bool"},
        "nearby_agents_count": {
            "shape": [t],
            "dtype": "int16",
            "units": "people",
            "description": f"how many qualified before the padding or cut to {k}; -1 where unknown",
        },
        "goal": {
            "shape": [t, 2],
            "dtype": "float32",
            "names": ["goal_x", "goal_y"],
            "units": "m",
            "frame": "robot (x forward, y left)",
            "mask": "goal_mask",
        },
        "goal_mask": {"shape": [t], "dtype": "bool"},
        "gaze_direction": {
            "shape": [t, 3],
            "dtype": "float32",
            "names": ["gaze_direction_x", "gaze_direction_y", "gaze_direction_z"],
            "units": "unit vector",
            "frame": "robot (x forward, y left, z up)",
            "mask": "gaze_direction_mask",
        },
        "gaze_direction_mask": {"shape": [t], "dtype": "bool"},
        "occupancy": {
            "shape": [t, px, px],
            "dtype": "int8",
            "units": "occupancy 0 (free) .. 100 (occupied), -1 unknown or off the map",
            "frame": f"robot: {options.occupancy_size_m} m square centred on it, "
            f"row 0 the far front, column 0 the far left",
            "mask": "occupancy_mask",
        },
        "occupancy_mask": {"shape": [t], "dtype": "bool"},
        "robot_pose": {
            "shape": [t, 3],
            "dtype": "float32",
            "names": ["robot_x", "robot_y", "robot_yaw"],
            "units": "m, m, rad",
            "frame": "map",
            "mask": "robot_pose_mask",
            "description": "not a model feature: for renderings and checks",
        },
        "robot_pose_mask": {"shape": [t], "dtype": "bool"},
    }
    if resnet:
        layout["map_resnet18"] = {
            "shape": [t, occ.EMBEDDING_DIM],
            "dtype": "float32",
            "names": [f"map_resnet18_{i:03d}" for i in range(occ.EMBEDDING_DIM)],
            "units": None,
            "frame": None,
            "mask": "occupancy_mask",
            "description": "ResNet-18 global-average-pool output of the occupancy crop (grey "
            "image: free white, occupied black, unknown 0.5; 224 x 224 bilinear; "
            "ImageNet normalisation)",
        }
    for spec in layout.values():
        spec.setdefault("names", None)
        spec.setdefault("units", None)
        spec.setdefault("frame", None)
    return layout


FEATURE_GROUPS = {
    "facial": ["facial", "facial_mask"],
    "spatial": [
        "participant_pose",
        "participant_pose_mask",
        "nearby_agents_pose",
        "nearby_agents_mask",
        "nearby_agents_count",
    ],
    "goal": ["goal", "goal_mask"],
    "occupancy": ["occupancy", "occupancy_mask", "map_resnet18"],
    "gaze": ["gaze_direction", "gaze_direction_mask"],
    "reference": ["robot_pose", "robot_pose_mask", "step_wall_ns"],
}


def parse_pose(d) -> tuple:
    return finite((float(d["x"]), float(d["y"]), float(d["yaw"])))


def parse_gaze(d) -> tuple:
    return finite(
        (float(d["yaw"]), float(d.get("pitch", 0.0)), 1.0 if d.get("valid", True) else 0.0)
    )


def parse_face(d) -> tuple:
    values = d["values"]
    if len(values) != N_FACE:
        raise ValueError(f"{len(values)} facial values, not {N_FACE}")
    return finite(
        (
            *map(float, values),
            1.0 if d.get("eye_valid", True) else 0.0,
            1.0 if d.get("lip_valid", True) else 0.0,
        )
    )


def parse_agents(d):
    agents = d["agents"]
    ids = [str(a["id"]) for a in agents]
    poses = np.array(
        [(float(a["x"]), float(a["y"]), float(a["yaw"])) for a in agents], dtype=np.float64
    ).reshape(-1, 3)
    if not np.isfinite(poses).all():
        raise ValueError("a pedestrian pose is not finite")
    return ids, poses


def parse_goal(d) -> tuple:
    return finite((float(d["x"]), float(d["y"])))


# The continuous streams of a window, each with its message parser.
PARSERS = {
    "robot_pose": parse_pose,
    "participant_pose": parse_pose,
    "pedestrians": parse_agents,
    "gaze": parse_gaze,
    "face": parse_face,
}


AFFECTED = {
    "robot_pose": "every robot-frame feature (spatial, goal, occupancy, gaze)",
    "participant_pose": "participant_pose",
    "pedestrians": "nearby_agents_pose",
    "gaze": "gaze_direction",
    "face": "facial",
    "occupancy": "occupancy",
    "goal": "goal",
}


# ----------------------------------------------------------------------- the feature groups
# One function per group of docs/dataset.md. Each takes the window (its steps and the resampled
# streams) and returns its arrays; the robot-frame groups take the robot's pose from `reference`.


@dataclass
class Window:
    """A window's steps and what its streams give at them, whatever read the frames.

    `wall` is each step's wall time (-1 where it has none), `step_ok` whether the step has running
    time; `streams` are the continuous streams (kind -> `Stream`, resolved onto the steps in
    `brackets`), `state` the state streams (kind -> `StateStream`, or None when not recorded)."""

    steps: int
    wall: np.ndarray
    step_ok: np.ndarray
    streams: dict[str, Stream]
    brackets: dict[str, Brackets]
    state: dict[str, StateStream | None]


@dataclass
class RobotFrame:
    """The robot's pose at each step (map frame, NaN where unknown): every robot-frame feature
    needs it."""

    pose: np.ndarray  # (T, 3): x, y, yaw
    ok: np.ndarray

    def to_robot(self, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        cos_r, sin_r = np.cos(self.pose[:, 2]), np.sin(self.pose[:, 2])
        dx, dy = x - self.pose[:, 0], y - self.pose[:, 1]
        return cos_r * dx + sin_r * dy, -sin_r * dx + cos_r * dy


def reference(window: Window) -> tuple[dict[str, np.ndarray], RobotFrame]:
    """The robot's pose in the map frame and each step's wall time: not model features, the
    frame of every other group."""
    robot = np.full((window.steps, 3), np.nan)
    br = window.brackets["robot_pose"]
    if br.ok.any():
        v = window.streams["robot_pose"].values(3)
        robot[:, :2] = lerp(v[:, :2], br)
        robot[:, 2] = lerp_angle(v[:, 2], br)
    robot[~br.ok] = np.nan
    arrays: dict[str, np.ndarray] = {
        "step_wall_ns": window.wall.astype(np.int64),
        "robot_pose": robot.astype(np.float32),
        "robot_pose_mask": br.ok.copy(),
    }
    return arrays, RobotFrame(robot, br.ok.copy())


def spatial(window: Window, robot: RobotFrame, options: ExportOptions) -> dict[str, np.ndarray]:
    """The participant's and the other pedestrians' poses in the robot frame."""
    part = np.full((window.steps, 4), np.nan)
    br = window.brackets["participant_pose"]
    ok = br.ok & robot.ok
    if ok.any():
        v = window.streams["participant_pose"].values(3)
        xy = lerp(v[:, :2], br)
        yaw = lerp_angle(v[:, 2], br)
        rx, ry = robot.to_robot(xy[:, 0], xy[:, 1])
        rel = yaw - robot.pose[:, 2]
        part = np.stack([rx, ry, np.cos(rel), np.sin(rel)], axis=1)
        part[~ok] = np.nan
    return {
        "participant_pose": part.astype(np.float32),
        "participant_pose_mask": ok,
        **_agents(window.streams["pedestrians"], window.brackets["pedestrians"], robot, options),
    }


def _agents(
    stream: Stream, br: Brackets, robot: RobotFrame, options: ExportOptions
) -> dict[str, np.ndarray]:
    """Other pedestrians at each step in the robot frame: within the radius (and field of view),
    nearest first (ties by id), padded or cut to max_people."""
    T, K = len(br.ok), options.max_people
    poses = np.full((T, K, 4), np.nan)
    mask = np.zeros((T, K), bool)
    count = np.full(T, -1, np.int16)
    rows, names = [], []  # per agent of each step: (step, x, y, yaw) in the map frame
    for k in np.flatnonzero(br.ok & robot.ok).tolist():
        ids_a, pa = stream.decoded[int(br.a[k])]
        pos = pa
        w = float(br.w[k])
        if w > 0 and br.b[k] != br.a[k] and len(ids_a):
            ids_b, pb = stream.decoded[int(br.b[k])]
            where_b = {pid: i for i, pid in enumerate(ids_b)}
            j = np.array([where_b.get(pid, -1) for pid in ids_a])
            both = j >= 0
            if both.any():
                pos = pa.copy()
                other = pb[j[both]]
                pos[both, :2] = pa[both, :2] * (1 - w) + other[:, :2] * w
                pos[both, 2] = wrap(pa[both, 2] + w * wrap(other[:, 2] - pa[both, 2]))
        count[k] = 0
        if len(ids_a):
            rows.append(np.column_stack([np.full(len(ids_a), k), pos]))
            names.extend(ids_a)
    if not rows:
        return {
            "nearby_agents_pose": poses.astype(np.float32),
            "nearby_agents_mask": mask,
            "nearby_agents_count": count,
        }
    table = np.concatenate(rows)
    step = table[:, 0].astype(np.int64)
    rx, ry, ryaw = robot.pose[step, 0], robot.pose[step, 1], robot.pose[step, 2]
    c, s = np.cos(ryaw), np.sin(ryaw)
    dx, dy = table[:, 1] - rx, table[:, 2] - ry
    x, y = c * dx + s * dy, -s * dx + c * dy
    dist = np.hypot(x, y)
    keep = dist <= options.radius_m
    if options.fov_deg is not None:
        rear_deg = options.rear_fov_deg if options.rear_fov_deg is not None else options.fov_deg
        bearing = np.abs(np.arctan2(y, x))
        keep &= (bearing <= math.radians(options.fov_deg) / 2) | (
            bearing >= math.pi - math.radians(rear_deg) / 2
        )
    idx = np.flatnonzero(keep)
    id_rank = np.unique(np.array(names, dtype=object)[idx].astype(str), return_inverse=True)[1]
    order = idx[np.lexsort((id_rank, dist[idx], step[idx]))]
    steps_kept = step[order]
    per_step = np.bincount(steps_kept, minlength=T)
    count[per_step > 0] = per_step[per_step > 0]
    first = np.concatenate([[0], np.cumsum(per_step)[:-1]])
    slot = np.arange(len(order)) - first[steps_kept]
    take = slot < K
    o, st, sl = order[take], steps_kept[take], slot[take]
    rel = table[o, 3] - ryaw[o]
    poses[st, sl] = np.column_stack([x[o], y[o], np.cos(rel), np.sin(rel)])
    mask[st, sl] = True
    return {
        "nearby_agents_pose": poses.astype(np.float32),
        "nearby_agents_mask": mask,
        "nearby_agents_count": count,
    }


def gaze(window: Window, robot: RobotFrame) -> dict[str, np.ndarray]:
    """The gaze direction as a unit vector in the robot frame, from yaw and pitch in the map
    frame; `valid` is discrete (the latest sample's flag)."""
    direction = np.full((window.steps, 3), np.nan)
    br = window.brackets["gaze"]
    ok = br.ok & robot.ok
    if ok.any():
        v = window.streams["gaze"].values(3)
        yaw = lerp_angle(v[:, 0], br) - robot.pose[:, 2]
        pitch = lerp(v[:, 1], br)
        valid_src = np.where(br.prev >= 0, br.prev, br.a)
        ok &= v[valid_src, 2] > 0.5
        direction = np.stack(
            [np.cos(pitch) * np.cos(yaw), np.cos(pitch) * np.sin(yaw), np.sin(pitch)], axis=1
        )
        direction[~ok] = np.nan
    return {"gaze_direction": direction.astype(np.float32), "gaze_direction_mask": ok}


def facial(window: Window) -> dict[str, np.ndarray]:
    """The 73 facial values, linear; the eye features need eye_valid, the lip features
    lip_valid (discrete)."""
    face = np.full((window.steps, N_FACE), np.nan)
    mask = np.zeros((window.steps, N_FACE), bool)
    br = window.brackets["face"]
    if br.ok.any():
        v = window.streams["face"].values(N_FACE + 2)
        face = lerp(v[:, :N_FACE], br)
        flag_src = np.where(br.prev >= 0, br.prev, br.a)
        mask[:, :N_EYE] = (br.ok & (v[flag_src, N_FACE] > 0.5))[:, None]
        mask[:, N_EYE:] = (br.ok & (v[flag_src, N_FACE + 1] > 0.5))[:, None]
        face[~mask] = np.nan
    return {"facial": face.astype(np.float32), "facial_mask": mask}


def goal(window: Window, robot: RobotFrame) -> dict[str, np.ndarray]:
    """The destination in the robot frame: the latest goal message at or before the step."""
    xy = np.full((window.steps, 2), np.nan)
    ok = np.zeros(window.steps, bool)
    stream = window.state["goal"]
    if stream is not None:
        values, ok = stream.at(window.wall, window.step_ok & robot.ok, parse_goal, 2)
        gx, gy = robot.to_robot(values[:, 0], values[:, 1])
        xy = np.stack([gx, gy], axis=1)
        xy[~ok] = np.nan
    return {"goal": xy.astype(np.float32), "goal_mask": ok}


def occupancy(
    window: Window,
    robot: RobotFrame,
    options: ExportOptions,
    encoder: occ.ResNet18Encoder | None = None,
) -> dict[str, np.ndarray]:
    """The crop of the latest map around the robot, heading up; with an encoder, its ResNet-18
    embedding too."""
    px = options.occupancy_px
    crops = np.full((window.steps, px, px), occ.UNKNOWN, np.int8)
    ok = np.zeros(window.steps, bool)
    stream = window.state["occupancy"]
    if stream is not None:
        grids, ok = stream.grids_at(window.wall, window.step_ok & robot.ok)
        for g in sorted(set(i for i in grids.tolist() if i >= 0)):
            rows = np.flatnonzero(grids == g)
            crops[rows] = occ.crop(
                stream.grid(g), robot.pose[rows], size_m=options.occupancy_size_m, px=px
            )
    arrays = {"occupancy": crops, "occupancy_mask": ok}
    if encoder is not None:
        emb = np.full((window.steps, occ.EMBEDDING_DIM), np.nan, np.float32)
        if ok.any():
            emb[ok] = encoder.embed(crops[ok])
        arrays["map_resnet18"] = emb
    return arrays


def resampled_window(
    steps: Steps,
    frames: Mapping[str, Frames],
    state: dict[str, StateStream | None],
    timeline: Timeline,
    options: ExportOptions,
) -> Window:
    """The window of `steps` from each continuous stream's frames around it (publish times
    within [steps.lo_wall, steps.hi_wall]), whoever read them: the one resampling of both
    drivers, the recording's (storage.export.exporter) and the live buffer's (.live)."""
    streams = {
        k: Stream(k, frames[k], timeline, steps.first, steps.end, PARSERS[k]) for k in WINDOW_KINDS
    }
    br = {k: s.resolve(steps.active, steps.seg, options.tolerance_ns) for k, s in streams.items()}
    return Window(options.steps, steps.wall, steps.ok, streams, br, state)


def window_features(
    window: Window, options: ExportOptions, encoder: occ.ResNet18Encoder | None = None
) -> dict[str, np.ndarray]:
    """Every feature array of one window (the layout of `group_layout`)."""
    arrays, robot = reference(window)
    arrays.update(spatial(window, robot, options))
    arrays.update(gaze(window, robot))
    arrays.update(facial(window))
    arrays.update(goal(window, robot))
    arrays.update(occupancy(window, robot, options, encoder))
    return arrays
