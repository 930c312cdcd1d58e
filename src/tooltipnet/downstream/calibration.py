"""Stereo calibrations: SurgPose's ``StereoCalibrationDVRK.ini`` and OpenCV's YAML/XML/JSON files.

One convention, OpenCV's (``cv2.stereoCalibrate``): a point ``X_left`` in the left camera frame is
``X_right = R @ X_left + T`` in the right camera frame; ``T`` carries the length unit of the whole 3D side
(millimetres for SurgPose and for this project). Intrinsics ``K`` (3, 3) are in pixels of the project convention
(origin at the centre of the top-left pixel, as OpenCV's); distortion ``D`` is OpenCV's order
``k1, k2, p1, p2[, k3[, k4, k5, k6]]``.

**SurgPose INI layout** (sections ``[StereoLeft]`` and ``[StereoRight]``; the same layout StereoMIS uses). SurgPose's
README says the file comes from MATLAB's Stereo Camera Calibrator and that ``kc_0, kc_1, kc_4`` are radial and
``kc_2, kc_3`` tangential coefficients, i.e. OpenCV's order. Keys read:

=========================  ==========================================================================
``res_x``, ``res_y``       image size in pixels (optional; needed only to rescale to masks of another size)
``fc_x``, ``fc_y``         focal lengths (px)
``cc_x``, ``cc_y``         principal point (px)
``kc_0`` .. ``kc_4``       distortion ``k1, k2, p1, p2, k3`` (``kc_5`` .. ``kc_7`` = ``k4, k5, k6`` optional)
``R_0`` .. ``R_8``         ``[StereoRight]`` only: rotation, row-major
``T_0`` .. ``T_2``         ``[StereoRight]`` only: translation (mm)
=========================  ==========================================================================

The meaning of ``R``/``T`` (left-to-right, as OpenCV's) follows the public code that reads these files into
``cv2.stereoRectify``; it was not checked against a real SurgPose clip here.

**OpenCV files** (``cv2.FileStorage``: ``.yaml``/``.yml``/``.xml``/``.json``) hold matrices named ``K1``, ``D1``,
``K2``, ``D2``, ``R``, ``T`` (``M1``/``M2`` accepted for ``K1``/``K2``, as OpenCV's stereo sample writes them) and
optionally ``image_width``/``image_height`` or ``image_size``. A ``.json`` file may also be plain JSON with nested
lists under the same names.
"""

from __future__ import annotations

import configparser
import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from tooltipnet.errors import InputError
from tooltipnet.io.atomic import atomic_path, write_text_atomic

OPENCV_SUFFIXES = (".yaml", ".yml", ".xml", ".json")

_KEY_ALIASES = {"K1": ("K1", "M1"), "K2": ("K2", "M2"), "D1": ("D1",), "D2": ("D2",), "R": ("R",), "T": ("T",)}
_KEY_MEANING = {
    "K1": "left camera matrix", "K2": "right camera matrix", "D1": "left distortion", "D2": "right distortion",
    "R": "rotation left -> right", "T": "translation left -> right",
}


@dataclass(frozen=True)
class StereoCalibration:
    """Left/right intrinsics and the left-to-right pose. ``image_size`` is ``(W, H)`` or None when unknown."""

    K1: np.ndarray
    D1: np.ndarray
    K2: np.ndarray
    D2: np.ndarray
    R: np.ndarray
    T: np.ndarray
    image_size: tuple[int, int] | None = None
    source: str = "<memory>"

    def __post_init__(self) -> None:
        for name, shape in (("K1", (3, 3)), ("K2", (3, 3)), ("R", (3, 3))):
            value = np.asarray(getattr(self, name), dtype=np.float64)
            if value.size != 9:
                raise InputError(f"{self.source}: {name} ({_KEY_MEANING[name]}) must be 3x3, got {value.size} values")
            object.__setattr__(self, name, value.reshape(shape))
        for name in ("D1", "D2"):
            value = np.asarray(getattr(self, name), dtype=np.float64).ravel()
            if value.size not in (0, 4, 5, 8, 12, 14):
                raise InputError(f"{self.source}: {name} ({_KEY_MEANING[name]}) has {value.size} coefficients; "
                                 "OpenCV takes 4, 5, 8, 12 or 14")
            object.__setattr__(self, name, value)
        t = np.asarray(self.T, dtype=np.float64).ravel()
        if t.size != 3:
            raise InputError(f"{self.source}: T ({_KEY_MEANING['T']}) must have 3 values, got {t.size}")
        object.__setattr__(self, "T", t)
        for name, value in (("K1", self.K1), ("K2", self.K2), ("R", self.R), ("T", self.T)):
            if not np.isfinite(value).all():
                raise InputError(f"{self.source}: {name} ({_KEY_MEANING[name]}) has non-finite values")
        if abs(np.linalg.det(self.R) - 1.0) > 1e-3 or np.abs(self.R @ self.R.T - np.eye(3)).max() > 1e-3:
            raise InputError(f"{self.source}: R is not a rotation matrix (R R^T != I or det R != 1)")
        if np.linalg.norm(self.T) == 0:
            raise InputError(f"{self.source}: T is zero; a stereo pair needs a baseline")
        if self.image_size is not None:
            object.__setattr__(self, "image_size", (int(self.image_size[0]), int(self.image_size[1])))

    @property
    def baseline(self) -> float:
        """Distance between the two camera centres, in the units of T."""
        return float(np.linalg.norm(self.T))

    def resized(self, size: tuple[int, int]) -> "StereoCalibration":
        """The calibration for both images resized to ``size = (W, H)`` (masks are often smaller than the video).

        Follows :func:`tooltipnet.coords.resize_points`: pixel edges scale, so ``c' = (c + 0.5) s - 0.5``.
        Distortion acts on normalised coordinates and does not change.
        """
        if self.image_size is None:
            raise InputError(f"{self.source}: the calibration does not give its image size, so it cannot be "
                             f"rescaled to {size[0]}x{size[1]}; give masks at the calibrated size")
        if tuple(size) == tuple(self.image_size):
            return self
        sx, sy = size[0] / self.image_size[0], size[1] / self.image_size[1]

        def scale(k: np.ndarray) -> np.ndarray:
            k = k.copy()
            k[0, 0] *= sx
            k[0, 1] *= sx
            k[1, 1] *= sy
            k[0, 2] = (k[0, 2] + 0.5) * sx - 0.5
            k[1, 2] = (k[1, 2] + 0.5) * sy - 0.5
            return k

        return StereoCalibration(scale(self.K1), self.D1, scale(self.K2), self.D2, self.R, self.T,
                                 (int(size[0]), int(size[1])), self.source)

    def to_dict(self) -> dict:
        d = {k: np.asarray(getattr(self, k)).tolist() for k in ("K1", "D1", "K2", "D2", "R", "T")}
        if self.image_size is not None:
            d["image_size"] = list(self.image_size)
        return d


# --------------------------------------------------------------------------------------------- reading


def read_stereo_calibration(path: str | Path, transpose_rotation: bool = False) -> StereoCalibration:
    """Read a SurgPose ``.ini`` or an OpenCV ``.yaml/.yml/.xml/.json`` stereo calibration.

    ``transpose_rotation``: the file's R is stored transposed (MATLAB's row-vector convention, ``p2 = p1 R + t``),
    so it is transposed on reading. On a near-parallel endoscope the two readings differ by twice the small
    angle between the cameras; a triangulation whose reprojection errors are all far above the detector's noise
    is the sign of the wrong one.
    Raises :class:`InputError` naming the file and the missing or malformed key.
    """
    calib = _read_any(Path(path))
    if transpose_rotation:
        return StereoCalibration(calib.K1, calib.D1, calib.K2, calib.D2, calib.R.T, calib.T, calib.image_size,
                                 calib.source)
    return calib


def _read_any(path: Path) -> StereoCalibration:
    if not path.is_file():
        raise InputError(f"{path}: no such calibration file")
    suffix = path.suffix.lower()
    if suffix == ".ini":
        return _read_ini(path)
    if suffix == ".json":
        try:
            data = json.loads(path.read_text(encoding="utf-8"))
        except json.JSONDecodeError as exc:
            raise InputError(f"{path}: not valid JSON ({exc.msg} at line {exc.lineno})") from None
        if isinstance(data, dict) and not _is_filestorage_json(data):
            return _from_mapping(data, str(path))
    if suffix in OPENCV_SUFFIXES:
        return _read_filestorage(path)
    raise InputError(f"{path}: unknown calibration format {suffix!r}; use .ini (SurgPose) or "
                     f"{', '.join(OPENCV_SUFFIXES)} (OpenCV)")


def _ini_float(cfg: configparser.ConfigParser, section: str, key: str, path: Path, default: float | None = None):
    if not cfg.has_section(section):
        raise InputError(f"{path}: missing section [{section}]")
    if not cfg.has_option(section, key):
        if default is not None:
            return default
        raise InputError(f"{path}: missing key {key} in [{section}]")
    raw = cfg.get(section, key)
    try:
        return float(raw)
    except ValueError:
        raise InputError(f"{path}: [{section}] {key} = {raw!r} is not a number") from None


def _read_ini(path: Path) -> StereoCalibration:
    cfg = configparser.ConfigParser()
    try:
        cfg.read_string(path.read_text(encoding="utf-8"), source=str(path))
    except configparser.Error as exc:
        raise InputError(f"{path}: not a readable INI file ({str(exc).splitlines()[0]})") from None

    def camera(section: str):
        f = lambda key, default=None: _ini_float(cfg, section, key, path, default)  # noqa: E731
        k = np.array([[f("fc_x"), 0.0, f("cc_x")], [0.0, f("fc_y"), f("cc_y")], [0.0, 0.0, 1.0]])
        dist = [f(f"kc_{i}") for i in range(5)]
        extra = [f(f"kc_{i}", 0.0) for i in range(5, 8)]
        if any(extra):
            dist += extra
        size = None
        if cfg.has_option(section, "res_x") and cfg.has_option(section, "res_y"):
            size = (int(round(f("res_x"))), int(round(f("res_y"))))
        return k, np.array(dist), size

    k1, d1, size1 = camera("StereoLeft")
    k2, d2, size2 = camera("StereoRight")
    r = np.array([_ini_float(cfg, "StereoRight", f"R_{i}", path) for i in range(9)]).reshape(3, 3)
    t = np.array([_ini_float(cfg, "StereoRight", f"T_{i}", path) for i in range(3)])
    if size1 is not None and size2 is not None and size1 != size2:
        raise InputError(f"{path}: left ({size1[0]}x{size1[1]}) and right ({size2[0]}x{size2[1]}) image sizes "
                         "differ; this reader expects one size for both")
    return StereoCalibration(k1, d1, k2, d2, r, t, size1 or size2, str(path))


def _is_filestorage_json(data: dict) -> bool:
    return any(isinstance(v, dict) and v.get("type_id") == "opencv-matrix" for v in data.values())


def _from_mapping(data: dict, source: str) -> StereoCalibration:
    values = {}
    for key, aliases in _KEY_ALIASES.items():
        found = next((a for a in aliases if a in data), None)
        if found is None:
            raise InputError(f"{source}: missing key {key} ({_KEY_MEANING[key]})")
        try:
            values[key] = np.array(data[found], dtype=np.float64)
        except (TypeError, ValueError):
            raise InputError(f"{source}: {key} is not a numeric matrix") from None
    return StereoCalibration(**values, image_size=_image_size(data, source), source=source)


def _image_size(data: dict, source: str) -> tuple[int, int] | None:
    if "image_size" in data and data["image_size"] is not None:
        size = np.asarray(data["image_size"], dtype=float).ravel()
        if size.size != 2:
            raise InputError(f"{source}: image_size must be [width, height]")
        return int(size[0]), int(size[1])
    if "image_width" in data and "image_height" in data:
        return int(data["image_width"]), int(data["image_height"])
    return None


def _read_filestorage(path: Path) -> StereoCalibration:
    import cv2

    try:
        fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ)
    except cv2.error as exc:
        raise InputError(f"{path}: OpenCV cannot parse this file ({str(exc).strip().splitlines()[-1]})") from None
    if not fs.isOpened():
        raise InputError(f"{path}: OpenCV cannot open this calibration file")
    try:
        data: dict = {}
        for key, aliases in _KEY_ALIASES.items():
            for alias in aliases:
                node = fs.getNode(alias)
                if not node.empty():
                    mat = node.mat()
                    if mat is None:
                        raise InputError(f"{path}: {alias} is not an OpenCV matrix (!!opencv-matrix)")
                    data[key] = mat
                    break
        for key in ("image_width", "image_height"):
            node = fs.getNode(key)
            if not node.empty():
                data[key] = node.real()
        node = fs.getNode("image_size")
        if not node.empty():
            mat = node.mat()
            data["image_size"] = mat if mat is not None else [node.at(i).real() for i in range(node.size())]
    finally:
        fs.release()
    return _from_mapping(data, str(path))


# --------------------------------------------------------------------------------------------- writing


def write_stereo_calibration(path: str | Path, calib: StereoCalibration) -> None:
    """Write ``calib`` atomically as SurgPose INI (``.ini``) or an OpenCV FileStorage file (other suffixes)."""
    path = Path(path)
    if path.suffix.lower() == ".ini":
        write_text_atomic(path, _ini_text(calib))
        return
    if path.suffix.lower() not in OPENCV_SUFFIXES:
        raise InputError(f"{path}: write .ini or one of {', '.join(OPENCV_SUFFIXES)}")
    import cv2

    with atomic_path(path) as tmp:
        fs = cv2.FileStorage(str(tmp), cv2.FILE_STORAGE_WRITE)
        for key in ("K1", "D1", "K2", "D2", "R", "T"):
            value = np.asarray(getattr(calib, key), dtype=np.float64)
            fs.write(key, value.reshape(-1, 1) if value.ndim == 1 else value)
        if calib.image_size is not None:
            fs.write("image_width", int(calib.image_size[0]))
            fs.write("image_height", int(calib.image_size[1]))
        fs.release()


def _ini_text(calib: StereoCalibration) -> str:
    lines = []
    for section, k, d in (("StereoLeft", calib.K1, calib.D1), ("StereoRight", calib.K2, calib.D2)):
        lines.append(f"[{section}]")
        if calib.image_size is not None:
            lines += [f"res_x = {calib.image_size[0]}", f"res_y = {calib.image_size[1]}"]
        lines += [f"fc_x = {float(k[0, 0])!r}", f"fc_y = {float(k[1, 1])!r}",
                  f"cc_x = {float(k[0, 2])!r}", f"cc_y = {float(k[1, 2])!r}"]
        coeffs = list(np.asarray(d, dtype=float)) + [0.0] * max(0, 8 - len(d))
        lines += [f"kc_{i} = {float(c)!r}" for i, c in enumerate(coeffs[:8])]
        if section == "StereoRight":
            lines += [f"R_{i} = {float(v)!r}" for i, v in enumerate(calib.R.ravel())]
            lines += [f"T_{i} = {float(v)!r}" for i, v in enumerate(calib.T)]
        lines.append("")
    return "\n".join(lines)
