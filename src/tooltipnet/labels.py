"""The part labels: the one place that says which integer means which part of the instrument.

Every mask inside the project is a 2D ``uint8`` array of these labels. Readers translate other encodings
(EndoVis, colour PNGs, user palettes) into them; nothing else in the project may hard-code a label value.
"""

from __future__ import annotations

from enum import IntEnum

import numpy as np


class Part(IntEnum):
    BACKGROUND = 0
    SHAFT = 1
    WRIST = 2
    GRIPPER = 3  # both jaws, as the paper's masks have them


#: Labels that belong to an instrument (everything but background).
INSTRUMENT_PARTS: tuple[Part, ...] = (Part.SHAFT, Part.WRIST, Part.GRIPPER)

#: The instrument parts by their names as users write them: shaft, wrist, gripper.
INSTRUMENT_PART_NAMES: dict[str, Part] = {part.name.lower(): part for part in INSTRUMENT_PARTS}

#: Number of distinct labels, background included.
NUM_LABELS = len(Part)


class Jaw(IntEnum):
    """Jaw identity, kept by the simulator as extra information (a mask has one gripper label for both)."""

    NONE = 0
    JAW1 = 1  # turns by +q4/2 about the yaw pin
    JAW2 = 2  # turns by -q4/2


#: Display colours (RGB) used by every picture the project draws. Red gripper, green wrist, blue shaft follows
#: the colour masks of the ToolTipNet authors and Instrument-Splatting, so pictures read the same as theirs.
PART_COLOURS: dict[Part, tuple[int, int, int]] = {
    Part.BACKGROUND: (0, 0, 0),
    Part.SHAFT: (0, 0, 255),
    Part.WRIST: (0, 255, 0),
    Part.GRIPPER: (255, 0, 0),
}

#: Colours used for the two tips in overlays (true: white/yellow; predicted: cyan/magenta).
TIP_COLOURS_TRUE = ((255, 255, 255), (255, 255, 0))
TIP_COLOURS_PRED = ((0, 255, 255), (255, 0, 255))


def colourize(labels: np.ndarray) -> np.ndarray:
    """Label map (H, W) -> RGB image (H, W, 3) in the project's part colours."""
    lut = np.zeros((256, 3), np.uint8)
    for part, rgb in PART_COLOURS.items():
        lut[int(part)] = rgb
    return lut[np.asarray(labels, dtype=np.uint8)]


def one_hot(labels: np.ndarray) -> np.ndarray:
    """Label map (H, W) -> float32 channels (3, H, W): shaft, wrist, gripper."""
    labels = np.asarray(labels)
    # Compared straight into the float32 channels, without a bool map per part to convert: 0.63 against 0.79 ms
    # for the 256x256 frames of the sample masks (AVX2 CPU, one run).
    channels = np.empty((len(INSTRUMENT_PARTS),) + labels.shape, np.float32)
    for channel, part in zip(channels, INSTRUMENT_PARTS):
        np.equal(labels, int(part), out=channel, casting="unsafe")
    return channels
