"""Load an exported SEAN TOGETHER dataset with numpy alone: `load_dataset(path)`."""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np

from storage.errors import StorageError

SUPPORTED_VERSIONS = ("1",)


class DatasetError(StorageError):
    """The folder is not a readable export (no manifest, an unknown version, a missing file)."""


@dataclass
class Dataset:
    """Arrays by name, as the manifest lists them; every array's first axis is the sample."""

    path: Path
    manifest: dict
    features: dict[str, np.ndarray]
    labels: dict[str, np.ndarray]  # "ratings" (N, Q) int8 1-5, "low" (N, Q) int8 1/0/-1
    meta: dict[str, np.ndarray]

    def __len__(self) -> int:
        return int(self.manifest["samples"])

    @property
    def question_ids(self) -> list[str]:
        return list(self.manifest["labels"]["question_ids"])

    def ratings(self, question: str) -> np.ndarray:
        return self.labels["ratings"][:, self.question_ids.index(question)]

    def low(self, question: str) -> np.ndarray:
        return self.labels["low"][:, self.question_ids.index(question)]

    def group(self, name: str) -> dict[str, np.ndarray]:
        """The arrays of one feature group: facial, spatial, goal, occupancy, gaze, reference."""
        names = self.manifest["feature_groups"][name]
        return {n: self.features[n] for n in names}

    def feature_names(self, array: str) -> list[str] | None:
        return self.manifest["features"][array].get("names")


def load_dataset(path: str | Path, *, mmap: bool = False) -> Dataset:
    """Read OUT/manifest.json and every .npy it names. `mmap=True` maps the arrays instead of
    reading them (the occupancy crops can be large)."""
    root = Path(path)
    manifest_path = root / "manifest.json"
    try:
        manifest = json.loads(manifest_path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise DatasetError(f"{root}: no manifest.json (not an export)") from None
    except ValueError as exc:
        raise DatasetError(f"{manifest_path}: not JSON ({exc})") from None
    if manifest.get("format") != "sean-together-dataset":
        raise DatasetError(f"{manifest_path}: not a sean-together dataset manifest")
    if manifest.get("format_version") not in SUPPORTED_VERSIONS:
        raise DatasetError(
            f"{manifest_path}: format version {manifest.get('format_version')!r} "
            f"is not one of {', '.join(SUPPORTED_VERSIONS)}"
        )
    n = int(manifest["samples"])
    mode: Literal["r"] | None = "r" if mmap else None

    def read(entry: dict, name: str) -> np.ndarray:
        file = root / entry["file"]
        try:
            array = np.load(file, mmap_mode=mode, allow_pickle=False)
        except FileNotFoundError:
            raise DatasetError(f"{root}: {entry['file']} is missing") from None
        shape = entry.get("shape")
        if shape is not None:
            expected = tuple(n if s == "N" else s for s in shape)
            if array.shape != expected:
                raise DatasetError(
                    f"{entry['file']}: shape {array.shape}, the manifest says {expected}"
                )
        if array.shape[:1] != (n,):
            raise DatasetError(f"{entry['file']}: {array.shape[0]} rows, expected {n}")
        return array

    features = {name: read(entry, name) for name, entry in manifest["features"].items()}
    labels = {name: read(manifest["labels"][name], name) for name in ("ratings", "low")}
    meta = {name: read(entry, name) for name, entry in manifest["meta"].items()}
    return Dataset(root, manifest, features, labels, meta)
