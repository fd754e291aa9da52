"""Model inputs from an export: the paper's three feature sets, per step, with their masks.

Every model sees the same numbers. Per sample and step a feature set is a row of values (masked
values 0) followed by the validity masks as 0/1 columns; the random forest gets the 40 rows
concatenated, the MLP and the Transformer the (40, D) sequence, and the GNN the people as graph
nodes plus everything else as global features.
"""

from __future__ import annotations

import hashlib
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from storage.dataset import Dataset
from storage.errors import StorageError

FEATURE_SETS: dict[str, tuple[str, ...]] = {
    "facial": ("facial",),
    # The paper's Nav. features are what its navigation rendering showed: spatial behaviour, the
    # goal, occupancy and the participant's gaze direction (Sec. 5.1).
    "nav": ("spatial", "goal", "occupancy", "gaze"),
    "nav+facial": ("spatial", "goal", "occupancy", "gaze", "facial"),
}
TABLE_NAMES = {"facial": "Facial", "nav": "Nav.", "nav+facial": "Nav.+Facial"}
POOLED_CELLS = 9  # the fallback occupancy encoding: a 9 x 9 mean-pooled crop per step
# torchvision's ImageNet ResNet-18 file name; where torchvision itself keeps it is searched too.
RESNET_FILE = "resnet18-f37072fd.pth"
RESNET_ENV = "SEAN_TOGETHER_RESNET18_WEIGHTS"
FOV_DEG = 120.0  # the real-world comparison: 120 degrees forward and 120 backward ...
FOV_MAX_PEOPLE = 5  # ... and the 5 nearest people in them


class EvaluationError(StorageError):
    """The evaluation cannot run on this dataset or with these options."""


def manifest_sha256(ds: Dataset) -> str:
    return hashlib.sha256((Path(ds.path) / "manifest.json").read_bytes()).hexdigest()


# ------------------------------------------------------------------------------------ occupancy


def default_resnet_paths() -> list[Path]:
    """Where a lab puts torchvision's ImageNet ResNet-18 weights (docs/dataset.md, evaluation)."""
    paths = []
    if os.environ.get(RESNET_ENV):
        paths.append(Path(os.environ[RESNET_ENV]))
    cache = Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache")
    paths.append(cache / "sean-together" / RESNET_FILE)
    torch_home = Path(os.environ.get("TORCH_HOME") or cache / "torch")
    paths.append(torch_home / "hub" / "checkpoints" / RESNET_FILE)  # torchvision's own cache
    return paths


@dataclass(frozen=True)
class OccupancyEncoding:
    """How the occupancy crop enters the models: `kind` is resnet18-export (the export's
    map_resnet18), resnet18 (computed here from the crops) or pooled-9x9 (the fallback)."""

    kind: str
    weights: str | None = None  # a file name, for resnet18 kinds
    weights_sha256: str | None = None  # the file we read, or the export's (from its manifest)

    @property
    def description(self) -> str:
        if self.kind == "resnet18-export":
            return (
                f"ResNet-18 512-d, the export's map_resnet18 (weights "
                f"{self.weights or 'not named in the manifest'})"
            )
        if self.kind == "resnet18":
            return (
                f"ResNet-18 512-d computed from the crops with {self.weights} "
                f"(sha256 {self.weights_sha256[:12]})"
            )
        return (
            f"fallback: the crop mean-pooled to {POOLED_CELLS} x {POOLED_CELLS} cells (no "
            f"ResNet-18 weights found; docs/dataset.md says where to put them)"
        )

    def as_dict(self) -> dict:
        return {
            "kind": self.kind,
            "weights": self.weights,
            "weights_sha256": self.weights_sha256,
            "description": self.description,
        }


def choose_occupancy(
    ds: Dataset, weights: Path | None = None, *, pooled: bool = False
) -> tuple[OccupancyEncoding, Path | None]:
    """The paper's ResNet-18 encoding whenever it is available: the export's embedding, else
    embeddings computed from the crops with a weights file (given, or at a documented path);
    the pooled crop only when there are no weights or `pooled` asks for it."""
    if pooled:
        return OccupancyEncoding("pooled-9x9"), None
    if "map_resnet18" in ds.features and weights is None:
        options = ds.manifest.get("options") or {}
        return (
            OccupancyEncoding(
                "resnet18-export",
                options.get("resnet_weights"),
                options.get("resnet_weights_sha256"),
            ),
            None,
        )
    if weights is not None:
        if not Path(weights).is_file():
            raise EvaluationError(f"{weights}: no such ResNet-18 weights file")
        found = Path(weights)
    else:
        found = next((p for p in default_resnet_paths() if p.is_file()), None)
        if found is None:
            return OccupancyEncoding("pooled-9x9"), None
    digest = hashlib.sha256(found.read_bytes()).hexdigest()
    return OccupancyEncoding("resnet18", found.name, digest), found


def pooled_occupancy(crops: np.ndarray, cells: int = POOLED_CELLS) -> np.ndarray:
    """(N, T, P, P) int8 crops -> (N, T, cells*cells) mean occupancy in 0..1 (unknown 0.5).

    Raw pixels (5184 per step) are far too many columns for a few thousand samples; the paper
    used a ResNet-18 embedding instead."""
    n, t, p, _ = crops.shape
    block = max(1, p // cells)
    size = block * cells if p >= cells else p
    out = np.empty((n, t, (size // block) ** 2), np.float32)
    for i in range(n):  # one sample at a time: the crops may be memory-mapped
        c = np.asarray(crops[i, :, :size, :size], dtype=np.float32)
        c = np.where(c < 0, 50.0, c) / 100.0
        c = c.reshape(t, size // block, block, size // block, block).mean(axis=(2, 4))
        out[i] = c.reshape(t, -1)
    return out


def resnet_occupancy(ds: Dataset, weights: Path) -> np.ndarray:
    """(N, T, 512) ResNet-18 embeddings of the export's crops; NaN where the crop is masked."""
    from storage.occupancy import EMBEDDING_DIM, ResNet18Encoder, ResNetUnavailable

    try:
        encoder = ResNet18Encoder(weights)
    except (ValueError, ResNetUnavailable) as exc:
        raise EvaluationError(str(exc)) from None
    crops, mask = ds.features["occupancy"], np.asarray(ds.features["occupancy_mask"])
    out = np.full(mask.shape + (EMBEDDING_DIM,), np.nan, np.float32)
    for i in range(len(mask)):
        if mask[i].any():
            out[i, mask[i]] = encoder.embed(np.asarray(crops[i])[mask[i]])
    return out


# ---------------------------------------------------------------------------- field of view


def restrict_field_of_view(
    pose: np.ndarray,
    mask: np.ndarray,
    *,
    fov_deg: float = FOV_DEG,
    max_people: int = FOV_MAX_PEOPLE,
) -> tuple[np.ndarray, np.ndarray]:
    """The real-world robot's view of the pedestrians (paper, Sec. 6): keep those within
    `fov_deg` forward or `fov_deg` backward, then the `max_people` nearest of them.

    The export stores pedestrians nearest first in the robot frame (x forward, y left), so the
    kept ones stay nearest first; they move up into the first `max_people` slots."""
    pose, mask = np.asarray(pose), np.asarray(mask, bool)
    bearing = np.abs(np.arctan2(pose[..., 1], pose[..., 0]))
    half = np.radians(fov_deg) / 2
    keep = mask & ((bearing <= half) | (bearing >= np.pi - half))
    order = np.argsort(~keep, axis=-1, kind="stable")  # kept slots first, in their order
    slots = order[..., :max_people]
    out_pose = np.take_along_axis(pose, slots[..., None], axis=-2).astype(np.float32)
    out_mask = np.take_along_axis(keep, slots, axis=-1)
    if out_mask.shape[-1] < max_people:  # fewer slots in the export than asked for
        pad = max_people - out_mask.shape[-1]
        out_pose = np.concatenate(
            [out_pose, np.full(out_pose.shape[:-2] + (pad, 4), np.nan, np.float32)], axis=-2
        )
        out_mask = np.concatenate([out_mask, np.zeros(out_mask.shape[:-1] + (pad,), bool)], -1)
    out_pose[~out_mask] = np.nan
    return out_pose, out_mask


# ------------------------------------------------------------------------------------- inputs


def _values(array: np.ndarray) -> np.ndarray:
    return np.asarray(array, dtype=np.float32)  # masked values stay NaN until a model's input


def _mask(array: np.ndarray) -> np.ndarray:
    return np.asarray(array, dtype=np.float32)


@dataclass
class Inputs:
    """One feature set for every sample of a dataset.

    `steps` (N, T, D): per step the feature set's values (NaN where masked) then its masks (0/1);
    `columns`: what each of the D columns is; `nodes` (N, T, 1 + K, 4) with `node_mask`: the
    participant then the pedestrians, for the GNN, whose global features are `steps` without the
    node columns (`global_columns`)."""

    feature_set: str
    steps: np.ndarray
    columns: list[str]
    mask_columns: np.ndarray  # (D,) bool: the column is a mask
    nodes: np.ndarray
    node_mask: np.ndarray
    global_columns: np.ndarray  # (D,) bool
    occupancy: OccupancyEncoding | None

    def flat(self, rows: np.ndarray | slice = slice(None)) -> np.ndarray:
        """The forest's input: the steps concatenated, masked values 0 (the masks beside them)."""
        x = np.nan_to_num(self.steps[rows], nan=0.0)
        return x.reshape(len(x), -1)

    def neural(self, rows: np.ndarray, model: str) -> dict:
        """A neural model's input for these samples (see storage.evaluation.neural)."""
        x = self.steps[rows]
        if model == "gnn":
            x = x[..., self.global_columns]
        out = {"x": np.nan_to_num(x, nan=0.0), "valid": np.isfinite(x)}
        if model == "gnn":
            out["nodes"] = np.nan_to_num(self.nodes[rows], nan=0.0)
            out["node_mask"] = self.node_mask[rows]
        return out


def build_inputs(
    ds: Dataset,
    feature_set: str,
    *,
    occupancy: OccupancyEncoding | None = None,
    occupancy_values: np.ndarray | None = None,
    field_of_view: bool = False,
) -> Inputs:
    """The inputs of one feature set. `occupancy_values` (N, T, E) is the chosen occupancy
    encoding (computed once by the caller); `field_of_view` applies the real-world restriction
    to the pedestrians."""
    if feature_set not in FEATURE_SETS:
        raise EvaluationError(
            f"unknown feature set {feature_set!r}; choose from {', '.join(FEATURE_SETS)}"
        )
    f = ds.features
    groups = FEATURE_SETS[feature_set]
    parts: list[tuple[str, np.ndarray, bool, bool]] = []  # name, (N, T, d), is mask, is node

    def add(name: str, values: np.ndarray, *, mask: bool = False, node: bool = False) -> None:
        values = np.asarray(values, dtype=np.float32)
        if values.ndim == 2:
            values = values[..., None]
        parts.append((name, values.reshape(values.shape[0], values.shape[1], -1), mask, node))

    participant = _values(f["participant_pose"])
    participant_ok = np.asarray(f["participant_pose_mask"], bool)
    agents, agents_ok = f["nearby_agents_pose"], np.asarray(f["nearby_agents_mask"], bool)
    if field_of_view:
        agents, agents_ok = restrict_field_of_view(agents, agents_ok)
    agents = _values(agents)
    if "spatial" in groups:
        add("participant_pose", participant, node=True)
        add("participant_pose_mask", _mask(participant_ok), mask=True, node=True)
        add("nearby_agents_pose", agents, node=True)
        add("nearby_agents_mask", _mask(agents_ok), mask=True, node=True)
    if "goal" in groups:
        add("goal", _values(f["goal"]))
        add("goal_mask", _mask(f["goal_mask"]), mask=True)
    if "occupancy" in groups:
        if occupancy_values is None:
            if occupancy is not None and occupancy.kind == "resnet18":
                raise EvaluationError("resnet18 occupancy needs its computed values")
            if occupancy is None or occupancy.kind == "pooled-9x9":
                occupancy = OccupancyEncoding("pooled-9x9")
                occupancy_values = pooled_occupancy(f["occupancy"])
            else:
                occupancy_values = f["map_resnet18"]
        add("occupancy", _values(occupancy_values))
        add("occupancy_mask", _mask(f["occupancy_mask"]), mask=True)
    if "gaze" in groups:
        add("gaze_direction", _values(f["gaze_direction"]))
        add("gaze_direction_mask", _mask(f["gaze_direction_mask"]), mask=True)
    if "facial" in groups:
        mask = np.asarray(f["facial_mask"], bool)
        add("facial", _values(f["facial"]))
        # The eye and lip validity per step (the first feature is an eye one, the last a lip one).
        add("facial_mask", _mask(np.stack([mask[..., 0], mask[..., -1]], axis=-1)), mask=True)
    steps = np.concatenate([p[1] for p in parts], axis=-1)
    columns, is_mask, is_node = [], [], []
    for name, values, mask, node in parts:
        d = values.shape[-1]
        columns += [name] if d == 1 else [f"{name}[{i}]" for i in range(d)]
        is_mask += [mask] * d
        is_node += [node] * d
    # GNN nodes: the participant, then as many pedestrian slots as the data ever fills (the
    # export pads to --max-people; slots nobody is ever in would only cost time).
    used = max(1, int(agents_ok.sum(-1).max(initial=0)))
    nodes = np.concatenate(
        [np.nan_to_num(participant[:, :, None, :]), np.nan_to_num(agents[:, :, :used])], axis=2
    )
    node_mask = np.concatenate([participant_ok[:, :, None], agents_ok[:, :, :used]], axis=2)
    return Inputs(
        feature_set,
        steps,
        columns,
        np.array(is_mask),
        nodes,
        node_mask,
        ~np.array(is_node),
        occupancy if "occupancy" in groups else None,
    )
