"""Occupancy features: the map crop around the robot, in its frame, and its ResNet-18 embedding.

The crop needs numpy alone. The embedding needs the optional `resnet` extra (torch); the network is
defined here in torchvision's layout, so a torchvision ResNet-18 state_dict loads as it is, but
torchvision itself is not needed and weights are never downloaded: they come from a local file.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from storage.errors import StorageError

UNKNOWN = -1  # nav_msgs/OccupancyGrid's unknown, also used for outside the map
EMBEDDING_DIM = 512
RESNET_INPUT_PX = 224
IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


@dataclass(frozen=True)
class Grid:
    """An occupancy grid as recorded (nav_msgs semantics): data[row, col], row 0 at the origin."""

    data: np.ndarray  # (height, width) int8, 0 free .. 100 occupied, -1 unknown
    resolution: float  # metres per cell
    origin_x: float
    origin_y: float
    origin_yaw: float

    @classmethod
    def from_message(cls, message: dict) -> Grid:
        width, height = int(message["width"]), int(message["height"])
        cells = np.asarray(message["data"], dtype=np.int16)
        if cells.size != width * height:
            raise ValueError(
                f"occupancy data has {cells.size} cells, width x height is {width * height}"
            )
        data = np.clip(cells, UNKNOWN, 100).astype(np.int8).reshape(height, width)
        origin = message.get("origin") or {}
        return cls(
            data,
            float(message["resolution"]),
            float(origin.get("x", 0.0)),
            float(origin.get("y", 0.0)),
            float(origin.get("yaw", 0.0)),
        )

    def padded(self) -> np.ndarray:
        """The grid with a one-cell border of UNKNOWN (cached)."""
        cached = self.__dict__.get("_padded")
        if cached is None:
            cached = np.pad(self.data, 1, constant_values=UNKNOWN)
            object.__setattr__(self, "_padded", cached)
        return cached


def pixel_offsets(size_m: float, px: int) -> tuple[np.ndarray, np.ndarray]:
    """Robot-frame (forward, left) metres of each pixel centre: row 0 is the far front, column 0
    the far left, so the image shows the robot's surroundings with its heading up."""
    step = size_m / px
    centres = (px / 2.0 - 0.5 - np.arange(px)) * step
    forward = np.repeat(centres[:, None], px, axis=1)
    left = np.repeat(centres[None, :], px, axis=0)
    return forward, left


def crop(grid: Grid, poses: np.ndarray, *, size_m: float = 7.2, px: int = 72) -> np.ndarray:
    """The size_m x size_m square of the map around each robot pose (x, y, yaw), rotated into the
    robot frame: (n, px, px) int8, nearest cell; outside the map is UNKNOWN."""
    poses = np.asarray(poses, dtype=np.float64).reshape(-1, 3)
    forward, left = pixel_offsets(size_m, px)
    # float32 halves the time of this, the export's busiest loop; cells stay exact to ~1e-4.
    f = (forward / grid.resolution).astype(np.float32)
    l_ = (left / grid.resolution).astype(np.float32)
    # Pixel -> cell is affine per pose, in cell units; +1 for the border of UNKNOWN added below.
    yaw = poses[:, 2] - grid.origin_yaw
    c = np.cos(yaw).astype(np.float32)[:, None, None]
    s = np.sin(yaw).astype(np.float32)[:, None, None]
    oc, os_ = math.cos(grid.origin_yaw), math.sin(grid.origin_yaw)
    dx, dy = poses[:, 0] - grid.origin_x, poses[:, 1] - grid.origin_y
    bx = ((oc * dx + os_ * dy) / grid.resolution + 1).astype(np.float32)[:, None, None]
    by = ((-os_ * dx + oc * dy) / grid.resolution + 1).astype(np.float32)[:, None, None]
    padded = grid.padded()
    height, width = padded.shape
    # In place: this runs for every step of every sample.
    col = c * f
    col -= s * l_
    col += bx
    row = s * f
    row += c * l_
    row += by
    np.floor(col, out=col)
    np.floor(row, out=row)
    np.clip(col, 0, width - 1, out=col)  # anything off the map lands on the UNKNOWN border
    np.clip(row, 0, height - 1, out=row)
    index = row.astype(np.intp)
    index *= width
    index += col.astype(np.intp)
    return padded.ravel().take(index)


def to_intensity(crops: np.ndarray) -> np.ndarray:
    """Occupancy as a grey image in [0, 1]: free white (1), occupied black (0), unknown 0.5."""
    crops = np.asarray(crops)
    known = crops >= 0
    return np.where(known, 1.0 - crops.astype(np.float32) / 100.0, 0.5).astype(np.float32)


# ------------------------------------------------------------------------------ ResNet-18 (torch)


class ResNetUnavailable(StorageError):
    """The embedding was asked for but torch is not installed (the `resnet` extra)."""


def _torch():
    try:
        import torch
    except ImportError as exc:  # pragma: no cover - depends on the environment
        raise ResNetUnavailable(
            "occupancy embeddings need torch: pip install 'sean-together[resnet]'"
        ) from exc
    return torch


def build_resnet18():
    """ResNet-18 (He et al. 2016) with torchvision's module names, so its state_dict keys match."""
    torch = _torch()
    nn: Any = torch.nn  # torch is optional and imported here, so its types are not checked

    class BasicBlock(nn.Module):
        def __init__(self, inplanes: int, planes: int, stride: int = 1):
            super().__init__()
            self.conv1 = nn.Conv2d(inplanes, planes, 3, stride, 1, bias=False)
            self.bn1 = nn.BatchNorm2d(planes)
            self.relu = nn.ReLU(inplace=True)
            self.conv2 = nn.Conv2d(planes, planes, 3, 1, 1, bias=False)
            self.bn2 = nn.BatchNorm2d(planes)
            self.downsample = None
            if stride != 1 or inplanes != planes:
                self.downsample = nn.Sequential(
                    nn.Conv2d(inplanes, planes, 1, stride, bias=False), nn.BatchNorm2d(planes)
                )

        def forward(self, x):
            identity = x if self.downsample is None else self.downsample(x)
            out = self.relu(self.bn1(self.conv1(x)))
            out = self.bn2(self.conv2(out))
            return self.relu(out + identity)

    class ResNet18(nn.Module):
        def __init__(self, num_classes: int = 1000):
            super().__init__()
            self.conv1 = nn.Conv2d(3, 64, 7, 2, 3, bias=False)
            self.bn1 = nn.BatchNorm2d(64)
            self.relu = nn.ReLU(inplace=True)
            self.maxpool = nn.MaxPool2d(3, 2, 1)
            self.layer1 = nn.Sequential(BasicBlock(64, 64), BasicBlock(64, 64))
            self.layer2 = nn.Sequential(BasicBlock(64, 128, 2), BasicBlock(128, 128))
            self.layer3 = nn.Sequential(BasicBlock(128, 256, 2), BasicBlock(256, 256))
            self.layer4 = nn.Sequential(BasicBlock(256, 512, 2), BasicBlock(512, 512))
            self.avgpool = nn.AdaptiveAvgPool2d(1)
            self.fc = nn.Linear(512, num_classes)  # kept so torchvision checkpoints load strictly

        def embed(self, x):
            x = self.maxpool(self.relu(self.bn1(self.conv1(x))))
            x = self.layer4(self.layer3(self.layer2(self.layer1(x))))
            return torch.flatten(self.avgpool(x), 1)

        def forward(self, x):
            return self.fc(self.embed(x))

    return ResNet18()


class ResNet18Encoder:
    """The 512-d global-average-pool output of ResNet-18 for occupancy crops.

    Input: the crop as a grey image (to_intensity), resized to 224 x 224 (bilinear), the grey
    channel repeated three times, ImageNet normalisation: how a torchvision ImageNet model expects
    its input."""

    def __init__(self, weights: Path, *, batch_size: int = 64):
        torch = _torch()
        self._torch = torch
        self.weights = Path(weights)
        self.batch_size = batch_size
        try:
            state = torch.load(self.weights, map_location="cpu", weights_only=True)
        except FileNotFoundError:
            raise
        except Exception as exc:  # torch reports a bad file in many ways (pickle, zip, ...)
            raise ValueError(f"{self.weights}: not a torch state_dict file ({exc})") from None
        if isinstance(state, dict) and isinstance(state.get("state_dict"), dict):
            state = state["state_dict"]
        if not isinstance(state, dict):
            raise ValueError(f"{self.weights}: not a ResNet-18 state_dict")
        state = {k.removeprefix("module."): v for k, v in state.items()}
        model = build_resnet18()
        expected = model.state_dict()
        missing = [k for k in expected if k not in state and not k.startswith("fc.")]
        unexpected = [k for k in state if k not in expected]
        if missing or unexpected:
            raise ValueError(
                f"{self.weights}: not a torchvision-layout ResNet-18 state_dict "
                f"(missing {missing[:3]}, unexpected {unexpected[:3]})"
            )
        wrong = [k for k, v in state.items() if tuple(v.shape) != tuple(expected[k].shape)]
        if wrong:
            raise ValueError(f"{self.weights}: wrong shapes for {wrong[:3]}")
        model.load_state_dict(state, strict=False)  # a headless checkpoint (no fc) is fine
        self.model = model.eval()
        self._mean = torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1)
        self._std = torch.tensor(IMAGENET_STD).view(1, 3, 1, 1)

    def embed(self, crops: np.ndarray) -> np.ndarray:
        """(n, px, px) occupancy crops -> (n, 512) float32."""
        torch = self._torch
        images = to_intensity(crops)
        out = np.empty((len(images), EMBEDDING_DIM), dtype=np.float32)
        with torch.inference_mode():
            for start in range(0, len(images), self.batch_size):
                x = torch.from_numpy(images[start : start + self.batch_size]).unsqueeze(1)
                x = torch.nn.functional.interpolate(
                    x, size=(RESNET_INPUT_PX, RESNET_INPUT_PX), mode="bilinear", align_corners=False
                )
                x = (x.expand(-1, 3, -1, -1) - self._mean) / self._std
                out[start : start + len(x)] = self.model.embed(x).numpy()
        return out


def save_random_weights(path: Path, *, seed: int = 0) -> Path:
    """A randomly initialised ResNet-18 state_dict in torchvision's layout (tests, dry runs)."""
    torch = _torch()
    torch.manual_seed(seed)
    model = build_resnet18()
    torch.save(model.state_dict(), path)
    return Path(path)
