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

    def window_variance(self, radius: int) -> float:
        """Variance along one axis, in input pixels squared, of a single target Gaussian centred on a cell and
        seen through a Chebyshev window of ``radius`` cells (what :meth:`two_tips` subtracts before it splits a
        blob in two)."""
        offsets = np.arange(-radius, radius + 1, dtype=np.float64)
        g = np.exp(-offsets**2 / (2 * self.sigma**2))
        return float((offsets**2 * g).sum() / g.sum()) * float(self.stride) ** 2

    def two_tips(self, logits: torch.Tensor, radius: int = 3, separation: int = 2, min_ratio: float = 0.2
                 ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Both tips from one shared heatmap ``(N, 1, h, w)`` of logits that marks every tip alike (the network's
        ``tip_heatmaps: shared`` head): ``tips (N, 2, 2)`` input pixels, the heatmap ``(N, 1, h, w)`` on the
        targets' scale, and a raw confidence ``(N, 2)``.

        The two jaws cannot be told apart, so a per-tip heatmap must be taught an order, and where the order is
        unclear both maps may settle on one tip. A shared map has no order to learn. Decoding:

        * two modes: the strongest cell, and the strongest local maximum more than ``separation`` cells
          (Chebyshev) from it if it holds at least ``min_ratio`` of the first one's probability; each tip is the
          soft-argmax over the cells within ``radius`` of its mode that lie nearer to it than to the other;
        * one mode (tips closer than the Gaussians' width merge into one blob): the blob's mean and covariance
          within ``radius`` of its mean (found first round the peak); the tips sit on its long axis at
          ``mean +- a``, where ``a**2`` is the variance along that axis less that of a single target Gaussian (two
          Gaussians ``2a`` apart have variance ``a**2 + sigma**2`` along their line). Closed jaws give ``a`` near 0.

        Confidence: the probability mass each tip's window holds (a peak's height would depend on where the tip
        falls inside its cell). A clean two-mode map holds half per tip, so a mode's mass is doubled; a single
        blob holding about half the map is a map that found one tip and not the other, and keeps its mass.
        All of it runs batched and exports to ONNX (no data-dependent control flow)."""
        n, _, h, w = logits.shape
        prob = torch.softmax(logits.float().flatten(1), dim=-1).view(n, h, w)
        heat = prob[:, None] * self.peak_scale
        xs, ys = self.cell_centres(logits.device)
        rows = torch.arange(h, device=logits.device)[None, :, None]
        cols = torch.arange(w, device=logits.device)[None, None, :]
        flat = prob.flatten(1)

        def cell(index: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
            iy = torch.div(index, w, rounding_mode="floor")
            return iy[:, None, None], (index - iy * w)[:, None, None]

        i1 = flat.argmax(-1)
        y1, x1 = cell(i1)
        cheb1 = torch.maximum((rows - y1).abs(), (cols - x1).abs())
        is_peak = prob >= F.max_pool2d(prob[:, None], 3, stride=1, padding=1)[:, 0]
        candidates = torch.where((cheb1 > separation) & is_peak, prob, torch.zeros_like(prob))
        i2 = candidates.flatten(1).argmax(-1)
        p1 = flat.gather(1, i1[:, None])[:, 0]
        p2 = candidates.flatten(1).gather(1, i2[:, None])[:, 0]
        two = (p2 >= min_ratio * p1) & (p2 > 0)
        y2, x2 = cell(i2)
        cheb2 = torch.maximum((rows - y2).abs(), (cols - x2).abs())
        d1 = (rows - y1) ** 2 + (cols - x1) ** 2
        d2 = (rows - y2) ** 2 + (cols - x2) ** 2

        def moments(window: torch.Tensor):
            wgt = prob * window.to(prob.dtype)
            mass = wgt.sum((1, 2)).clamp_min(1e-12)
            mx = (wgt.sum(1) * xs).sum(-1) / mass
            my = (wgt.sum(2) * ys).sum(-1) / mass
            return wgt, mass, mx, my

        # Two modes, each over its own side of the bisector.
        _, mass_a, ax, ay = moments((cheb1 <= radius) & (d1 <= d2))
        _, mass_b, bx, by = moments((cheb2 <= radius) & (d2 < d1))
        # One mode: split the blob along its long axis, in a window centred on the blob's mean rather than its
        # peak (two tips a few cells apart make a flat-topped blob whose peak sits at one end).
        _, _, mx, my = moments(cheb1 <= radius)
        s = float(self.stride)
        cx = torch.round((mx + 0.5) / s - 0.5)[:, None, None]
        cy = torch.round((my + 0.5) / s - 0.5)[:, None, None]
        wgt, mass, mx, my = moments(torch.maximum((rows - cy).abs(), (cols - cx).abs()) <= radius)
        dx = xs[None, None, :] - mx[:, None, None]
        dy = ys[None, :, None] - my[:, None, None]
        cxx = (wgt * dx * dx).sum((1, 2)) / mass
        cyy = (wgt * dy * dy).sum((1, 2)) / mass
        cxy = (wgt * dx * dy).sum((1, 2)) / mass
        half = 0.5 * (cxx - cyy)
        lam = 0.5 * (cxx + cyy) + torch.sqrt(half * half + cxy * cxy + 1e-12)
        vx, vy = lam - cyy, cxy
        norm = torch.sqrt(vx * vx + vy * vy)
        flat_axis = norm < 1e-6  # isotropic blob: any axis; a is ~0 then
        vx = torch.where(flat_axis, torch.ones_like(vx), vx / norm.clamp_min(1e-6))
        vy = torch.where(flat_axis, torch.zeros_like(vy), vy / norm.clamp_min(1e-6))
        a = torch.sqrt((lam - self.window_variance(radius)).clamp_min(0.0) + 1e-6)
        one_a = torch.stack([mx + a * vx, my + a * vy], -1)
        one_b = torch.stack([mx - a * vx, my - a * vy], -1)
        two_a = torch.stack([ax, ay], -1)
        two_b = torch.stack([bx, by], -1)
        sel = two[:, None]
        tips = torch.stack([torch.where(sel, two_a, one_a), torch.where(sel, two_b, one_b)], 1)
        conf = torch.stack([torch.where(two, 2 * mass_a, mass), torch.where(two, 2 * mass_b, mass)], -1)
        return tips, heat, conf.clamp(0.0, 1.0)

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
