"""Writing samples to disk: raw per-array files, then .npy files and the manifest, moved into place
at the end."""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from storage.export.options import ExportError

if TYPE_CHECKING:
    from storage.export.exporter import Sample


META_FIELDS = {  # name -> numpy dtype kind ("U": fixed-width text sized to the longest value)
    "sample_id": "U",
    "session_id": "U",
    "prompt_id": "U",
    "participant_id": "U",
    "participant_code": "U",
    "study_id": "U",
    "mode": "U",
    "task_index": "int16",
    "phase": "U",
    "behaviour_before": "U",
    "behaviour_after": "U",
    "outcome": "U",
    "session_time_s": "float64",
    "active_time_s": "float64",
    "task_time_s": "float64",
    "prompt_due_ns": "int64",
}


class DatasetWriter:
    """Appends samples to raw per-array files, then writes .npy files and the manifest.

    Bounded memory: a sample's arrays go to disk as they come; only the small metadata and label
    columns are kept until the end. Everything is written under OUT/.partial and moved into place
    at the end, so an interrupted export leaves no half-written dataset behind."""

    def __init__(
        self, out: Path, layout: dict[str, dict], question_ids: list[str], *, force: bool = False
    ):
        self.out = Path(out)
        if self.out.exists() and any(self.out.iterdir()) and not force:
            what = (
                "already holds an export"
                if (self.out / "manifest.json").exists()
                else "is not empty"
            )
            raise ExportError(f"{self.out} {what}; pass --force to replace it")
        self.layout = layout
        self.question_ids = question_ids
        self.tmp = self.out / ".partial"
        if self.tmp.exists():
            shutil.rmtree(self.tmp)
        (self.tmp / "features").mkdir(parents=True)
        self._raw = {name: open(self.tmp / "features" / f"{name}.raw", "wb") for name in layout}
        self.meta: dict[str, list] = {name: [] for name in META_FIELDS}
        self.ratings: list[list[int]] = []
        self.low: list[list[int]] = []
        self.count = 0

    def append(self, sample: Sample) -> None:
        for name, spec in self.layout.items():
            array = sample.arrays[name]
            expected = tuple(spec["shape"])
            if array.shape != expected or array.dtype != np.dtype(spec["dtype"]):
                raise AssertionError(
                    f"{name}: {array.shape} {array.dtype}, expected {expected} {spec['dtype']}"
                )
            self._raw[name].write(np.ascontiguousarray(array).tobytes())
        for name in META_FIELDS:
            self.meta[name].append(sample.meta[name])
        self.ratings.append([sample.ratings.get(q, 0) for q in self.question_ids])
        self.low.append(
            [(1 if sample.low[q] else 0) if q in sample.low else -1 for q in self.question_ids]
        )
        self.count += 1

    def finish(self, manifest: dict) -> None:
        n = self.count
        for name, spec in self.layout.items():
            self._raw[name].close()
            raw = self.tmp / "features" / f"{name}.raw"
            _raw_to_npy(
                raw,
                self.tmp / "features" / f"{name}.npy",
                (n, *spec["shape"]),
                np.dtype(spec["dtype"]),
            )
        (self.tmp / "labels").mkdir()
        q = len(self.question_ids)
        np.save(
            self.tmp / "labels" / "ratings.npy", np.array(self.ratings, dtype=np.int8).reshape(n, q)
        )
        np.save(self.tmp / "labels" / "low.npy", np.array(self.low, dtype=np.int8).reshape(n, q))
        (self.tmp / "meta").mkdir()
        for name, kind in META_FIELDS.items():
            values = self.meta[name]
            if kind == "U":
                width = max([len(v) for v in values] + [1])
                array = np.array(values, dtype=f"<U{width}").reshape(n)
            else:
                array = np.array(values, dtype=kind).reshape(n)
            np.save(self.tmp / "meta" / f"{name}.npy", array)
        with open(self.tmp / "manifest.json", "w", encoding="utf-8") as handle:
            json.dump(manifest, handle, indent=2, sort_keys=False)
            handle.write("\n")
        for sub in ("features", "labels", "meta"):
            target = self.out / sub
            if target.exists():
                shutil.rmtree(target)
            (self.tmp / sub).rename(target)
        os.replace(self.tmp / "manifest.json", self.out / "manifest.json")
        shutil.rmtree(self.tmp, ignore_errors=True)

    def abort(self) -> None:
        for handle in self._raw.values():
            handle.close()
        shutil.rmtree(self.tmp, ignore_errors=True)


def _raw_to_npy(raw: Path, target: Path, shape: tuple, dtype: np.dtype) -> None:
    expected = int(np.prod(shape)) * dtype.itemsize
    if raw.stat().st_size != expected:
        raise AssertionError(f"{raw.name}: {raw.stat().st_size} bytes, expected {expected}")
    with open(target, "wb") as out:
        np.lib.format.write_array_header_1_0(
            out,
            {"descr": np.lib.format.dtype_to_descr(dtype), "fortran_order": False, "shape": shape},
        )
        with open(raw, "rb") as src:
            shutil.copyfileobj(src, out, 1 << 20)
    raw.unlink()
