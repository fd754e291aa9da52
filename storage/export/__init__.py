"""Export recorded sessions to the SEAN TOGETHER dataset: one sample per answered prompt.

Rows first: `Exporter.samples()` yields one `Sample` per prompt (the 8 s of unpaused time before
it, resampled to 5 Hz, plus labels and metadata); `DatasetWriter` puts them on disk as .npy files
with a manifest. The layout and every rule are in docs/dataset.md.

The modules, in the order a sample is made: `options`, `recording` (a session's recording,
read through storage.mcapfile), `timeline` (active time, a window's steps), `resample`,
`features` (one function per feature group), `exporter` (the rows), `writer`, `manifest`,
`progress`; and `live`, the same pipeline driven by a running session's frames.
"""

from storage.export.exporter import (
    Exporter,
    ExportReport,
    Sample,
    SessionInfo,
    Source,
    export_dataset,
)
from storage.export.features import FEATURE_GROUPS, group_layout
from storage.export.manifest import build_manifest
from storage.export.options import FORMAT_VERSION, NS, ExportError, ExportOptions
from storage.export.progress import Progress
from storage.export.recording import RecordingError
from storage.export.timeline import Segment, Timeline
from storage.export.writer import META_FIELDS, DatasetWriter

__all__ = [
    "FEATURE_GROUPS",
    "FORMAT_VERSION",
    "META_FIELDS",
    "NS",
    "DatasetWriter",
    "ExportError",
    "ExportOptions",
    "ExportReport",
    "Exporter",
    "Progress",
    "RecordingError",
    "Sample",
    "Segment",
    "SessionInfo",
    "Source",
    "Timeline",
    "build_manifest",
    "export_dataset",
    "group_layout",
]
