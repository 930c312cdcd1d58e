"""What a mask leaves open: every jaw setting that renders the same mask, and the best accuracy any method can reach
from the mask alone.

A simulated frame knows everything that made its mask: the camera, the instrument's pose, its four joints. Hold all
of it but the two jaw angles, sweep those over a lattice, render each setting and keep the ones whose label map is
the frame's, pixel for pixel. Where a jaw lies behind the other or the wrist, or beyond the image's border, many
settings render the same mask and put its tip in different places; where both tips lie on the outline, only the
true one does. Weighted by the simulator's own prior (:mod:`tooltipnet.sim.scene`'s densities), those settings are
the posterior of the tips given the mask *and* everything else. An oracle told everything else can only do better
than a method that sees the mask alone, so the best share of that posterior one answer can put within ``r`` px
(:func:`best_hit_probability`) bounds every mask-only method's chance of a hit on that frame, and the mean of it
over a split bounds its accuracy. Flawed masks are made from the clean ones by a random process that does not see
the pose, so the clean masks' bound holds for them too.

The lattice is set per frame so that one step moves a tip by about ``px_step`` pixels, and runs through the true
setting. Where a jaw's pixels pin its angle finer than a step, the sweep holds that angle and moves the other jaw
only: the posterior of an oracle that is also told the pinned angle, again at least as good as any mask-only
method. Where both are pinned, the frame counts as determined (bound 1). So these approximations err towards a
higher bound; the lattice's own error was checked by halving its step (``docs/benchmarks.md``), and the search for
the best answer has a variant that cannot fall below it (:func:`best_hit_probability`).
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass
from typing import Callable, Sequence

import numpy as np

from tooltipnet.coords import inside_image
from tooltipnet.errors import TooltipnetError
from tooltipnet.eval.metrics import frame_rmse
from tooltipnet.labels import Part
from tooltipnet.sim import kinematics as kin
from tooltipnet.sim.camera import PinholeCamera
from tooltipnet.sim.render import NEAR, PlacedInstrument, Renderer, Scene, default_renderer
from tooltipnet.sim.scene import (SceneConfig, anchor_density, shaft_direction_density, yaw_density,
                                  yaw_opening_prior)

#: Radii (px) at which :func:`best_hit_probability` is evaluated by default: fine enough to integrate a mean error.
DEFAULT_RADII_PX = np.arange(0.5, 120.01, 0.5)


@dataclass
class JawPosterior:
    """The jaw settings that render a frame's mask: their joints (M, 4), tips (M, 2, 2) px, jaw 1 then jaw 2, and
    prior weights (M,) summing to 1, heaviest first; ``true_index`` is the true setting's row. ``step_rad`` is the
    lattice step; ``renders`` how many settings were rendered; ``determined`` is True where the mask pinned both
    jaws finer than the lattice (the posterior is the truth alone); ``tolerance_px`` how many pixels a kept
    setting's mask may differ by (0: none, :func:`jaw_posterior`'s ``tolerance``)."""

    joints: np.ndarray
    tips: np.ndarray
    weights: np.ndarray
    step_rad: float
    renders: int
    determined: bool
    true_index: int = 0
    tolerance_px: int = 0

    @property
    def spread_px(self) -> float:
        """The largest distance of a posterior tip from the true one's, over both jaws (px)."""
        true = self.tips[self.true_index]
        return float(np.nanmax(np.linalg.norm(self.tips - true, axis=-1))) if len(self.tips) else 0.0

    @property
    def farthest(self) -> np.ndarray:
        """The tips (2, 2) of the setting whose tips lie farthest from the true ones."""
        true = self.tips[self.true_index]
        return self.tips[int(np.nanargmax(np.linalg.norm(self.tips - true, axis=-1).max(axis=-1)))]


def _moving_links(placed: PlacedInstrument) -> list[str]:
    """The links that yaw and opening move (the jaws)."""
    q = placed.joints.copy()
    base = placed.instrument.link_poses(q)
    q[2] += 0.05
    q[3] += 0.05
    moved = placed.instrument.link_poses(q)
    return [k for k in base if not np.allclose(base[k], moved[k], atol=1e-12)]


def jaw_region(placed: PlacedInstrument, camera: PinholeCamera,
               links: Sequence[str] | None = None) -> tuple[int, int, int, int] | None:
    """The image region ``(x0, y0, x1, y1)`` that the jaws can reach at any angle, or None for the whole image
    (a jaw could come near the lens, or the jaws' pivot moves with them). Outside it no jaw setting changes a pixel.
    An empty region (x0 == x1) means the jaws cannot show at all. ``links``: the jaws' links, if known already."""
    links = _moving_links(placed) if links is None else links
    poses = placed.link_poses_in_camera()
    origins = np.stack([poses[k][:3, 3] for k in links])
    if not np.allclose(origins, origins[0], atol=1e-9):
        return None
    radius = 0.0
    for v in placed.instrument.visuals:
        if v.link in links:
            radius = max(radius, float(np.linalg.norm(np.asarray(v.mesh.vertices), axis=1).max()))
    centre = origins[0]
    corners = centre + radius * np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)])
    if corners[:, 2].min() <= 2 * NEAR:
        return None
    px = camera.project(corners)
    w, h = camera.size
    # the cube's projection holds the sphere's; 2 px of slack for rasterisation at the edge
    x0, y0 = np.floor(px.min(axis=0)).astype(int) - 2
    x1, y1 = np.ceil(px.max(axis=0)).astype(int) + 3
    x0, x1 = min(max(x0, 0), w), min(max(x1, 0), w)
    y0, y1 = min(max(y0, 0), h), min(max(y1, 0), h)
    if x1 <= x0 or y1 <= y0:
        return (0, 0, 0, 0)
    return int(x0), int(y0), int(x1), int(y1)


def jaw_posterior(placed: PlacedInstrument, camera: PinholeCamera, config: SceneConfig = SceneConfig(),
                  renderer: Renderer | None = None, px_step: float = 0.5, max_renders: int = 6_000,
                  tips_inside: bool = False, others: Sequence[PlacedInstrument] = (),
                  allowed: Callable[[PlacedInstrument], bool] | None = None,
                  tolerance: float = 0.0) -> JawPosterior:
    """The jaw settings (yaw q3, opening q4; everything else as ``placed``) that render the label map of the true
    setting, with their prior weights.

    The lattice runs over the two jaw angles ``phi1 = q3 + q4 / 2`` and ``phi2 = q3 - q4 / 2`` (a change of
    variables of Jacobian 1) through the true setting, and grows from it through neighbouring settings that render
    the same mask. One step moves a tip by about ``px_step`` px; where a sweep would pass ``max_renders``, the step
    is doubled and the sweep restarts. A visible jaw's own pixels usually pin its angle finer than a step: then
    the sweep is a line along the other jaw, the posterior of an oracle that is also told the pinned angle.
    Closed jaws are a point mass of the prior (:func:`tooltipnet.sim.scene.yaw_opening_prior`); settings on
    that line carry it. ``tips_inside=True`` keeps only settings whose two tips fall on the image: the posterior
    of a split that was chosen so (``--tips-inside``), where no method need consider a tip past the border.
    ``others`` are more instruments in the frame, held where they are (they hide what they cover); ``allowed``
    keeps only the settings (the instrument posed so) for which it returns True, as a frame's selection did.
    ``tolerance > 0`` also keeps settings whose label map differs from the true one in at most that share of the
    true mask's gripper pixels in the jaws' reach (:attr:`JawPosterior.tolerance_px`; with ``others``, theirs
    there count too): the posterior of an observer who cannot tell masks so close apart. A share rather than a
    count, because the model's crop is scaled to the gripper (:mod:`tooltipnet.models.gripper_frame`), so a share
    is a fixed resolution at its input. No learned method reads a mask pixel for pixel (area downsampling, edges
    that wander), so this says what such a method can hope for; the exact bound (0) holds for every method.
    """
    if not 0.0 <= tolerance < 1.0:
        raise TooltipnetError(f"tolerance {tolerance}: give a share of the gripper's pixels in [0, 1)")
    renderer = renderer if renderer is not None else default_renderer()
    inst = placed.instrument
    links = _moving_links(placed)
    if not links:
        raise TooltipnetError(f"instrument {inst.name!r}: no link moves with yaw and opening, so it has no jaws "
                              "to sweep")
    lo, hi = np.asarray(inst.limits.lower), np.asarray(inst.limits.upper)
    open_lo = max(lo[3], 0.0)
    q_true = placed.joints.copy()
    T = placed.cam_T_instrument
    shaft_dir = T[:3, :3] @ (inst.shaft_axis / np.linalg.norm(inst.shaft_axis))
    probe = PlacedInstrument(inst, q_true.copy(), T, placed.instance_id)
    scene = Scene(camera, [probe, *others])

    region = jaw_region(placed, camera, links)
    w, h = camera.size
    if region is None:
        region = (0, 0, w, h)
    visible = region[2] > region[0] and region[3] > region[1]
    target = renderer.render_labels(scene, region) if visible else None
    # the region holds every pixel the jaws can reach, so all of the gripper
    tolerance_px = int(round(tolerance * np.count_nonzero(target == Part.GRIPPER))) if visible else 0

    pin = placed.link_poses_in_camera()[links[0]][:3, 3]
    true_tips_3d = kin.apply(T, inst.tip_positions(q_true))
    reach = float(np.linalg.norm(true_tips_3d - pin, axis=1).max())
    px_per_rad = max(camera.fx, camera.fy) * reach / max(float(pin[2]), 0.005)
    step = px_step / max(px_per_rad, 1e-9)
    phi_true = np.array([q_true[2] + (q_true[3] - open_lo) / 2, q_true[2] - (q_true[3] - open_lo) / 2])
    closed_truth = q_true[3] <= open_lo

    def joints_at(phi: np.ndarray) -> np.ndarray:
        q = q_true.copy()
        q[2] = (phi[0] + phi[1]) / 2
        q[3] = max(phi[0] - phi[1], 0.0) + open_lo
        return q

    def admissible(phi: np.ndarray) -> bool:
        q3, opening = (phi[0] + phi[1]) / 2, phi[0] - phi[1]
        return lo[2] <= q3 <= hi[2] and -1e-12 <= opening <= hi[3] - open_lo

    renders = 0

    def renders_the_mask(phi: np.ndarray) -> bool:
        nonlocal renders
        if not admissible(phi):
            return False
        if not visible:
            return True
        probe.joints = joints_at(phi)
        renders += 1
        # with no tolerance, the very same mask
        return int(np.count_nonzero(renderer.render_labels(scene, region) != target)) <= tolerance_px

    while True:
        renders = 0
        seen: dict[tuple[int, int], bool] = {(0, 0): True}
        queue = deque([(0, 0)])
        overflow = False
        while queue and not overflow:
            i, j = queue.popleft()
            for di in (-1, 0, 1):
                for dj in (-1, 0, 1):
                    n = (i + di, j + dj)
                    if n not in seen:
                        seen[n] = renders_the_mask(phi_true + step * np.array(n))
                        if seen[n]:
                            queue.append(n)
            overflow = renders > max_renders
        if not overflow:
            break
        step *= 2.0

    cells = [k for k, ok in seen.items() if ok]
    phis = [phi_true + step * np.array(k) for k in cells]
    on_closed = [closed_truth and i == j for i, j in cells]
    if not closed_truth:  # the closed line crosses the lattice's rows and columns off the lattice: try both
        for phi in (np.array([phi_true[0], phi_true[0]]), np.array([phi_true[1], phi_true[1]])):
            if renders_the_mask(phi):
                phis.append(phi)
                on_closed.append(True)
    phis, on_closed = np.stack(phis), np.array(on_closed)
    qs = np.stack([joints_at(phi) for phi in phis])
    tips_3d = np.stack([kin.apply(T, inst.tip_positions(q)) for q in qs])  # (M, 2, 3) camera frame
    tips = camera.project(tips_3d.reshape(-1, 3)).reshape(-1, 2, 2)
    if tips_inside:
        keep = np.all(inside_image(tips, camera.size) & (tips_3d[..., 2] > 0), axis=1)
        keep[0] = True  # the true setting, whose split it is
        phis, on_closed, qs, tips_3d, tips = phis[keep], on_closed[keep], qs[keep], tips_3d[keep], tips[keep]
    if allowed is not None:
        keep = np.array([k == 0 or allowed(PlacedInstrument(inst, q, T, placed.instance_id))
                         for k, q in enumerate(qs)])
        phis, on_closed, qs, tips_3d, tips = phis[keep], on_closed[keep], qs[keep], tips_3d[keep], tips[keep]
    density, closed_mass = yaw_opening_prior(qs[:, 2], qs[:, 3], inst.limits, config)
    opening = phis[:, 0] - phis[:, 1]
    # a lattice setting stands for a cell of step^2 (half of it, on the closed line); the closed jaws' point mass
    # lies along a line, step long per setting
    weight = np.where(on_closed, closed_mass * yaw_density(qs[:, 2], inst.limits) * step, 0.0)
    weight = weight + density * step ** 2 * np.where(opening <= 1e-12, 0.5, 1.0) * ~(on_closed & ~closed_truth)
    # the rest of the pose was drawn given where the tips' midpoint went: its density moves with the jaws
    anchors = tips_3d.mean(axis=1)
    rays = anchors / np.linalg.norm(anchors, axis=1, keepdims=True)
    weight = weight * anchor_density(anchors, camera, config) * shaft_direction_density(
        np.broadcast_to(shaft_dir, anchors.shape), rays, config)
    total = weight.sum()
    if len(tips) == 1 or not total > 0:
        return JawPosterior(q_true[None], camera.project(true_tips_3d)[None], np.ones(1), step, renders, True,
                            tolerance_px=tolerance_px)
    order = np.argsort(-weight, kind="stable")
    true_index = int(np.flatnonzero(order == 0)[0])  # row 0 was the true setting
    return JawPosterior(qs[order], tips[order], weight[order] / total, step, renders, False, true_index,
                        tolerance_px)


def best_hit_probability(posterior: JawPosterior, radii: np.ndarray = DEFAULT_RADII_PX, guaranteed: bool = False,
                         max_candidates: int = 600, max_pairs: int = 40, mean_shift_steps: int = 8) -> np.ndarray:
    """For each radius r, the largest posterior share that one answer (a pair of tips) puts within a frame RMSE
    (:func:`tooltipnet.eval.metrics.frame_rmse`, best pairing) of r, shape (len(radii),), non-decreasing.

    The answers tried are the posterior's own tip pairs (up to ``max_candidates``: the heaviest and an even spread
    of the rest), the midpoints of pairs of up to ``max_pairs`` of them, and the best one moved by mean shift (the
    weighted mean of the pairs it holds). That search can miss the best answer by a little; ``guaranteed=True``
    returns instead a bound that cannot fall below it: every pair within r of one answer lies within 2r of each
    other, so the share within 2r of the best posterior pair is at least as large.
    """
    radii = np.asarray(radii, np.float64)
    tips, weights = posterior.tips, posterior.weights
    m = len(tips)
    if m == 1:
        return np.ones(len(radii))

    def spread(n: int) -> np.ndarray:
        if m <= n:
            return np.arange(m)
        return np.unique(np.concatenate([np.arange(n // 2), np.linspace(0, m - 1, n - n // 2).round().astype(int)]))

    def distances(centres: np.ndarray) -> np.ndarray:
        out = np.empty((len(centres), m))
        chunk = max(1, 2_000_000 // m)
        for s in range(0, len(centres), chunk):
            block = centres[s:s + chunk]
            pred = np.repeat(block, m, axis=0)
            true = np.tile(tips, (len(block), 1, 1))
            out[s:s + chunk] = frame_rmse(pred, true).reshape(len(block), m)
        return out

    own = tips[spread(max_candidates)]
    if guaranteed:
        d = distances(own)
        return np.maximum.accumulate(np.array([float(((d < 2 * r) @ weights).max()) for r in radii]))
    few = tips[spread(max_pairs)]
    i, j = np.triu_indices(len(few), 1)
    midpoints = (few[i] + _aligned(few[j], few[i])) / 2 if len(i) else np.zeros((0, 2, 2))
    cand = np.concatenate([own, midpoints])
    d = distances(cand)
    best = np.ones(len(radii))
    for k, r in enumerate(radii):
        mass = (d < r) @ weights
        top = int(np.argmax(mass))
        best[k] = mass[top]
        centre, near = cand[top], d[top]
        for _ in range(mean_shift_steps):
            if best[k] >= 1.0 - 1e-12:
                break
            held = near < r
            if not held.any():
                break
            moved = np.einsum("m,mkd->kd", weights[held], _aligned(tips[held], centre)) / weights[held].sum()
            if np.allclose(moved, centre, atol=1e-3):
                break
            centre, near = moved, distances(moved[None])[0]
            best[k] = max(best[k], float((near < r) @ weights))
        if best[k] >= 1.0 - 1e-12:
            break  # a hit within r is a hit within every larger radius
    return np.maximum.accumulate(np.minimum(best, 1.0))


def _aligned(tips: np.ndarray, centre: np.ndarray) -> np.ndarray:
    """Each tip pair (M, 2, 2) in the order that pairs it best with ``centre`` (2, 2), or with the matching
    ``centre`` pair where it is (M, 2, 2) too."""
    direct = np.sum((tips - centre) ** 2, axis=(-1, -2))
    swapped = np.sum((tips[:, ::-1] - centre) ** 2, axis=(-1, -2))
    return np.where((swapped < direct)[:, None, None], tips[:, ::-1], tips)


def mean_error_floor(hit_probability: np.ndarray, radii: np.ndarray = DEFAULT_RADII_PX) -> np.ndarray:
    """A lower bound on any method's expected frame RMSE from :func:`best_hit_probability` curves (..., R):
    E[RMSE] = integral of P(RMSE > r) dr, and P(RMSE > r) >= 1 - best hit probability at r (taken at each step's
    upper end, the integral left out beyond the last radius)."""
    radii = np.asarray(radii, np.float64)
    edges = np.concatenate([[0.0], radii])
    return np.sum(np.diff(edges) * (1.0 - np.asarray(hit_probability)), axis=-1)
