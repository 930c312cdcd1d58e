"""The pinhole camera, in the project's pixel convention (:mod:`tooltipnet.coords`).

Camera frame as OpenCV's: x right, y down, z forward (metres). ``u = fx X/Z + cx``, ``v = fy Y/Z + cy`` lands on
the pixel convention directly (origin at the centre of the top-left pixel).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

from tooltipnet.errors import InputError


@dataclass(frozen=True)
class PinholeCamera:
    fx: float
    fy: float
    cx: float
    cy: float
    width: int = 640
    height: int = 512

    def __post_init__(self) -> None:
        if not (self.fx > 0 and self.fy > 0):
            raise InputError(f"camera: focal lengths must be positive, got fx={self.fx}, fy={self.fy}")
        if not (int(self.width) > 0 and int(self.height) > 0):
            raise InputError(f"camera: image size must be positive, got {self.width}x{self.height}")

    @property
    def size(self) -> tuple[int, int]:
        """(W, H)"""
        return int(self.width), int(self.height)

    @property
    def K(self) -> np.ndarray:
        """Intrinsic matrix (3, 3)."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    def project(self, points: np.ndarray) -> np.ndarray:
        """Camera-frame points (N, 3) -> pixels (N, 2). Points at Z <= 0 give NaN."""
        p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        z = p[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            uv = np.stack([self.fx * p[:, 0] / z + self.cx, self.fy * p[:, 1] / z + self.cy], axis=1)
        uv[z <= 0] = np.nan
        return uv

    def ray(self, pixels: np.ndarray) -> np.ndarray:
        """Pixels (N, 2) -> points (N, 3) at depth Z = 1 on the rays through them."""
        px = np.asarray(pixels, dtype=np.float64).reshape(-1, 2)
        return np.stack([(px[:, 0] - self.cx) / self.fx, (px[:, 1] - self.cy) / self.fy, np.ones(len(px))], axis=1)

    def to_dict(self) -> dict:
        return {k: (int(v) if k in ("width", "height") else float(v)) for k, v in asdict(self).items()}

    @classmethod
    def from_dict(cls, d: dict) -> "PinholeCamera":
        return cls(float(d["fx"]), float(d["fy"]), float(d["cx"]), float(d["cy"]), int(d["width"]), int(d["height"]))


@dataclass(frozen=True)
class CameraRange:
    """Ranges the sampler draws intrinsics from (pixels, at ``width`` x ``height``)."""

    width: int = 640
    height: int = 512
    focal: tuple[float, float] = (400.0, 1200.0)  # fx drawn log-uniform
    aspect: tuple[float, float] = (0.98, 1.02)  # fy / fx
    principal_offset: float = 0.05  # cx, cy within this fraction of the size from the image centre

    def __post_init__(self) -> None:
        if not (0 < self.focal[0] <= self.focal[1]):
            raise InputError(f"camera range: focal range {self.focal} must be positive and increasing")
        if not (0 < self.aspect[0] <= self.aspect[1]):
            raise InputError(f"camera range: aspect range {self.aspect} must be positive and increasing")


def sample_camera(rng: np.random.Generator, r: CameraRange = CameraRange()) -> PinholeCamera:
    fx = float(np.exp(rng.uniform(np.log(r.focal[0]), np.log(r.focal[1]))))
    fy = fx * float(rng.uniform(*r.aspect))
    cx = (r.width - 1) / 2 + float(rng.uniform(-1, 1)) * r.principal_offset * r.width
    cy = (r.height - 1) / 2 + float(rng.uniform(-1, 1)) * r.principal_offset * r.height
    return PinholeCamera(fx, fy, cx, cy, r.width, r.height)
