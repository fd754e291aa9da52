"""A live model for tests and benches that need one but not its quality: the forests trained on
a small synthetic export (tests/synthetic_export.py) shaped as a live session's windows are (the
export's default options), for the default study's questions."""

from __future__ import annotations

from pathlib import Path

from storage.dataset import load_dataset
from storage.export.options import ExportOptions
from storage.model import train
from tests.synthetic_export import write_synthetic_export


def synthetic_live_model(folder: Path, *, feature_set: str = "nav+facial", trees: int = 10) -> Path:
    """Write the export and the model file under `folder`; the model file's path."""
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
