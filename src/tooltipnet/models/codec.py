"""Heatmap codec: keypoints to Gaussian target heatmaps and heatmaps back to sub-pixel keypoints.

One class owns the geometry between an input image and its heatmap, so the pixel convention of
:mod:`tooltipnet.coords` (origin at the centre of the top-left pixel) holds end to end. A heatmap of stride ``s``
has cell ``(i, j)`` covering input pixels ``[j*s - 0.5, (j+1)*s - 0.5]``; its centre lies at input
``x = (j + 0.5) * s - 0.5``. This is :func:`tooltipnet.coords.resize_points` between the two sizes. The trap it
avoids: ``linspace(-1, 1, W) * W / 2`` puts the first cell centre on the image edge and shifts every decoded point
by up to a cell.

Shapes: ``N`` images, ``K`` keypoints (2 tips), ``D = 2`` coordinates ``(x, y)``; heatmaps ``(N, K, h, w)``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F

from tooltipnet.coords import resize_points


@dataclass(frozen=True)
class HeatmapCodec:
    """Geometry and target shape for heatmaps of ``input_size = (W, H)`` pixels at ``stride``.

    ``sigma`` is the standard deviation of the Gaussian targets in heatmap cells.
    """

    input_size: tuple[int, int]
    stride: int
    sigma: float = 1.5

    def __post_init__(self) -> None:
        w, h = self.input_size
        if w % self.stride or h % self.stride:
            raise ValueError(f"input size {self.input_size} is not a multiple of the heatmap stride {self.stride}")

    # -- geometry: the one place that knows the input-to-heatmap scale ------------------------------------------
    @property
    def heatmap_size(self) -> tuple[int, int]:
        """``(w, h)`` of the heatmap."""
        return self.input_size[0] // self.stride, self.input_size[1] // self.stride

    def to_heatmap(self, points: np.ndarray) -> np.ndarray:
        """Input pixels ``(..., 2)`` -> heatmap cells ``(..., 2)`` (same convention, cell centres at integers)."""
        return resize_points(points, self.input_size, self.heatmap_size)

    def from_heatmap(self, points: np.ndarray) -> np.ndarray:
        """Heatmap cells ``(..., 2)`` -> input pixels ``(..., 2)``."""
        return resize_points(points, self.heatmap_size, self.input_size)

    def cell_centres(self, device=None, dtype=torch.float32) -> tuple[torch.Tensor, torch.Tensor]:
        """Input-pixel coordinates of the cell centres: ``xs (w,)``, ``ys (h,)``."""
        w, h = self.heatmap_size
        s = float(self.stride)
        xs = (torch.arange(w, device=device, dtype=dtype) + 0.5) * s - 0.5
        ys = (torch.arange(h, device=device, dtype=dtype) + 0.5) * s - 0.5
        return xs, ys

    # -- encode ----------------------------------------------------------------------------------------------------
    def encode(self, keypoints: np.ndarray, visible: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Keypoints ``(N, K, 2)`` in input pixels -> Gaussian targets ``(N, K, h, w)`` float32 with peak 1 at the
        sub-pixel position, and target weights ``(N, K)`` (0 for a missing or off-image keypoint)."""
        kp = np.asarray(keypoints, dtype=np.float64)
        squeeze = kp.ndim == 2
        if squeeze:
            kp = kp[None]
        n, k, _ = kp.shape
        vis = np.ones((n, k), bool) if visible is None else np.asarray(visible, bool).reshape(n, k)
        w, h = self.heatmap_size
        cells = self.to_heatmap(kp)
        finite = np.isfinite(cells).all(-1)
        vis = vis & finite
        cells = np.where(finite[..., None], cells, 0.0)
        gx = np.arange(w, dtype=np.float64)
        gy = np.arange(h, dtype=np.float64)
        ex = np.exp(-((gx[None, None, :] - cells[..., 0:1]) ** 2) / (2 * self.sigma**2))  # (N, K, w)
        ey = np.exp(-((gy[None, None, :] - cells[..., 1:2]) ** 2) / (2 * self.sigma**2))  # (N, K, h)
        heatmaps = (ey[..., :, None] * ex[..., None, :]).astype(np.float32)
        heatmaps[~vis] = 0.0
        weights = vis.astype(np.float32)
        return (heatmaps[0], weights[0]) if squeeze else (heatmaps, weights)

    def encode_torch(self, keypoints: torch.Tensor) -> torch.Tensor:
        """Differentiable-free torch twin of :meth:`encode` for targets made on the fly: ``(N, K, 2)`` input
        pixels -> ``(N, K, h, w)``."""
        xs, ys = self.cell_centres(keypoints.device, keypoints.dtype)
        s = float(self.stride)
        sig = self.sigma * s  # in input pixels
        dx = xs[None, None, :] - keypoints[..., 0:1]
        dy = ys[None, None, :] - keypoints[..., 1:2]
        return torch.exp(-(dy[..., :, None] ** 2 + dx[..., None, :] ** 2) / (2 * sig**2))

    # -- decode ----------------------------------------------------------------------------------------------------
    @property
    def peak_scale(self) -> float:
        """Sum of a peak-1 Gaussian target over the cells: a probability map times this is on the targets' scale."""
        return 2.0 * math.pi * self.sigma**2

    def soft_argmax(self, logits: torch.Tensor, valid: torch.Tensor | None = None
                    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Differentiable decoding of the network's logits ``(N, K, h, w)``: ``p = softmax(logits)`` over the cells,
        keypoints ``(N, K, 2)`` = the expectation of the cell centres under ``p`` (input pixels), and the heatmap
        ``p * peak_scale`` ``(N, K, h, w)`` on the scale of the peak-1 Gaussian targets (what the MSE compares).

        The expectation is unbiased for a probability map shaped like a Gaussian of ``sigma >= 1`` cell: no
        sharpening (an inverse temperature) that would pull the answer onto the nearest cell centre.

        ``valid`` (broadcastable to the logits, bool) restricts the expectation to some cells. Excluded cells get
        a logit of ``-inf``; multiplying the logits by a 0/1 mask instead gives every excluded cell a weight of
        ``exp(0) = 1`` and drags the answer towards the middle of the excluded area.
        """
        n, k, h, w = logits.shape
        logits = logits.float()
        if valid is not None:
            valid = valid.expand_as(logits)
            # A map with no valid cell at all falls back to the whole map rather than NaN.
            any_valid = valid.flatten(2).any(-1)[..., None, None]
            logits = logits.masked_fill(~valid & any_valid, float("-inf"))
        prob = torch.softmax(logits.flatten(2), dim=-1).view(n, k, h, w)
        xs, ys = self.cell_centres(logits.device)
        x = (prob.sum(2) * xs).sum(-1)
        y = (prob.sum(3) * ys).sum(-1)
        return torch.stack([x, y], dim=-1), prob * self.peak_scale

    def local_soft_argmax(self, logits: torch.Tensor, radius: float) -> tuple[torch.Tensor, torch.Tensor]:
        """:meth:`soft_argmax` restricted to the cells within ``radius`` cells (Chebyshev) of each map's argmax.

        A map that hesitates between two places (both jaw tips, early in training) has its expectation between
        them, on neither; the window keeps the stronger mode. The heatmap returned is the global one (its peak is
        the confidence). ``radius <= 0``: the plain global soft-argmax."""
        if radius <= 0:
            return self.soft_argmax(logits)
        n, k, h, w = logits.shape
        idx = logits.flatten(2).argmax(-1)  # (N, K)
        iy = torch.div(idx, w, rounding_mode="floor")
        ix = idx - iy * w
        rows = torch.arange(h, device=logits.device)[None, None, :, None]
        cols = torch.arange(w, device=logits.device)[None, None, None, :]
        valid = ((rows - iy[..., None, None]).abs() <= radius) & ((cols - ix[..., None, None]).abs() <= radius)
        points, _ = self.soft_argmax(logits, valid)
        _, heat = self.soft_argmax(logits)
        return points, heat

    def decode(self, heatmaps: np.ndarray | torch.Tensor) -> tuple[np.ndarray, np.ndarray]:
        """Heatmaps ``(N, K, h, w)`` -> keypoints ``(N, K, 2)`` in input pixels and confidence ``(N, K)`` in [0, 1].

        The position is the argmax refined by one Newton step on the log-heatmap (DARK, Zhang et al. 2020): for a
        Gaussian peak the log is a quadratic, so the step lands on the exact sub-pixel centre. The confidence is
        the peak value (targets peak at 1), clipped to [0, 1].
        """
        hm = heatmaps.detach().float().cpu().numpy() if isinstance(heatmaps, torch.Tensor) else np.asarray(heatmaps)
        hm = hm.astype(np.float64)
        squeeze = hm.ndim == 3
        if squeeze:
            hm = hm[None]
        n, k, h, w = hm.shape
        flat = hm.reshape(n, k, -1)
        idx = flat.argmax(-1)
        peak = np.take_along_axis(flat, idx[..., None], -1)[..., 0]
        py, px = np.divmod(idx, w)
        cells = np.stack([px, py], -1).astype(np.float64)
        logh = np.log(np.maximum(hm, 1e-10))
        for a in range(n):
            for b in range(k):
                x, y = px[a, b], py[a, b]
                if not (1 <= x < w - 1 and 1 <= y < h - 1):
                    continue
                L = logh[a, b]
                dx = 0.5 * (L[y, x + 1] - L[y, x - 1])
                dy = 0.5 * (L[y + 1, x] - L[y - 1, x])
                dxx = L[y, x + 1] - 2 * L[y, x] + L[y, x - 1]
                dyy = L[y + 1, x] - 2 * L[y, x] + L[y - 1, x]
                dxy = 0.25 * (L[y + 1, x + 1] - L[y + 1, x - 1] - L[y - 1, x + 1] + L[y - 1, x - 1])
                hess = np.array([[dxx, dxy], [dxy, dyy]])
                if np.linalg.det(hess) <= 1e-12 or dxx >= 0 or dyy >= 0:
                    continue  # not a proper maximum: keep the cell centre
                step = -np.linalg.solve(hess, np.array([dx, dy]))
                if np.all(np.abs(step) <= 1.0):
                    cells[a, b] += step
        points = self.from_heatmap(cells)
        conf = np.clip(peak, 0.0, 1.0)
        return (points[0], conf[0]) if squeeze else (points, conf)


def heatmap_mse(pred: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """Mean squared error per image and keypoint: ``(N, K, h, w)`` x2 -> ``(N, K)``."""
    return F.mse_loss(pred.float(), target.float(), reduction="none").flatten(2).mean(-1)
