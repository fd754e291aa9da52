"""The manifest: every rule and option of an export, its counts, sources and warnings."""

from __future__ import annotations

import hashlib
from pathlib import Path
from typing import TYPE_CHECKING, Any

from protocol.study import RATING_MAX, RATING_MIN, RATINGS
from storage.export.features import FEATURE_GROUPS
from storage.export.options import FORMAT_VERSION
from storage.export.writer import META_FIELDS

if TYPE_CHECKING:
    from storage.export.exporter import Exporter, Sample


class Stats:
    def __init__(self, question_ids: list[str], layout: dict):
        self.question_ids = question_ids
        self.hist = {q: [0] * len(RATINGS) for q in question_ids}
        self.low = {q: 0 for q in question_ids}
        self.masks = {name: [0, 0] for name, spec in layout.items() if name.endswith("_mask")}
        self.participants: dict[str, dict] = {}  # participant id -> its code and sessions
        self.sessions: set[str] = set()
        self.phases: dict[str, int] = {}

    def add(self, sample: Sample) -> None:
        for q, r in sample.ratings.items():
            if q in self.hist and RATING_MIN <= r <= RATING_MAX:
                self.hist[q][r - RATING_MIN] += 1
        for q, is_low in sample.low.items():
            self.low[q] += int(is_low)
        for name in self.masks:
            m = sample.arrays[name]
            self.masks[name][0] += int(m.sum())
            self.masks[name][1] += int(m.size)
        # One person is one participant id (a second session shares it); the code is a label.
        who = self.participants.setdefault(
            sample.meta["participant_id"],
            {
                "participant_id": sample.meta["participant_id"],
                "participant_code": sample.meta["participant_code"],
                "sessions": [],
            },
        )
        if sample.meta["session_id"] not in who["sessions"]:
            who["sessions"].append(sample.meta["session_id"])
        self.sessions.add(sample.meta["session_id"])
        phase = sample.meta["phase"]
        self.phases[phase] = self.phases.get(phase, 0) + 1


def build_manifest(exporter: Exporter, layout: dict, stats: Stats, count: int) -> dict:
    options = exporter.options
    studies: dict[str, dict[str, Any]] = {}
    for info in exporter.session_infos:
        study = exporter._study(info)
        key = hashlib.sha256(info.study_toml.encode()).hexdigest()
        studies.setdefault(
            key,
            {
                "study_id": info.study_id,
                "name": study.name,
                "toml_sha256": key,
                "questions": [
                    {
                        "id": q.id,
                        "text": q.text,
                        "anchors": list(q.anchors),
                        "low_ratings": list(q.low_ratings),
                    }
                    for q in study.questions
                ],
                "sessions": [],
            },
        )["sessions"].append(info.id)
    features = {}
    for name, spec in layout.items():
        entry = {
            "file": f"features/{name}.npy",
            "shape": ["N", *spec["shape"]],
            "dtype": spec["dtype"],
        }
        for key in ("names", "units", "frame", "mask", "description"):
            if spec.get(key) is not None:
                entry[key] = spec[key]
        features[name] = entry
    groups = {g: [n for n in names if n in layout] for g, names in FEATURE_GROUPS.items()}
    return {
        "format": "sean-together-dataset",
        "format_version": FORMAT_VERSION,
        "samples": count,
        "options": options.as_dict(),
        "time": {
            "steps": options.steps,
            "step_s": 1 / options.rate_hz,
            "step_offsets_s": [
                round(-(options.steps - 1 - k) / options.rate_hz, 9) for k in range(options.steps)
            ],
            "rule": "step k is at active time (prompt active) - (steps-1-k)/rate: the last step is "
            "the moment the prompt opened; active time stands still while paused, so a "
            "window is 8 s of unpaused time and may reach back across an earlier pause",
        },
        "resampling": {
            "continuous": "linear between the samples around the step, both within tolerance; "
            "else the nearer sample within tolerance; else masked; only samples "
            "of the step's own running stretch (never across a pause or a task "
            "change), so step_wall_ns is the time of the values",
            "angles": "yaw interpolated along the shorter arc",
            "discrete": "the latest sample at or before the step, within tolerance (eye_valid, "
            "lip_valid, gaze valid)",
            "state": "goal and occupancy: the latest message at or before the step, of any age",
            "tolerance_s": options.tolerance_s,
            "sample_time": "publish_time: the capture time mapped to the server clock",
            "no_look_ahead": "nothing captured after the prompt opened is used",
            "masked_values": "NaN in float arrays, -1 in occupancy, False in the masks",
        },
        "feature_groups": groups,
        "features": features,
        "labels": {
            "question_ids": exporter.question_ids,
            "ratings": {
                "file": "labels/ratings.npy",
                "shape": ["N", len(exporter.question_ids)],
                "dtype": "int8",
                "values": "1-5; 0 where the question was not asked (or the prompt not answered)",
            },
            "low": {
                "file": "labels/low.npy",
                "shape": ["N", len(exporter.question_ids)],
                "dtype": "int8",
                "values": "1 low (poor performance), 0 medium-to-high, -1 no rating",
            },
            "binary_rule": "low = the rating is in the question's low_ratings, from the study "
            "each session ran (see studies)",
        },
        "meta": {
            name: {"file": f"meta/{name}.npy", "dtype": "text" if kind == "U" else kind}
            for name, kind in META_FIELDS.items()
        },
        "studies": list(studies.values()),
        "participants": [stats.participants[p] for p in sorted(stats.participants)],
        "counts": {
            "samples": count,
            "sessions": len(stats.sessions),
            "participants": len(stats.participants),
            "phases": dict(sorted(stats.phases.items())),
            "ratings": {q: {str(r + 1): n for r, n in enumerate(h)} for q, h in stats.hist.items()},
            "low": stats.low,
            "mask_fraction_valid": {
                name: (round(v / t, 6) if t else None) for name, (v, t) in stats.masks.items()
            },
        },
        "sources": [
            {
                "session_id": s.session_id,
                "path": _rel(s.path, exporter.data_dir),
                "bytes": s.size,
                "sha256": s.sha256,
                "status": s.status,
            }
            for s in exporter.sources
        ],
        "skipped_sessions": exporter.skipped_sessions,
        "skipped_samples": exporter.skipped_samples,
        "warnings": exporter.warnings,
    }


def _rel(path: Path, base: Path) -> str:
    try:
        return Path(path).resolve().relative_to(Path(base).resolve()).as_posix()
    except ValueError:
        return str(path)
