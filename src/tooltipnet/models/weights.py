"""Reading and writing weight files: safetensors for everything users download (no pickle), ``.pth``/``.ckpt``
only as an input, read with ``weights_only=True``."""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

from tooltipnet.errors import InputError

if TYPE_CHECKING:
    import torch

#: The file names of an exported model folder (weights, and the JSON config beside them). Torch-free here, so the
#: confidence calibration (:mod:`tooltipnet.eval.calibration`) can name a folder's files without importing torch.
WEIGHTS_NAME = "model.safetensors"
CONFIG_NAME = "model.json"
#: The exported ONNX pipelines beside them: float32, and int8 (``tooltipnet export --onnx --int8``).
ONNX_NAME = "model.onnx"
INT8_ONNX_NAME = "model.int8.onnx"


def read_state_dict(path: str | Path) -> dict[str, torch.Tensor]:
    """A flat ``{name: tensor}`` from ``.safetensors``, ``.pth``/``.pt`` or a Lightning ``.ckpt`` (its
    ``state_dict``). Raises :class:`InputError` naming the file if it is missing, truncated or not weights."""
    import torch

    path = Path(path)
    if not path.is_file():
        raise InputError(f"{path}: no such weights file")
    try:
        if path.suffix == ".safetensors":
            from safetensors.torch import load_file

            return load_file(str(path))
        obj = torch.load(str(path), map_location="cpu", weights_only=True)
    except Exception as exc:  # safetensors and torch raise many types for a damaged file
        raise InputError(f"{path}: not a readable weights file (truncated or corrupt?): "
                         f"{type(exc).__name__}: {str(exc).splitlines()[0] if str(exc) else ''}"[:300]) from None
    if isinstance(obj, dict) and "state_dict" in obj and isinstance(obj["state_dict"], dict):
        obj = obj["state_dict"]
    if not isinstance(obj, dict) or not all(isinstance(v, torch.Tensor) for v in obj.values()):
        raise InputError(f"{path}: holds no state dict of tensors")
    return obj


def weights_fingerprint(net: torch.nn.Module) -> str:
    """A short hash of a network's parameters and buffers (names, shapes, float32 values): stamped into exported
    ONNX files so that a pipeline is never run beside weights it was not exported from."""
    import hashlib

    import numpy as np

    digest = hashlib.sha256()
    for name, tensor in sorted(net.state_dict().items()):
        values = tensor.detach().cpu().float().contiguous().numpy() if tensor.is_floating_point() else \
            tensor.detach().cpu().contiguous().numpy()
        digest.update(name.encode() + str(tuple(values.shape)).encode())
        digest.update(np.ascontiguousarray(values).tobytes())
    return digest.hexdigest()[:16]
