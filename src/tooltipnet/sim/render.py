"""Render a scene of one or more posed instruments into exact label, jaw-id and instance-id maps.

OpenGL rasterisation through moderngl on a headless EGL context (Mesa's llvmpipe on a CPU-only machine, the GPU
driver elsewhere). A rasteriser samples each triangle at pixel centres and keeps the nearest fragment, which is
exactly "each pixel takes the label of the first surface hit by the ray through its centre"; the tests check it
against trimesh + embreex ray casting. The projection matrix puts pixel centres where :mod:`tooltipnet.coords`
has them, and keeps image row 0 as the framebuffer's first row so the read-back needs no flip.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from tooltipnet.coords import inside_image
from tooltipnet.errors import TooltipnetError
from tooltipnet.sim import kinematics as kin
from tooltipnet.sim.camera import PinholeCamera
from tooltipnet.sim.instrument import Instrument

#: Near and far clipping planes (m). The near plane is close so a shaft passing beside the lens still reaches
#: the image border; 24-bit depth then still resolves ~2 micrometres at 150 mm.
NEAR, FAR = 1e-3, 3.0
#: A tip counts as hidden when something other than its own jaw lies this much (m) nearer on its pixel's ray
#: (more than the blade's thickness, so closed jaws, whose blades overlap, do not hide each other's tips).
OCCLUSION_TOLERANCE = 1.0e-3

NO_CONTEXT_HINT = ("no OpenGL context could be made (moderngl, EGL backend): {why}; install Mesa's EGL and "
                   "drivers, e.g. `apt-get install libegl1 libgl1-mesa-dri`, or run on a machine with a GPU driver")


@dataclass
class PlacedInstrument:
    """An instrument posed in a scene: its four joints (4,) and its pose ``cam_T_instrument`` (4, 4) in metres."""

    instrument: Instrument
    joints: np.ndarray
    cam_T_instrument: np.ndarray
    instance_id: int = 1

    def __post_init__(self) -> None:
        self.joints = np.asarray(self.joints, dtype=np.float64).reshape(4)
        self.cam_T_instrument = np.asarray(self.cam_T_instrument, dtype=np.float64).reshape(4, 4)

    def link_poses_in_camera(self) -> dict[str, np.ndarray]:
        return {k: self.cam_T_instrument @ T for k, T in self.instrument.link_poses(self.joints).items()}

    def tips_in_camera(self) -> np.ndarray:
        """(2, 3) metres, jaw 1 then jaw 2."""
        return kin.apply(self.cam_T_instrument, self.instrument.tip_positions(self.joints))


@dataclass
class Scene:
    camera: PinholeCamera
    instruments: list[PlacedInstrument] = field(default_factory=list)


@dataclass
class RenderResult:
    """What a scene looks like. K instruments, in the scene's order; maps are (H, W) uint8.

    ``tips`` (K, 2, 2) pixels (sub-pixel, may lie outside the image), ``tips_3d`` (K, 2, 3) camera frame metres,
    ``tips_inside`` (K, 2) on the image, ``tips_occluded`` (K, 2) hidden behind another part, jaw or instrument.
    """

    labels: np.ndarray
    jaws: np.ndarray
    instances: np.ndarray
    tips: np.ndarray
    tips_3d: np.ndarray
    tips_inside: np.ndarray
    tips_occluded: np.ndarray


def projection_matrix(camera: PinholeCamera, near: float = NEAR, far: float = FAR) -> np.ndarray:
    """OpenCV camera frame -> OpenGL clip space (4, 4), pixel centre (u, v) at NDC ``2 (u + 0.5) / W - 1``."""
    w, h = camera.size
    a = (far + near) / (far - near)
    b = -2.0 * far * near / (far - near)
    return np.array([
        [2 * camera.fx / w, 0.0, (2 * camera.cx + 1) / w - 1, 0.0],
        [0.0, 2 * camera.fy / h, (2 * camera.cy + 1) / h - 1, 0.0],
        [0.0, 0.0, a, b],
        [0.0, 0.0, 1.0, 0.0],
    ])


_VERTEX = """
#version 330
uniform mat4 mvp;
in vec3 in_pos;
void main() { gl_Position = mvp * vec4(in_pos, 1.0); }
"""
_FRAGMENT = """
#version 330
uniform vec4 ids;
out vec4 colour;
void main() { colour = ids; }
"""


def _load_triton_first() -> None:
    """Load triton's native library, where it is installed, before the EGL context: Mesa's llvmpipe brings its own
    LLVM, and triton's LLVM loaded after it segfaulted, so a process that rendered and then imported timm or
    torchvision (which load torch._dynamo and with it triton) crashed. Loaded first, both work (0.13 s)."""
    import importlib.util

    if importlib.util.find_spec("triton") is None:
        return
    try:
        import triton._C.libtriton  # noqa: F401
    except Exception:  # noqa: BLE001 - a broken triton only matters to code that uses it
        pass


def create_context():
    """A headless moderngl context (EGL); a one-line :class:`TooltipnetError` where none can be made."""
    _load_triton_first()
    try:
        import moderngl
    except ImportError as exc:
        raise TooltipnetError(NO_CONTEXT_HINT.format(why=f"moderngl is not installed ({exc})")) from None
    try:
        return moderngl.create_standalone_context(backend="egl")
    except Exception as exc:  # moderngl/glcontext raise plain Exceptions when EGL is missing
        why = " ".join(str(exc).split()) or type(exc).__name__
        raise TooltipnetError(NO_CONTEXT_HINT.format(why=why)) from None


class Renderer:
    """Renders scenes; keeps one GL context, one framebuffer per image size and the meshes uploaded once."""

    def __init__(self, ctx=None):
        self.ctx = ctx if ctx is not None else create_context()
        self.program = self.ctx.program(vertex_shader=_VERTEX, fragment_shader=_FRAGMENT)
        self._fbo = None
        self._size: tuple[int, int] | None = None
        self._meshes: dict[int, tuple[Instrument, list]] = {}

    def _framebuffer(self, size: tuple[int, int]):
        if self._size != size:
            if self._fbo is not None:
                self._fbo.release()
            self._fbo = self.ctx.framebuffer(color_attachments=[self.ctx.renderbuffer(size, 4)],
                                             depth_attachment=self.ctx.depth_renderbuffer(size))
            self._size = size
        return self._fbo

    def _uploaded(self, instrument: Instrument) -> list:
        key = id(instrument)
        if key not in self._meshes or self._meshes[key][0] is not instrument:
            vaos = []
            for v in instrument.visuals:
                tris = np.asarray(v.mesh.vertices, dtype=np.float32)[np.asarray(v.mesh.faces)].reshape(-1, 3)
                vbo = self.ctx.buffer(np.ascontiguousarray(tris).tobytes())
                vaos.append((v, self.ctx.vertex_array(self.program, [(vbo, "3f", "in_pos")])))
            self._meshes[key] = (instrument, vaos)  # holding the instrument keeps id() from being reused
        return self._meshes[key][1]

    def _draw(self, scene: Scene, scissor: tuple[int, int, int, int] | None = None):
        """Rasterise ``scene`` into the framebuffer, only inside ``scissor = (x, y, width, height)`` if given;
        returns the framebuffer and the projection matrix."""
        import moderngl

        camera = scene.camera
        fbo = self._framebuffer(camera.size)
        fbo.use()
        fbo.scissor = scissor
        fbo.clear(0.0, 0.0, 0.0, 0.0, depth=1.0)
        self.ctx.enable(moderngl.DEPTH_TEST)
        self.ctx.disable(moderngl.CULL_FACE | moderngl.BLEND)
        P = projection_matrix(camera)
        for placed in scene.instruments:
            if not 0 < placed.instance_id < 256:
                raise TooltipnetError(f"instance id {placed.instance_id} does not fit a uint8 map (1..255)")
            poses = placed.link_poses_in_camera()
            for visual, vao in self._uploaded(placed.instrument):
                mvp = P @ poses[visual.link]
                self.program["mvp"].write(mvp.T.astype(np.float32).tobytes())
                self.program["ids"].value = (int(visual.part) / 255.0, int(visual.jaw) / 255.0,
                                             placed.instance_id / 255.0, 1.0)
                vao.render(moderngl.TRIANGLES)
        fbo.scissor = None
        return fbo, P

    def render_labels(self, scene: Scene, region: tuple[int, int, int, int] | None = None) -> np.ndarray:
        """Only the label map, (H, W) uint8, or its ``region = (x0, y0, x1, y1)`` (columns x0..x1-1, rows y0..y1-1)
        as an (y1 - y0, x1 - x0) array. Rasterising and reading back a small region is what makes sweeping many
        poses cheap (:mod:`tooltipnet.eval.ambiguity`: about 4x faster for a quarter of the image)."""
        w, h = scene.camera.size
        x0, y0, x1, y1 = region if region is not None else (0, 0, w, h)
        if not (0 <= x0 < x1 <= w and 0 <= y0 < y1 <= h):
            raise TooltipnetError(f"render region {region} is empty or leaves the {w}x{h} image")
        viewport = (int(x0), int(y0), int(x1 - x0), int(y1 - y0))
        fbo, _ = self._draw(scene, viewport)
        raw = fbo.read(viewport=viewport, components=1, dtype="f1")
        return np.frombuffer(raw, np.uint8).reshape(y1 - y0, x1 - x0).copy()

    def render(self, scene: Scene) -> RenderResult:
        camera = scene.camera
        size = camera.size
        fbo, P = self._draw(scene)
        w, h = size
        rgba = np.frombuffer(fbo.read(components=4, dtype="f1"), np.uint8).reshape(h, w, 4)
        labels, jaws, instances = (np.ascontiguousarray(rgba[..., c]) for c in range(3))

        k = len(scene.instruments)
        tips_3d = np.stack([p.tips_in_camera() for p in scene.instruments]) if k else np.zeros((0, 2, 3))
        tips = camera.project(tips_3d.reshape(-1, 3)).reshape(k, 2, 2)
        inside = inside_image(tips, size) & (tips_3d[..., 2] > 0)
        occluded = np.zeros((k, 2), bool)
        a, b = P[2, 2], P[2, 3]
        for i, placed in enumerate(scene.instruments):
            for t in range(2):
                if not inside[i, t]:
                    continue
                col, row = (int(min(max(round(c), 0), s - 1)) for c, s in zip(tips[i, t], size))
                d = float(np.frombuffer(fbo.read(viewport=(col, row, 1, 1), components=1, attachment=-1,
                                                 dtype="f4"), np.float32)[0])
                if d >= 1.0:
                    continue  # background on that pixel: nothing in front
                surface_z = b / ((2.0 * d - 1.0) - a)
                own = instances[row, col] == placed.instance_id and jaws[row, col] == t + 1
                occluded[i, t] = (not own) and surface_z < tips_3d[i, t, 2] - OCCLUSION_TOLERANCE
        return RenderResult(labels, jaws, instances, tips, tips_3d, inside, occluded)


_RENDERER: Renderer | None = None


def default_renderer() -> Renderer:
    """One renderer per process (GL contexts are not shared across processes)."""
    global _RENDERER
    if _RENDERER is None:
        _RENDERER = Renderer()
    return _RENDERER


def render(scene: Scene) -> RenderResult:
    return default_renderer().render(scene)
