"""Export options: the window, the resampling tolerance, which pedestrians, the occupancy crop."""

from __future__ import annotations

import hashlib
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

from storage.errors import StorageError

FORMAT_VERSION = "1"
NS = 1_000_000_000
Warn = Callable[[str], None]


class ExportError(StorageError):
    """The export as a whole cannot go on (no database, an unknown session, an existing output)."""


@dataclass(frozen=True)
class ExportOptions:
    window_s: float = 8.0
    rate_hz: float = 5.0
    tolerance_s: float = 0.2  # a step needs a sample this close, else it is masked
    radius_m: float = 7.2  # other pedestrians this close to the robot (Hall's public space)
    max_people: int = 10
    fov_deg: float | None = None  # forward field of view (whole angle); None: all around
    rear_fov_deg: float | None = None  # backward field of view; None: as fov_deg
    occupancy_size_m: float = 7.2
    occupancy_px: int = 72  # 0.1 m per pixel, the resolution of the paper's lab map
    all_prompts: bool = False  # also prompts that were skipped, timed out or missed (no labels)
    resnet_weights: Path | None = None
    _resnet_weights_sha256: str | None = field(default=None, init=False, repr=False)

    def __post_init__(self):
        if self.window_s <= 0 or self.rate_hz <= 0:
            raise ExportError("window and rate must be positive")
        if abs(self.window_s * self.rate_hz - round(self.window_s * self.rate_hz)) > 1e-9:
            raise ExportError(
                f"window_s x rate_hz must be a whole number of steps, got "
                f"{self.window_s * self.rate_hz:g}"
            )
        if self.tolerance_s < 0 or self.radius_m <= 0 or self.max_people < 0:
            raise ExportError("tolerance, radius and max people must not be negative")
        for name in ("fov_deg", "rear_fov_deg"):
            value = getattr(self, name)
            if value is not None and not 0 <= value <= 360:
                raise ExportError(f"{name} must be within 0-360 degrees")
        if self.occupancy_px <= 0 or self.occupancy_size_m <= 0:
            raise ExportError("the occupancy crop needs a positive size")
        # Read when the options are made, just before the export loads the weights; not an
        # argument, so options read back from a manifest or a model file (storage.model, which
        # drops the weights) are made as before.
        digest = None if self.resnet_weights is None else _sha256(Path(self.resnet_weights))
        object.__setattr__(self, "_resnet_weights_sha256", digest)

    @property
    def resnet_weights_sha256(self) -> str | None:
        """The weights file's SHA-256 (hex): the manifest names the weights by file name and by
        content, so two files under one name are told apart."""
        return self._resnet_weights_sha256

    @property
    def steps(self) -> int:
        return round(self.window_s * self.rate_hz)

    @property
    def step_ns(self) -> int:
        return round(NS / self.rate_hz)

    @property
    def tolerance_ns(self) -> int:
        return round(self.tolerance_s * NS)

    def as_dict(self) -> dict:
        rear = self.rear_fov_deg if self.rear_fov_deg is not None else self.fov_deg
        weights = None if self.resnet_weights is None else Path(self.resnet_weights).name
        return {
            "window_s": self.window_s,
            "rate_hz": self.rate_hz,
            "steps": self.steps,
            "tolerance_s": self.tolerance_s,
            "radius_m": self.radius_m,
            "max_people": self.max_people,
            "fov_deg": self.fov_deg,
            "rear_fov_deg": rear,
            "occupancy_size_m": self.occupancy_size_m,
            "occupancy_px": self.occupancy_px,
            "all_prompts": self.all_prompts,
            "resnet_weights": weights,
            "resnet_weights_sha256": self.resnet_weights_sha256,
        }


def _sha256(path: Path) -> str:
    try:
        with open(path, "rb") as file:
            return hashlib.file_digest(file, "sha256").hexdigest()
    except OSError as exc:
        raise ExportError(f"{path}: cannot read the ResNet-18 weights ({exc.strerror})") from None
