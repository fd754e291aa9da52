"""The feature arrays: their layout (shapes, names, units, frames), the groups, and how each
stream's messages are parsed."""

from __future__ import annotations

import numpy as np

from protocol.features import EYE_FEATURES, FACIAL_FEATURES
from storage import occupancy as occ
from storage.export.options import ExportOptions
from storage.export.resample import finite

N_EYE = len(EYE_FEATURES)
N_FACE = len(FACIAL_FEATURES)

def group_layout(options: ExportOptions, *, resnet: bool) -> dict[str, dict]:
    """Every feature array: per-sample shape, dtype, names, units and frame (for the manifest)."""
    t, k, px = options.steps, options.max_people, options.occupancy_px
    pose = ["x", "y", "cos_theta", "sin_theta"]
    layout = {
        "step_wall_ns": {"shape": [t], "dtype": "int64", "units": "ns, server clock",
                         "frame": None, "names": None,
                         "description": "wall time of each step; -1 where the step has no "
                                        "running time (before the session started)"},
        "facial": {"shape": [t, 73], "dtype": "float32", "names": list(FACIAL_FEATURES),
                   "units": "as the SRanipal SDK gives them (mm for gaze origin and pupil "
                            "diameter, unit vectors, 0..1 for openness, pupil position and "
                            "blend shapes)", "frame": "headset (SDK)",
                   "mask": "facial_mask"},
        "facial_mask": {"shape": [t, 73], "dtype": "bool", "names": None, "units": None,
                        "frame": None, "description": "True where the value is data: eye "
                        "features need eye_valid, lip features lip_valid"},
        "participant_pose": {"shape": [t, 4], "dtype": "float32",
                             "names": [f"participant_pose_{n}" for n in pose],
                             "units": "m, m, 1, 1", "frame": "robot (x forward, y left)",
                             "mask": "participant_pose_mask"},
        "participant_pose_mask": {"shape": [t], "dtype": "bool"},
        "nearby_agents_pose": {"shape": [t, k, 4], "dtype": "float32",
                               "names": [f"nearby_agents_pose_{n}" for n in pose],
                               "units": "m, m, 1, 1", "frame": "robot (x forward, y left)",
                               "mask": "nearby_agents_mask",
                               "description": f"other pedestrians within {options.radius_m} m "
                                              f"of the robot (and the field of view, if set), "
                                              f"nearest first, padded to {k}"},
        "nearby_agents_mask": {"shape": [t, k], "dtype": "bool"},
        "nearby_agents_count": {"shape": [t], "dtype": "int16", "units": "people",
                                "description": "how many qualified before the padding or cut "
                                               f"to {k}; -1 where unknown"},
        "goal": {"shape": [t, 2], "dtype": "float32", "names": ["goal_x", "goal_y"],
                 "units": "m", "frame": "robot (x forward, y left)", "mask": "goal_mask"},
        "goal_mask": {"shape": [t], "dtype": "bool"},
        "gaze_direction": {"shape": [t, 3], "dtype": "float32",
                           "names": ["gaze_direction_x", "gaze_direction_y", "gaze_direction_z"],
                           "units": "unit vector", "frame": "robot (x forward, y left, z up)",
                           "mask": "gaze_direction_mask"},
        "gaze_direction_mask": {"shape": [t], "dtype": "bool"},
        "occupancy": {"shape": [t, px, px], "dtype": "int8",
                      "units": "occupancy 0 (free) .. 100 (occupied), -1 unknown or off the map",
                      "frame": f"robot: {options.occupancy_size_m} m square centred on it, "
                               f"row 0 the far front, column 0 the far left",
                      "mask": "occupancy_mask"},
        "occupancy_mask": {"shape": [t], "dtype": "bool"},
        "robot_pose": {"shape": [t, 3], "dtype": "float32",
                       "names": ["robot_x", "robot_y", "robot_yaw"], "units": "m, m, rad",
                       "frame": "map", "mask": "robot_pose_mask",
                       "description": "not a model feature: for renderings and checks"},
        "robot_pose_mask": {"shape": [t], "dtype": "bool"},
    }
    if resnet:
        layout["map_resnet18"] = {
            "shape": [t, occ.EMBEDDING_DIM], "dtype": "float32",
            "names": [f"map_resnet18_{i:03d}" for i in range(occ.EMBEDDING_DIM)],
            "units": None, "frame": None, "mask": "occupancy_mask",
            "description": "ResNet-18 global-average-pool output of the occupancy crop (grey "
                           "image: free white, occupied black, unknown 0.5; 224 x 224 bilinear; "
                           "ImageNet normalisation)"}
    for spec in layout.values():
        spec.setdefault("names", None)
        spec.setdefault("units", None)
        spec.setdefault("frame", None)
    return layout


FEATURE_GROUPS = {
    "facial": ["facial", "facial_mask"],
    "spatial": ["participant_pose", "participant_pose_mask", "nearby_agents_pose",
                "nearby_agents_mask", "nearby_agents_count"],
    "goal": ["goal", "goal_mask"],
    "occupancy": ["occupancy", "occupancy_mask", "map_resnet18"],
    "gaze": ["gaze_direction", "gaze_direction_mask"],
    "reference": ["robot_pose", "robot_pose_mask", "step_wall_ns"],
}

def parse_pose(d) -> tuple:
    return finite((float(d["x"]), float(d["y"]), float(d["yaw"])))


def parse_gaze(d) -> tuple:
    return finite((float(d["yaw"]), float(d.get("pitch", 0.0)),
                    1.0 if d.get("valid", True) else 0.0))


def parse_face(d) -> tuple:
    values = d["values"]
    if len(values) != N_FACE:
        raise ValueError(f"{len(values)} facial values, not {N_FACE}")
    return finite((*map(float, values), 1.0 if d.get("eye_valid", True) else 0.0,
                    1.0 if d.get("lip_valid", True) else 0.0))


def parse_agents(d):
    agents = d["agents"]
    ids = [str(a["id"]) for a in agents]
    poses = np.array([(float(a["x"]), float(a["y"]), float(a["yaw"])) for a in agents],
                     dtype=np.float64).reshape(-1, 3)
    if not np.isfinite(poses).all():
        raise ValueError("a pedestrian pose is not finite")
    return ids, poses


def parse_goal(d) -> tuple:
    return finite((float(d["x"]), float(d["y"])))

AFFECTED = {
    "robot_pose": "every robot-frame feature (spatial, goal, occupancy, gaze)",
    "participant_pose": "participant_pose",
    "pedestrians": "nearby_agents_pose",
    "gaze": "gaze_direction",
    "face": "facial",
    "occupancy": "occupancy",
    "goal": "goal",
}
