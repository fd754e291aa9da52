"""Synthetic data in the dataset format, for the tests and the benchmarks: an export written
straight to disk (docs/dataset.md) with a signal planted where a test wants one, and a live model
trained on it, for whoever needs a model but not its quality (as scikit-learn's
`make_classification` serves its own tests and examples). Seconds, where a simulated study of the
same size takes minutes."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

from protocol.study import RATING_MAX, RATING_MIN

QUESTIONS = ("competence", "surprise", "intention")
LOW = {"competence": [1, 2], "surprise": [4, 5], "intention": [1, 2]}


def write_synthetic_export(
    out: Path,
    *,
    participants: int = 8,
    per_participant: int = 24,
    real_participants: int = 0,
    steps: int = 40,
    people: int = 3,
    px: int = 9,
    signal: float = 1.0,
    shuffle_labels: bool = False,
    resnet: bool = False,
    seed: int = 0,
) -> Path:
    """Every sample has a hidden rating r (1-5) for each question; the features carry it with
    strength `signal`: the participant's distance behind the robot, the goal, the gaze, a facial
    blend shape and the nearest pedestrian's position all move with r (0: no signal). With
    `shuffle_labels` the ratings are permuted across samples after the features are made, so
    the features say nothing about them."""
    rng = np.random.default_rng(seed)
    modes = ["vr"] * participants + ["real"] * real_participants
    n = len(modes) * per_participant
    t, k = steps, people
    r = rng.integers(RATING_MIN, RATING_MAX + 1, size=n)  # the latent rating, for all three
    z = (r - (RATING_MIN + RATING_MAX) / 2) / ((RATING_MAX - RATING_MIN) / 2)  # -1 .. 1
    noise = lambda *shape: rng.normal(0, 1, size=(n,) + shape).astype(np.float32)
    s = signal
    facial = (0.3 * noise(t, 73)).astype(np.float32)
    facial[:, :, 48] += (s * z)[:, None]  # mouth_smile_right
    facial_mask = np.ones((n, t, 73), bool)
    participant = np.zeros((n, t, 4), np.float32)
    participant[..., 0] = -1.5 + (s * z)[:, None] + 0.3 * noise(t)
    participant[..., 1] = 0.3 * noise(t)
    participant[..., 2], participant[..., 3] = 1.0, 0.0
    participant_mask = rng.random((n, t)) > 0.05
    participant[~participant_mask] = np.nan
    agents = np.full((n, t, k, 4), np.nan, np.float32)
    agents_mask = np.zeros((n, t, k), bool)
    present = rng.integers(0, k + 1, size=n)
    for i in range(n):
        m = present[i]
        if m:
            xy = rng.normal(0, 2.5, size=(m, 2)).astype(np.float32)
            xy[0] = (2.0 * s * z[i], 1.0)  # the nearest one's place moves with the rating
            d = np.hypot(xy[:, 0], xy[:, 1])
            xy = xy[np.argsort(d)]
            agents[i, :, :m, 0] = xy[:, 0] + 0.1 * rng.normal(size=(t, m))
            agents[i, :, :m, 1] = xy[:, 1] + 0.1 * rng.normal(size=(t, m))
            agents[i, :, :m, 2], agents[i, :, :m, 3] = 1.0, 0.0
            agents_mask[i, :, :m] = True
    goal = np.stack([3.0 + 2.0 * (s * z)[:, None] + 0.3 * noise(t), 0.3 * noise(t)], -1)
    goal = goal.astype(np.float32)
    gaze = np.zeros((n, t, 3), np.float32)
    gaze[..., 0], gaze[..., 1] = 1.0, (0.5 * s * z)[:, None] + 0.2 * noise(t)
    occupancy = rng.integers(0, 2, size=(n, t, px, px)).astype(np.int8) * 100
    arrays = {
        "facial": facial,
        "facial_mask": facial_mask,
        "participant_pose": participant,
        "participant_pose_mask": participant_mask,
        "nearby_agents_pose": agents,
        "nearby_agents_mask": agents_mask,
        "nearby_agents_count": agents_mask.sum(-1).astype(np.int16),
        "goal": goal,
        "goal_mask": np.ones((n, t), bool),
        "gaze_direction": gaze,
        "gaze_direction_mask": np.ones((n, t), bool),
        "occupancy": occupancy,
        "occupancy_mask": np.ones((n, t), bool),
        "robot_pose": np.zeros((n, t, 3), np.float32),
        "robot_pose_mask": np.ones((n, t), bool),
        "step_wall_ns": np.zeros((n, t), np.int64),
    }
    if resnet:
        arrays["map_resnet18"] = noise(t, 512)
    reverse = RATING_MIN + RATING_MAX - r  # surprise is reverse-keyed
    ratings = np.stack([r, reverse, r], axis=1).astype(np.int8)
    if shuffle_labels:
        ratings = ratings[rng.permutation(n)]
    low = np.stack([np.isin(ratings[:, j], LOW[q]) for j, q in enumerate(QUESTIONS)], 1)
    person = np.repeat(np.arange(len(modes)), per_participant)
    sessions = np.array([f"se_{p:04d}" for p in person])
    meta = {
        "sample_id": np.array([f"se_{p:04d}/pr_{i:05d}" for i, p in enumerate(person)]),
        "session_id": sessions,
        "participant_id": np.array([f"pa_{p:04d}" for p in person]),
        "participant_code": np.array([f"P{p:02d}" for p in person]),
        "mode": np.array([modes[p] for p in person]),
        "phase": np.array(["before", "after"] * (n // 2) + ["before"] * (n % 2)),
    }
    out = Path(out)
    for folder in ("features", "labels", "meta"):
        (out / folder).mkdir(parents=True, exist_ok=True)
    manifest: dict[str, Any] = {
        "format": "sean-together-dataset",
        "format_version": "1",
        "samples": n,
        "time": {"steps": t},
        "options": {
            "max_people": k,
            "fov_deg": None,
            "resnet_weights": "synthetic.pth" if resnet else None,
            "resnet_weights_sha256": None,  # no weights file behind the synthetic embedding
        },
        "features": {},
        "meta": {},
        "labels": {
            "question_ids": list(QUESTIONS),
            "ratings": {"file": "labels/ratings.npy"},
            "low": {"file": "labels/low.npy"},
        },
        "studies": [
            {
                "id": "st_1",
                "questions": [{"id": q, "low_ratings": LOW[q]} for q in QUESTIONS],
                "sessions": sorted(set(sessions.tolist())),
            }
        ],
        "synthetic": {"signal": signal, "shuffle_labels": shuffle_labels, "seed": seed},
    }
    for name, array in arrays.items():
        np.save(out / "features" / f"{name}.npy", array)
        manifest["features"][name] = {
            "file": f"features/{name}.npy",
            "shape": ["N", *array.shape[1:]],
        }
    np.save(out / "labels" / "ratings.npy", ratings)
    np.save(out / "labels" / "low.npy", low.astype(np.int8))
    for name, array in meta.items():
        np.save(out / "meta" / f"{name}.npy", array)
        manifest["meta"][name] = {"file": f"meta/{name}.npy"}
    (out / "manifest.json").write_text(json.dumps(manifest, indent=1))
    return out


def synthetic_live_model(folder: Path, *, feature_set: str = "nav+facial", trees: int = 10) -> Path:
    """The live model's forests (storage/model.py) trained on a small synthetic export shaped as a
    live session's windows are (the export's default options), for the default study's
    questions. Writes the export and the model file under `folder`; returns the model's path."""
    from storage.dataset import load_dataset
    from storage.export.options import ExportOptions
    from storage.model import train

    options = ExportOptions()
    export = write_synthetic_export(
        folder / "export",
        participants=3,
        per_participant=6,
        steps=options.steps,
        people=options.max_people,
        px=options.occupancy_px,
    )
    model = train(load_dataset(export), feature_set=feature_set, trees=trees)
    return model.save(folder / "model.skops")
