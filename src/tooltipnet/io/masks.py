"""Part masks in the encodings of the field, read into (and written from) the project's part labels.

Every reader returns a ``(H, W) uint8`` array of :class:`tooltipnet.labels.Part` values. Encodings:

``indexed``   the project's own labels, 0 background, 1 shaft, 2 wrist, 3 gripper (grey or palette-mode PNG, .npy)
``endovis``   EndoVis 2017 part labels: 0 background, 10 shaft, 20 wrist, 30 claspers (= our gripper)
``colour``    RGB colour masks of the ToolTipNet authors and Instrument-Splatting: red gripper, green wrist,
              blue shaft, black background
``palette``   any user palette (:func:`parse_palette`): a small YAML file or a command-line string

``encoding="auto"`` picks the one encoding whose values match the mask exactly and stops with an
:class:`~tooltipnet.errors.InputError` naming the unexpected values (or colours) and how to declare them when none
does. A colour mask saved as JPEG has blended colours on every edge: for lossy files (and wherever a ``tolerance``
is given) each pixel snaps to the nearest palette colour within the tolerance, and the number of snapped pixels is
reported. :func:`read_mask_detailed` returns it in a :class:`MaskRead`; :func:`read_mask` returns the labels alone
and logs the count as a warning on the ``tooltipnet.io.masks`` logger.
"""

from __future__ import annotations

import logging
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Mapping, Sequence

import numpy as np
import yaml

from tooltipnet.errors import InputError, TooltipnetError
from tooltipnet.io.atomic import atomic_path, write_bytes_atomic
from tooltipnet.labels import INSTRUMENT_PART_NAMES, INSTRUMENT_PARTS, PART_COLOURS, Part

logger = logging.getLogger(__name__)

#: Suffixes of the files the readers take as masks when a folder is given (what PIL opens, and NumPy arrays).
MASK_SUFFIXES = (".png", ".npy", ".bmp", ".tif", ".tiff", ".jpg", ".jpeg", ".webp", ".gif")

ENCODINGS = ("auto", "indexed", "endovis", "colour", "palette")

#: Suffixes of files whose pixels a lossy codec has blended; they get nearest-colour snapping by default.
LOSSY_SUFFIXES = (".jpg", ".jpeg", ".jpe", ".jfif", ".webp")

#: Default snapping radius for lossy colour files, Euclidean RGB distance. Just past the midpoint between two of the
#: primaries (|red - green| / 2 = 180), so that the blended pixels on a red/green edge still snap, while colours far
#: from every palette entry (white, grey, a label colour nobody declared) are still reported as unexpected.
LOSSY_COLOUR_TOLERANCE = 190.0
#: The same for lossy grey files: half the spacing of EndoVis values, so 14 snaps to 10 but not to 20.
LOSSY_GREY_TOLERANCE = 4.9

_HOW_TO_DECLARE = (
    "declare the encoding with --mask-encoding indexed|endovis|colour, or give a palette "
    "(--palette 'shaft=0,0,255;wrist=0,255,0;gripper=255,0,0' or a YAML file {shaft: [r, g, b] or value, ...})"
)


@dataclass(frozen=True)
class Palette:
    """Which pixel values mean which part: ``entries[part]`` is a tuple of values, each an ``int`` (grey or index)
    or an ``(r, g, b)`` tuple. All values of one palette have the same number of channels (1 or 3).

    A palette may also say whose part each value is, for masks of several instruments in which every part of every
    instrument has its own value (SAM 2 prompted once per part and instrument): ``instruments`` names them, and
    ``owners`` maps a value to its instrument's id, 1 for the first name. Such a mask is read into part labels
    and an instance map (:func:`read_mask_instances`)."""

    entries: Mapping[Part, tuple]
    name: str = "palette"
    instruments: tuple[str, ...] = ()
    owners: Mapping = field(default_factory=dict)

    @property
    def channels(self) -> int:
        for values in self.entries.values():
            for v in values:
                return 3 if isinstance(v, tuple) else 1
        return 1

    def table(self) -> tuple[np.ndarray, np.ndarray]:
        """Values ``(M, C)`` float64 and the part of each ``(M,)`` uint8."""
        values, parts = [], []
        for part, vs in self.entries.items():
            for v in vs:
                values.append(v if isinstance(v, tuple) else (v,))
                parts.append(int(part))
        return np.asarray(values, dtype=np.float64), np.asarray(parts, dtype=np.uint8)

    def owner_table(self) -> np.ndarray:
        """The instrument id of each value of :meth:`table` ``(M,)`` int32, 0 where no instrument owns it."""
        return np.asarray([self.owners.get(v, 0) for vs in self.entries.values() for v in vs], dtype=np.int32)


INDEXED = Palette({p: (int(p),) for p in Part}, "indexed")
ENDOVIS = Palette({Part.BACKGROUND: (0,), Part.SHAFT: (10,), Part.WRIST: (20,), Part.GRIPPER: (30,)}, "endovis")
COLOUR = Palette({p: (tuple(rgb),) for p, rgb in PART_COLOURS.items()}, "colour")
_BUILTIN = {"indexed": INDEXED, "endovis": ENDOVIS, "colour": COLOUR}

_PART_NAMES = {
    "background": Part.BACKGROUND, "bg": Part.BACKGROUND,
    "shaft": Part.SHAFT,
    "wrist": Part.WRIST,
    "gripper": Part.GRIPPER, "claspers": Part.GRIPPER, "clasper": Part.GRIPPER, "jaws": Part.GRIPPER,
}


@dataclass
class MaskRead:
    """A decoded mask: ``labels`` (H, W) uint8 Part values, the encoding used, and how many pixels had to be
    snapped to the nearest palette value (non-zero only for lossy files or when a tolerance was given).
    ``instances`` (H, W) int32: whose part each pixel is, 0 for none, where the palette names instruments
    (:class:`Palette`); None otherwise."""

    labels: np.ndarray
    encoding: str
    snapped_pixels: int = 0
    source: str = "<array>"
    instances: np.ndarray | None = None


# ---------------------------------------------------------------------------------------------------- palettes


def _parse_value(raw, where: str):
    if isinstance(raw, bool):
        raise InputError(f"{where}: {raw!r} is not a pixel value")
    if isinstance(raw, (int, float)) and float(raw).is_integer():
        return int(raw)
    if isinstance(raw, (list, tuple)) and len(raw) == 3 and all(
        isinstance(c, (int, float)) and not isinstance(c, bool) and float(c).is_integer() for c in raw
    ):
        return tuple(int(c) for c in raw)
    raise InputError(f"{where}: {raw!r} is neither a value nor an [r, g, b] colour")


def _part_values(mapping: Mapping, where: str) -> dict[Part, tuple]:
    """``{part name: value | [r, g, b] | list of those}`` -> the values of each part named."""
    entries: dict[Part, tuple] = {}
    for key, raw in mapping.items():
        part = _PART_NAMES.get(str(key).strip().lower())
        if part is None:
            raise InputError(f"{where}: unknown part {key!r}; use shaft, wrist, gripper (and background)")
        try:
            values = (_parse_value(raw, where),)
        except InputError:
            if not isinstance(raw, (list, tuple)) or not raw:
                raise
            values = tuple(_parse_value(v, f"{where}: {key}") for v in raw)
        entries[part] = entries.get(part, ()) + values
    return entries


def _missing_parts(entries: Mapping[Part, tuple], where: str) -> None:
    missing = [p.name.lower() for p in (Part.SHAFT, Part.WRIST, Part.GRIPPER) if p not in entries]
    if missing:
        raise InputError(f"{where}: no value for {', '.join(missing)}")


def palette_from_mapping(mapping: Mapping, where: str = "palette") -> Palette:
    """``{part name: value | [r, g, b] | list of those}`` -> :class:`Palette`. Background defaults to 0 / black.

    A flat list of exactly three numbers is one colour; several values of a part are written as a list of values
    or of colours (``shaft: [[0, 0, 255], [0, 0, 200]]``). Masks of several instruments, each part of each with its
    own value, nest one such mapping per instrument under its name (``{psm1: {gripper: 1, wrist: 2, shaft: 3},
    psm3: {gripper: 4, wrist: 5, shaft: 6}}``; background stays at the top); the instruments' ids follow the
    order they are written in.
    """
    if not isinstance(mapping, Mapping) or not mapping:
        raise InputError(f"{where}: a palette is a mapping {{shaft: ..., wrist: ..., gripper: ...}}")
    nested = {str(k): v for k, v in mapping.items() if isinstance(v, Mapping)}
    instruments: tuple[str, ...] = ()
    owners: dict = {}
    if nested:
        flat = {k: v for k, v in mapping.items() if not isinstance(v, Mapping)}
        stray = [str(k) for k in flat if _PART_NAMES.get(str(k).strip().lower()) != Part.BACKGROUND]
        if stray:
            raise InputError(f"{where}: {', '.join(map(repr, stray))} must belong to an instrument, as the "
                             f"other parts do ({', '.join(nested)}), or be background")
        entries = _part_values(flat, where)
        for number, (name, parts) in enumerate(nested.items(), start=1):
            if name.strip().lower() in _PART_NAMES:
                raise InputError(f"{where}: {name!r} is a part, not an instrument; give each instrument a name of "
                                 f"its own (psm1, psm3)")
            own = _part_values(parts, f"{where}: {name}")
            if Part.BACKGROUND in own:
                raise InputError(f"{where}: {name}: background belongs to no instrument; give it at the top")
            _missing_parts(own, f"{where}: {name}")
            for part, values in own.items():
                for v in values:
                    if v in owners:
                        raise InputError(f"{where}: value {v} is given for both {instruments[owners[v] - 1]} and "
                                         f"{name}")
                    owners[v] = number
                entries[part] = entries.get(part, ()) + values
            instruments += (name,)
    else:
        entries = _part_values(mapping, where)
        _missing_parts(entries, where)
    kinds = {isinstance(v, tuple) for vs in entries.values() for v in vs}
    if len(kinds) > 1:
        raise InputError(f"{where}: mixes grey values and [r, g, b] colours")
    if Part.BACKGROUND not in entries:
        entries[Part.BACKGROUND] = ((0, 0, 0),) if kinds == {True} else (0,)
    seen: dict = {}
    for part, vs in entries.items():
        for v in vs:
            if v in seen and seen[v] != part:
                raise InputError(f"{where}: value {v} is given for both {seen[v].name.lower()} and {part.name.lower()}")
            seen[v] = part
    return Palette(entries, "palette", instruments, owners)


def optional_palette(spec: str | Path | Mapping | Palette | None, one_instrument: str | None = None
                     ) -> Palette | None:
    """:func:`parse_palette` of a ``--palette`` option that may be left out (None: the encoding decides).
    ``one_instrument``: the command that reads it, which answers for one instrument per mask; a palette naming
    several instruments is an error there."""
    palette = None if spec is None else parse_palette(spec)
    if one_instrument and palette is not None and len(palette.instruments) > 1:
        raise InputError(f"--palette names {len(palette.instruments)} instruments ({', '.join(palette.instruments)});"
                         f" {one_instrument} answers for one instrument per mask: run 'tooltipnet instruments' or "
                         f"'tooltipnet track' on these masks, or give one instrument's values")
    return palette


def parse_palette(spec: str | Path | Mapping | Palette) -> Palette:
    """A palette from a YAML file path, a command-line string or a mapping.

    Command-line form: ``"shaft=0,0,255;wrist=0,255,0;gripper=255,0,0"`` (colours) or ``"shaft=10;wrist=20;
    gripper=30"`` (grey values); several values of one part are separated by ``|`` (``shaft=0,0,255|0,0,200``).
    Several instruments: each part named with its instrument, ``"psm1.gripper=1;psm1.wrist=2;psm1.shaft=3;
    psm3.gripper=4;psm3.wrist=5;psm3.shaft=6"``. A built-in name (``indexed``, ``endovis``, ``colour``) is
    accepted too.
    """
    if isinstance(spec, Palette):
        return spec
    if isinstance(spec, Mapping):
        return palette_from_mapping(spec)
    text = str(spec).strip()
    if text.lower() in _BUILTIN:
        return _BUILTIN[text.lower()]
    path = Path(text)
    if path.suffix.lower() in (".yaml", ".yml", ".json") or path.is_file():
        try:
            doc = yaml.safe_load(path.read_text())
        except FileNotFoundError:
            raise InputError(f"{path}: no such palette file") from None
        except (OSError, UnicodeDecodeError, yaml.YAMLError) as exc:
            raise InputError(f"{path}: not a readable YAML palette ({str(exc).splitlines()[0]})") from None
        return palette_from_mapping(doc, str(path))
    mapping: dict[str, object] = {}
    for item in filter(None, (s.strip() for s in re.split(r"[;\s]+", text))):
        if "=" not in item:
            raise InputError(f"--palette: {item!r} is not PART=VALUE (e.g. gripper=255,0,0)")
        name, values = item.split("=", 1)
        owner = None
        if "." in name:  # INSTRUMENT.PART=VALUE
            owner, name = name.rsplit(".", 1)
            if not owner:
                raise InputError(f"--palette: {item!r}: name the instrument before the dot (psm1.gripper=1)")
        parsed = []
        for value in values.split("|"):
            try:
                numbers = [int(float(c)) for c in value.split(",")]
            except ValueError:
                raise InputError(f"--palette: {item!r}: {value!r} is not a number or r,g,b") from None
            if len(numbers) not in (1, 3):
                raise InputError(f"--palette: {item!r}: give one value or r,g,b")
            parsed.append(numbers[0] if len(numbers) == 1 else numbers)
        value = parsed if len(parsed) > 1 else parsed[0]
        if owner is None:
            mapping[name] = value
        else:
            parts = mapping.setdefault(owner, {})
            if not isinstance(parts, dict):
                raise InputError(f"--palette: {owner!r} is both a part and an instrument")
            parts[name] = value
    return palette_from_mapping(mapping, "--palette")


# ---------------------------------------------------------------------------------------------------- decoding


def _describe(values: np.ndarray, counts: np.ndarray, limit: int = 6) -> str:
    order = np.argsort(-counts)[:limit]
    parts = []
    for i in order:
        v = values[i]
        shown = str(int(v)) if np.ndim(v) == 0 else "(" + ", ".join(str(int(c)) for c in v) + ")"
        parts.append(f"{shown} x{int(counts[i])}")
    more = f" and {len(values) - limit} more" if len(values) > limit else ""
    return ", ".join(parts) + more


def _counts_of_small_values(flat: np.ndarray) -> np.ndarray | None:
    """How often each value 0..max occurs, for 8- and 16-bit masks (OpenCV's histogram for 8 bits, 5 times
    faster than ``np.bincount``, exact below 2^24 pixels); None for other dtypes."""
    import cv2

    if flat.dtype == np.uint8 and flat.size < 1 << 24:
        flat = np.ascontiguousarray(flat)
        rows = flat.reshape(-1, 1024) if flat.size % 1024 == 0 else flat.reshape(1, -1)  # long rows: 2.5x faster
        return cv2.calcHist([rows], [0], None, [256], [0, 256]).ravel().astype(np.int64)
    if flat.dtype.kind == "u" and flat.dtype.itemsize <= 2:
        return np.bincount(flat, minlength=1)
    return None


def _unique(pixels: np.ndarray) -> tuple[np.ndarray, np.ndarray, Callable[[np.ndarray], np.ndarray]]:
    """Distinct values ``(M, C)`` (ascending) of pixels ``(N, C)``, their counts, and ``per_pixel``, which spreads a
    table of one entry per distinct value over the pixels ``(N,)``. Counted, not sorted: ``np.unique`` with
    ``return_inverse`` sorts every pixel, which made reading a 640x512 mask cost 13 ms, as much as the int8
    network that answers it (``docs/benchmarks.md``, "Reading masks")."""
    if pixels.shape[1] == 1:
        flat = pixels[:, 0]
        counts = _counts_of_small_values(flat)
        if counts is not None:
            values = np.flatnonzero(counts)

            def per_value(table: np.ndarray) -> np.ndarray:
                full = np.zeros(counts.size, table.dtype)
                full[values] = table
                if flat.dtype == np.uint8 and table.dtype == np.uint8:
                    import cv2

                    return cv2.LUT(np.ascontiguousarray(flat).reshape(-1, 1), full).ravel()
                return full[flat]

            return values.astype(flat.dtype)[:, None], counts[values], per_value
        keys = flat
    else:
        # One key per colour: 24 bits for 8-bit channels (10 times faster to pack than 64), 48 for 16-bit ones.
        bits, key_type = (8, np.uint32) if pixels.dtype == np.uint8 else (16, np.int64)
        keys = ((pixels[:, 0].astype(key_type) << 2 * bits) | (pixels[:, 1].astype(key_type) << bits)
                | pixels[:, 2].astype(key_type))
    distinct = np.sort(np.unique(keys))  # a few values: the index of each pixel is a binary search among them
    inverse = np.searchsorted(distinct, keys)
    counts = np.bincount(inverse, minlength=distinct.size)
    if pixels.shape[1] == 1:
        values = distinct[:, None]
    else:
        wide, low = distinct.astype(np.int64), (1 << bits) - 1
        values = np.stack([(wide >> 2 * bits) & low, (wide >> bits) & low, wide & low], axis=1)
    return values, counts, lambda table: table[inverse]


def _apply_palette(image: np.ndarray, palette: Palette, tolerance: float, source: str,
                   distinct: tuple | None = None) -> MaskRead:
    """Map every pixel of ``image`` (H, W) or (H, W, C) to a part; values off the palette snap within
    ``tolerance`` or raise an InputError naming them. ``distinct``: :func:`_unique` of the image's pixels, where
    the caller has counted them already."""
    h, w = image.shape[:2]
    pixels = image.reshape(h * w, -1)
    if pixels.shape[1] != palette.channels:
        kind = "colour" if pixels.shape[1] == 3 else "single-channel"
        raise InputError(f"{source}: a {kind} mask does not fit a palette of "
                         f"{'colours' if palette.channels == 3 else 'grey values'}; {_HOW_TO_DECLARE}")
    values, counts, per_pixel = distinct if distinct is not None else _unique(pixels)
    table, parts = palette.table()
    dist = np.sqrt(((values[:, None, :].astype(np.float64) - table[None]) ** 2).sum(-1))  # (M, P)
    nearest = np.argmin(dist, axis=1)
    best = dist[np.arange(len(values)), nearest]
    unexpected = best > tolerance
    if unexpected.any():
        what = "colours" if pixels.shape[1] == 3 else "values"
        shown = values[unexpected] if pixels.shape[1] == 3 else values[unexpected, 0]
        tol = f" (none within {tolerance:g} of the {palette.name} palette)" if tolerance > 0 else ""
        raise InputError(f"{source}: unexpected {what} for the {palette.name} encoding{tol}: "
                         f"{_describe(shown, counts[unexpected])}; {_HOW_TO_DECLARE}")
    snapped = int(counts[best > 0].sum())
    labels = per_pixel(parts[nearest]).reshape(h, w)
    instances = per_pixel(palette.owner_table()[nearest]).reshape(h, w) if palette.instruments else None
    return MaskRead(labels.astype(np.uint8), palette.name, snapped, source, instances)


def _is_grey_colour(image: np.ndarray) -> bool:
    return image.ndim == 3 and bool((image[..., 0] == image[..., 1]).all() and (image[..., 1] == image[..., 2]).all())


def decode_mask(
    image: np.ndarray,
    encoding: str = "auto",
    palette: str | Path | Mapping | Palette | None = None,
    tolerance: float | None = None,
    lossy: bool = False,
    source: str = "<array>",
) -> MaskRead:
    """Decode a raw mask array ``(H, W)`` or ``(H, W, 3|4)`` (RGB order) into part labels.

    ``tolerance`` is the snapping radius (grey levels, or Euclidean RGB distance); ``None`` means exact matches
    only, or the lossy defaults when ``lossy`` is true.
    """
    image = np.asarray(image)
    if encoding not in ENCODINGS:
        raise InputError(f"{source}: unknown mask encoding {encoding!r}; choose one of {', '.join(ENCODINGS)}")
    if image.dtype == bool:
        raise InputError(f"{source}: a boolean mask has no part labels; {_HOW_TO_DECLARE}")
    if image.dtype.kind == "f":
        finite = np.isfinite(image).all()
        if not finite or not np.all(image == np.round(image)):
            raise InputError(f"{source}: a float mask must hold whole label values")
        image = image.astype(np.int64)
    elif image.dtype.kind not in "ui":
        raise InputError(f"{source}: mask array of dtype {image.dtype} is not a label map")
    if image.ndim == 3 and image.shape[2] == 4:
        image = image[..., :3]
    if image.ndim == 3 and image.shape[2] == 1:
        image = image[..., 0]
    if image.ndim == 3 and image.shape[2] == 3 and _is_grey_colour(image) and encoding != "colour" and (
        palette is None or parse_palette(palette).channels == 1
    ):
        image = image[..., 0]  # a grey mask stored as RGB (some tools always write three channels)
    if image.ndim not in (2, 3) or (image.ndim == 3 and image.shape[2] != 3) or min(image.shape[:2]) == 0:
        raise InputError(f"{source}: mask of shape {image.shape} is neither (H, W) labels nor (H, W, 3) colours")
    if (image < 0).any():
        raise InputError(f"{source}: negative values in mask")

    if palette is not None:
        chosen = parse_palette(palette)
        if encoding not in ("auto", "palette") and chosen.name != encoding:
            raise InputError(f"{source}: give either --mask-encoding {encoding} or a palette, not both")
    elif encoding == "palette":
        raise InputError(f"{source}: encoding 'palette' needs a palette (--palette)")
    elif encoding != "auto":
        chosen = _BUILTIN[encoding]
    else:
        chosen = None

    def tol_for(p: Palette) -> float:
        if tolerance is not None:
            return float(tolerance)
        if not lossy:
            return 0.0
        return LOSSY_COLOUR_TOLERANCE if p.channels == 3 else LOSSY_GREY_TOLERANCE

    if chosen is not None:
        return _apply_palette(image, chosen, tol_for(chosen), source)

    # Auto: colour masks are unambiguous by their channel count; grey values must fit one encoding exactly.
    # A lossy grey mask is not guessed: JPEG noise on 0..3 labels looks like noise on EndoVis levels.
    if image.ndim == 3:
        return _apply_palette(image, COLOUR, tol_for(COLOUR), source)
    distinct = _unique(image.reshape(-1, 1))  # counted once: to choose the encoding, then to apply it
    values, counts = distinct[0][:, 0], distinct[1]
    present = set(values.tolist())
    fits = [p for p in (INDEXED, ENDOVIS) if present <= {v for vs in p.entries.values() for v in vs}]
    if fits:
        return _apply_palette(image, fits[0], 0.0, source, distinct)
    # SAM 2 prompted once for the whole instrument writes such masks; the parts cannot be recovered from them.
    binary = (" (one object against the background, as a binary mask holds: the tips need the shaft, wrist and "
              "gripper apart; 'tooltipnet merge-parts' joins one binary mask per part)"
              if values.size == 2 and values[0] == 0 and values[1] not in (1, 2, 3) else "")
    raise InputError(
        f"{source}: cannot tell the mask encoding from its values {_describe(values, counts)}{binary} "
        f"(expected 0-3 for indexed labels or 0/10/20/30 for EndoVis parts); {_HOW_TO_DECLARE}"
    )


def _load_pixels(path: Path) -> np.ndarray:
    """Raw pixels of an image or .npy file: (H, W) values, palette indices, or (H, W, 3|4) RGB."""
    if path.suffix.lower() == ".npy":
        try:
            return np.load(path, allow_pickle=False)
        except FileNotFoundError:
            raise InputError(f"{path}: no such file") from None
        except (OSError, ValueError) as exc:
            raise InputError(f"{path}: not a readable .npy array ({exc})") from None
    # PIL rather than OpenCV: OpenCV expands a palette-mode PNG into colours, losing the label indices it holds.
    from PIL import Image, UnidentifiedImageError

    try:
        with Image.open(path) as img:
            img.load()
            if img.mode in ("P", "L", "I", "I;16", "I;16B", "I;16L", "RGB", "RGBA", "LA"):
                mode_img = img
            elif img.mode == "1":
                mode_img = img.convert("L")
            else:
                mode_img = img.convert("RGB")
            if mode_img.mode == "LA":
                mode_img = mode_img.getchannel(0)
            return np.array(mode_img)
    except FileNotFoundError:
        raise InputError(f"{path}: no such file") from None
    except IsADirectoryError:
        raise InputError(f"{path}: is a folder, not a mask file") from None
    except (UnidentifiedImageError, OSError, ValueError, SyntaxError) as exc:
        raise InputError(f"{path}: not a readable image ({exc})") from None


def read_mask_detailed(
    path_or_array: str | Path | np.ndarray,
    encoding: str = "auto",
    palette: str | Path | Mapping | Palette | None = None,
    tolerance: float | None = None,
) -> MaskRead:
    """Read a mask file (PNG, JPEG, any image PIL opens, or .npy) or array into a :class:`MaskRead`."""
    if isinstance(path_or_array, np.ndarray):
        return decode_mask(path_or_array, encoding, palette, tolerance, lossy=False)
    path = Path(path_or_array)
    pixels = _load_pixels(path)
    lossy = path.suffix.lower() in LOSSY_SUFFIXES
    if pixels.ndim == 2 and path.suffix.lower() == ".png" and palette is None and encoding in ("auto", "colour"):
        # A palette-mode PNG: its indices are the labels when they fit; else read the colours it shows.
        from PIL import Image

        with Image.open(path) as img:
            if img.mode == "P":
                try:
                    if encoding == "auto":
                        return decode_mask(pixels, "auto", None, tolerance, lossy, str(path))
                except InputError:
                    pass
                pixels = np.array(img.convert("RGB"))
    return decode_mask(pixels, encoding, palette, tolerance, lossy, str(path))


def read_mask(
    path_or_array: str | Path | np.ndarray,
    encoding: str = "auto",
    palette: str | Path | Mapping | Palette | None = None,
    tolerance: float | None = None,
) -> np.ndarray:
    """Read a mask into part labels ``(H, W) uint8``; see the module docstring for the encodings.

    Snapped pixels (lossy files) are reported as a warning on this module's logger; use
    :func:`read_mask_detailed` to get the count.
    """
    return read_mask_instances(path_or_array, encoding, palette, tolerance)[0]


def read_mask_instances(
    path_or_array: str | Path | np.ndarray,
    encoding: str = "auto",
    palette: str | Path | Mapping | Palette | None = None,
    tolerance: float | None = None,
) -> tuple[np.ndarray, np.ndarray | None]:
    """:func:`read_mask`, and the instance map ``(H, W) int32`` (0 for none) of a palette that names instruments
    (:class:`Palette`), else None."""
    result = read_mask_detailed(path_or_array, encoding, palette, tolerance)
    if result.snapped_pixels:
        logger.warning("%s: snapped %d pixels to the nearest %s colour", result.source, result.snapped_pixels,
                       result.encoding)
    return result.labels, result.instances


# ---------------------------------------------------------------------------------------------------- writing


def encode_mask(labels: np.ndarray, encoding: str | Palette = "indexed") -> np.ndarray:
    """Part labels (H, W) -> pixels in ``encoding``: (H, W) uint8 for grey encodings, (H, W, 3) for colours.
    A palette with several values for a part writes its first one."""
    labels = np.asarray(labels)
    if labels.ndim != 2:
        raise InputError(f"labels must be (H, W), got {labels.shape}")
    if labels.size and (labels.min() < 0 or labels.max() > max(Part)):
        raise InputError(f"labels hold values outside 0..{int(max(Part))}")
    palette = encoding if isinstance(encoding, Palette) else _BUILTIN.get(str(encoding))
    if palette is None:
        palette = parse_palette(encoding)
    lut = np.zeros((int(max(Part)) + 1, palette.channels), np.int64)
    for part, values in palette.entries.items():
        lut[int(part)] = values[0] if isinstance(values[0], tuple) else (values[0],)
    if lut.max() > 255:
        raise InputError(f"palette {palette.name} has values above 255; write it as .npy")
    out = lut[labels.astype(np.int64)].astype(np.uint8)
    return out[..., 0] if palette.channels == 1 else out


def write_mask(path: str | Path, labels: np.ndarray, encoding: str | Palette = "indexed") -> None:
    """Write part labels atomically: ``.npy`` keeps the labels; images (PNG, or JPEG for tests of lossy input)
    are encoded with ``encoding`` (``indexed``, ``endovis``, ``colour`` or a palette)."""
    path = Path(path)
    if path.suffix.lower() == ".npy":
        arr = np.asarray(labels).astype(np.uint8) if encoding == "indexed" else encode_mask(labels, encoding)
        with atomic_path(path) as tmp:
            np.save(tmp, arr)
        return
    pixels = encode_mask(labels, encoding)
    if path.suffix.lower() in ("", ".png"):
        write_bytes_atomic(path, encode_png(pixels))
        return
    from PIL import Image

    with atomic_path(path) as tmp:
        Image.fromarray(pixels).save(tmp)


def encode_png(pixels: np.ndarray) -> bytes:
    """A grey ``(H, W)`` or RGB ``(H, W, 3)`` uint8 image -> PNG bytes, encoded for label maps: no row filter and
    zlib's run-length strategy, since a mask is long runs of one value. That is both the fastest encoding (about
    1 ms at 640x512, 3x faster than the default filters) and the smallest (about 1 KiB)."""
    import cv2

    pixels = np.ascontiguousarray(pixels, dtype=np.uint8)
    if pixels.ndim == 3:
        pixels = np.ascontiguousarray(pixels[..., ::-1])  # OpenCV writes BGR
    ok, buf = cv2.imencode(".png", pixels, [cv2.IMWRITE_PNG_COMPRESSION, 1, cv2.IMWRITE_PNG_STRATEGY,
                                            cv2.IMWRITE_PNG_STRATEGY_RLE, cv2.IMWRITE_PNG_FILTER,
                                            cv2.IMWRITE_PNG_FILTER_NONE])
    if not ok:
        raise TooltipnetError(f"PNG encoding of a {pixels.shape} image failed")
    return buf.tobytes()


# ------------------------------------------------------------------------------------------------ instance maps


def read_instance_map(path_or_array: str | Path | np.ndarray) -> np.ndarray:
    """Read an instance map: which instrument each pixel belongs to, ``(H, W) int32``, 0 for none.

    The instruments of a frame told apart by whoever made the masks (SAM 2 prompted once per instrument, an
    instance-segmentation network, EndoVis instance masks). Accepted: a grey or palette-mode PNG (or any image PIL
    opens losslessly), 16-bit included, whose values are the ids; an RGB image whose black is "none" and whose
    other colours are numbered 1..K in the order of their packed value ``R * 65536 + G * 256 + B`` (so one colour
    keeps its id in every frame only if the frame's set of colours stays the same: prefer grey ids for video);
    a ``.npy`` array of non-negative integers. Lossy files (JPEG, WebP) are refused: their edges blend two ids
    into a third."""
    if isinstance(path_or_array, np.ndarray):
        pixels, source = path_or_array, "instance map"
    else:
        path = Path(path_or_array)
        source = str(path)
        if path.suffix.lower() in LOSSY_SUFFIXES:
            raise InputError(f"{source}: a lossy image blends instance ids at every edge; save it as PNG")
        pixels = _load_pixels(path)
    pixels = np.asarray(pixels)
    if pixels.ndim == 3 and pixels.shape[2] == 4:
        pixels = pixels[..., :3]
    if pixels.ndim == 3 and pixels.shape[2] == 3:
        if (pixels[..., 0] == pixels[..., 1]).all() and (pixels[..., 1] == pixels[..., 2]).all():
            pixels = pixels[..., 0]
        else:
            packed = (pixels[..., 0].astype(np.int64) << 16) | (pixels[..., 1].astype(np.int64) << 8) \
                | pixels[..., 2].astype(np.int64)
            values, ids = np.unique(packed, return_inverse=True)
            ids = ids.reshape(packed.shape)
            if values[0] != 0:
                ids = ids + 1  # no black pixel: every colour is an instrument
            return ids.astype(np.int32)
    if pixels.ndim != 2:
        raise InputError(f"{source}: an instance map must be (H, W) ids or an RGB image, got shape {pixels.shape}")
    if pixels.dtype.kind == "f":
        if not np.isfinite(pixels).all() or (pixels != np.round(pixels)).any():
            raise InputError(f"{source}: instance ids must be whole numbers")
    elif pixels.dtype.kind not in "iub":
        raise InputError(f"{source}: instance ids must be integers, got {pixels.dtype}")
    if pixels.size and (pixels.min() < 0 or pixels.max() > np.iinfo(np.int32).max):
        raise InputError(f"{source}: instance ids must lie in 0..{np.iinfo(np.int32).max}")
    return pixels.astype(np.int32)


def write_instance_map(path: str | Path, instance_map: np.ndarray) -> None:
    """Write an instance map atomically as the grey PNG :func:`read_instance_map` reads back: 8-bit where every id
    is below 256, else 16-bit (ids up to 65535)."""
    ids = np.asarray(instance_map)
    if ids.ndim != 2 or ids.dtype.kind not in "iub":
        raise InputError(f"{path}: an instance map is (H, W) integer ids, got {ids.dtype} of shape {ids.shape}")
    if ids.size and (ids.min() < 0 or ids.max() > 65535):
        raise InputError(f"{path}: instance ids must lie in 0..65535 to be written as PNG; write a .npy")
    from PIL import Image

    pixels = ids.astype(np.uint8 if not ids.size or ids.max() < 256 else np.uint16)
    with atomic_path(path) as tmp:
        Image.fromarray(pixels).save(tmp, format="PNG")


# ---------------------------------------------------------------------------------------------------- one file per part

#: Which part keeps a pixel that several per-part masks claim, first to last. Per-object masks (SAM 2 prompted once
#: per part) overlap along the borders between parts. Measured, the order hardly matters (all six orders within
#: 0.008 of accuracy on masks whose parts overlap by 4-8 px; docs/bench-realistic.md, "One mask file per part"); the
#: gripper comes first so that its outline, which places the tips, stays whole.
PART_PRIORITY: tuple[Part, ...] = (Part.GRIPPER, Part.WRIST, Part.SHAFT)


@dataclass(frozen=True)
class MergedParts:
    """Part labels merged from one binary mask per part: ``labels`` (H, W) uint8, the pixels claimed by more than
    one part (``overlap_px``, given to the first of ``PART_PRIORITY``) and the parts without a mask or pixel."""

    labels: np.ndarray
    overlap_px: int
    missing: tuple[Part, ...]


def read_binary_mask(path_or_array: str | Path | np.ndarray, source: str | None = None) -> np.ndarray:
    """One object's mask as ``(H, W) bool``: non-zero pixels (any channel) are the object. A lossy file (JPEG)
    counts pixels at half the dtype's range or more, so that compression noise round a 0/255 mask stays out."""
    if isinstance(path_or_array, np.ndarray):
        pixels, lossy, where = path_or_array, False, source or "<array>"
    else:
        path = Path(path_or_array)
        pixels, lossy, where = _load_pixels(path), path.suffix.lower() in LOSSY_SUFFIXES, source or str(path)
    pixels = np.asarray(pixels)
    if pixels.ndim == 3:
        pixels = pixels[..., :3].max(axis=2) if pixels.shape[2] in (3, 4) else pixels[..., 0]
    if pixels.ndim != 2 or min(pixels.shape) == 0:
        raise InputError(f"{where}: mask of shape {pixels.shape} is not a (H, W) binary mask")
    if pixels.dtype == bool:
        return pixels
    if pixels.dtype.kind not in "uif":
        raise InputError(f"{where}: mask array of dtype {pixels.dtype} is not a binary mask")
    if lossy:
        return pixels >= (np.iinfo(pixels.dtype).max + 1) // 2 if pixels.dtype.kind in "ui" else pixels >= 0.5
    return pixels != 0


def merge_part_masks(parts: Mapping[Part | str, str | Path | np.ndarray | None], source: str = "<parts>",
                     priority: Sequence[Part] = PART_PRIORITY) -> MergedParts:
    """Part labels from one binary mask per part (``{"shaft": file or array, "wrist": ..., "gripper": ...}``;
    None or a part left out: not in view). Every mask must have the same size; a pixel that several claim goes
    to the first of ``priority`` (:data:`PART_PRIORITY`)."""
    if sorted(priority) != sorted(INSTRUMENT_PARTS):
        raise InputError(f"{source}: the priority must name shaft, wrist and gripper once each")
    by_part: dict[Part, np.ndarray] = {}
    for name, mask in parts.items():
        try:
            part = name if isinstance(name, Part) else Part[str(name).upper()]
        except KeyError:
            raise InputError(f"{source}: unknown part {name!r}; the parts are shaft, wrist and gripper") from None
        if part == Part.BACKGROUND:
            raise InputError(f"{source}: background is not a part; give shaft, wrist and gripper masks")
        if mask is not None:
            by_part[part] = read_binary_mask(mask, f"{source} ({part.name.lower()})" if isinstance(mask, np.ndarray)
                                             else None)
    if not by_part:
        raise InputError(f"{source}: no part mask given")
    shapes = {part: m.shape for part, m in by_part.items()}
    if len(set(shapes.values())) > 1:
        raise InputError(f"{source}: the part masks differ in size: "
                         + ", ".join(f"{p.name.lower()} {s[1]}x{s[0]}" for p, s in shapes.items()))
    shape = next(iter(shapes.values()))
    labels = np.zeros(shape, np.uint8)
    claims = np.zeros(shape, np.uint8)
    for part in reversed(priority):  # the first part of the priority writes last
        if part in by_part:
            labels[by_part[part]] = part
            claims += by_part[part]
    missing = tuple(p for p in INSTRUMENT_PARTS if p not in by_part or not by_part[p].any())
    return MergedParts(labels, int((claims > 1).sum()), missing)


@dataclass
class MergeSummary:
    """What :func:`merge_part_folders` wrote: the mask files, the pixels that several parts claimed, and per part
    the frames without a file for it (taken as that part not in view)."""

    written: list[Path]
    overlap_px: int
    without_file: dict[str, int]
    without_gripper: int


def merge_part_folders(parts: Mapping[str, str | Path], out: str | Path, encoding: str | Palette = "indexed",
                       progress: bool = False) -> MergeSummary:
    """One folder (or file) of binary masks per part -> one part-label mask per frame in ``out`` (PNG, in
    ``encoding``). Frames meet across the folders by file name without extension or leading zeros
    (:func:`tooltipnet.io.keypoints.frame_key`); a frame without a file in one part's folder has that part not in
    view. Where the folders share no file name (``0001_shaft.png`` beside ``0001_gripper.png``), frames meet by
    the last number in each name, and the merged masks are named by it (``000001.png``). The sizes of every
    frame's files are checked before anything is written."""
    from tooltipnet.io.keypoints import frame_key, frame_number

    unknown = [part for part in parts if part not in INSTRUMENT_PART_NAMES]
    if unknown:
        raise InputError(f"unknown part {unknown[0]!r}; the parts are shaft, wrist and gripper")
    listed = {part: collect_mask_files([where]) for part, where in parts.items()}
    keys = {part: [frame_key(f.name) for f in found] for part, found in listed.items()}
    by_number = len(keys) > 1 and not set.intersection(*(set(k) for k in keys.values()))
    if by_number:
        numbers = {part: [frame_number(f.name) for f in found] for part, found in listed.items()}
        if any(None in n or len(set(n)) < len(n) for n in numbers.values()):
            raise InputError("the part folders share no file name, and not every name holds a number of its own "
                             "to pair them by; name each frame's files alike in every folder")
        keys = {part: [f"{n:06d}" for n in found] for part, found in numbers.items()}
    files: dict[str, dict[str, Path]] = {}
    names: dict[str, str] = {}
    for part, found in listed.items():
        for f, key in zip(found, keys[part]):
            if part in files.setdefault(key, {}):
                raise InputError(f"{parts[part]}: {files[key][part].name} and {f.name} are the same frame {key!r}")
            files[key][part] = f
            names.setdefault(key, key if by_number else f.stem)
    if not files:
        raise InputError("no part masks given")
    out = check_output_folder(out, [f for found in listed.values() for f in found],
                              "holds part masks; write the merged ones to another folder")
    order = sorted(files, key=lambda k: (len(k), k))
    for key in order:  # sizes from the file headers first: a frame whose parts differ stops the run before a write
        sizes = {part: _pixel_size(f) for part, f in files[key].items()}
        if len(set(sizes.values())) > 1:
            raise InputError(f"frame {names[key]}: the part masks differ in size: "
                             + ", ".join(f"{part} {w}x{h} ({files[key][part]})" for part, (w, h) in sizes.items()))
    from tqdm import tqdm

    out.mkdir(parents=True, exist_ok=True)
    written, overlap, without_gripper = [], 0, 0
    without = {part: 0 for part in parts}
    for key in tqdm(order, desc="merge", unit="frame", disable=not progress):
        given = files[key]
        for part in parts:
            without[part] += part not in given
        result = merge_part_masks(dict(given), source=f"frame {names[key]}")
        overlap += result.overlap_px
        without_gripper += Part.GRIPPER in result.missing
        written.append(out / f"{names[key]}.png")
        write_mask(written[-1], result.labels, encoding)
    return MergeSummary(written, overlap, without, without_gripper)


def check_output_folder(out: str | Path, sources: Sequence[Path], clash: str) -> Path:
    """``out`` as a folder to write masks into, named after the files they come from: an :class:`InputError`
    where it is a file, or where it holds one of ``sources``, which would be overwritten (``clash`` says so)."""
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise InputError(f"--out {out}: is a file, not a folder")
    if any(out.resolve() == Path(f).parent.resolve() for f in sources):
        raise InputError(f"--out {out}: {clash}")
    return out


def _pixel_size(path: Path) -> tuple[int, int]:
    """(W, H) of a mask file from its header, without decoding its pixels."""
    if path.suffix.lower() == ".npy":
        try:
            shape = np.load(path, mmap_mode="r", allow_pickle=False).shape
        except (OSError, ValueError) as exc:
            raise InputError(f"{path}: not a readable .npy array ({exc})") from None
        if len(shape) < 2:
            raise InputError(f"{path}: array of shape {shape} is not a mask")
        return int(shape[1]), int(shape[0])
    from PIL import Image, UnidentifiedImageError

    try:
        with Image.open(path) as img:
            return img.size
    except (UnidentifiedImageError, OSError, ValueError, SyntaxError) as exc:
        raise InputError(f"{path}: not a readable image ({exc})") from None


# --------------------------------------------------------------------------------------------- masks read the wrong way

#: Share of the masks (those with a shaft and a gripper) that must look swapped before a command warns.
SWAPPED_SHARE = 0.25


def looks_like_swapped_parts(labels: np.ndarray) -> bool | None:
    """Whether the shaft and gripper labels of a mask look swapped (None: it lacks one of them, so it cannot
    tell): the gripper reaches the image border and is larger than the shaft, which does not. The shaft enters
    the view from outside it, so the rule fires on 3 of 9,391 simulated and flawed masks as they are and on 76 % of
    the same masks swapped, as SAM 2 ids prompted gripper first read as indexed labels (docs/bench-realistic.md,
    "SAM 2 object ids"). 0.5 ms a 640x512 mask."""
    labels = np.asarray(labels)
    gripper, shaft = labels == Part.GRIPPER, labels == Part.SHAFT
    g, s = int(gripper.sum()), int(shaft.sum())
    if not g or not s:
        return None
    if g <= s:
        return False

    def on_border(mask: np.ndarray) -> bool:
        return bool(mask[0].any() or mask[-1].any() or mask[:, 0].any() or mask[:, -1].any())

    return on_border(gripper) and not on_border(shaft)


class SwappedPartsCheck:
    """The masks of one run whose shaft and gripper look swapped (:func:`looks_like_swapped_parts`), for one
    warning at its end: ``add`` each mask, then ``warning()``."""

    def __init__(self) -> None:
        self.flagged: list[str] = []
        self.checked = 0  # masks with a shaft and a gripper, which the rule can judge

    def add(self, name: str, labels: np.ndarray) -> None:
        verdict = looks_like_swapped_parts(labels)
        self.checked += verdict is not None
        if verdict:
            self.flagged.append(name)

    def warning(self) -> str | None:
        """One line where a share :data:`SWAPPED_SHARE` of the judged masks or more look swapped; else None."""
        if not self.flagged or len(self.flagged) < SWAPPED_SHARE * self.checked:
            return None
        shown = ", ".join(self.flagged[:3]) + (", ..." if len(self.flagged) > 3 else "")
        return (f"{len(self.flagged)} of {self.checked} masks look as if their shaft and gripper labels were swapped "
                f"({shown}): the gripper reaches the image border and the shaft does not. SAM 2 object ids in "
                "prompt order? Say which id is which part: --palette 'gripper=1;wrist=2;shaft=3'")


def collect_mask_files(inputs: Sequence[str | Path]) -> list[Path]:
    """Files as given, folders expanded to their mask files (sorted); an error names what is missing."""
    files: list[Path] = []
    for item in inputs:
        p = Path(item)
        if p.is_dir():
            found = sorted(f for f in p.iterdir() if f.is_file() and f.suffix.lower() in MASK_SUFFIXES
                           and not f.name.startswith("."))
            if not found:
                raise InputError(f"{p}: folder holds no mask files ({', '.join(MASK_SUFFIXES)})")
            files += found
        elif p.is_file():
            files.append(p)
        else:
            raise InputError(f"{p}: no such mask file or folder")
    return files


def instance_map_path(instances: str | Path, mask: str | Path) -> Path:
    """The instance map of ``mask``: ``instances`` itself if it is a file, else the file in that folder with the
    mask's name, or with its stem and another suffix (a ``0001.png`` mask beside a ``0001.npy`` map)."""
    instances, mask = Path(instances), Path(mask)
    if instances.is_file():
        return instances
    if not instances.is_dir():
        raise InputError(f"instance maps {instances}: no such file or folder")
    same = instances / mask.name
    if same.is_file():
        return same
    others = sorted(p for p in instances.glob(f"{mask.stem}.*") if p.is_file())
    if len(others) == 1:
        return others[0]
    if not others:
        raise InputError(f"instance maps {instances}: no instance map for {mask.name} (looked for {mask.stem}.*)")
    raise InputError(f"instance maps {instances}: {len(others)} files could be the map of {mask.name}: "
                     + ", ".join(p.name for p in others))


__all__: Sequence[str] = (
    "MaskRead", "Palette", "INDEXED", "ENDOVIS", "COLOUR", "ENCODINGS", "parse_palette", "palette_from_mapping",
    "decode_mask", "read_mask", "read_mask_detailed", "encode_mask", "write_mask", "read_instance_map",
    "write_instance_map", "instance_map_path", "collect_mask_files", "MASK_SUFFIXES", "PART_PRIORITY",
    "MergedParts", "read_binary_mask", "merge_part_masks", "MergeSummary", "merge_part_folders",
    "looks_like_swapped_parts", "SwappedPartsCheck", "check_output_folder",
)
