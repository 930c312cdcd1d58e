"""Export a trained model for users: safetensors weights + JSON config (no pickle), and ONNX (float32 or int8).

The ONNX graph is the whole pipeline, coarse network and refiner: input ``parts`` ``(B, 3, H, W)`` float32, the
one-hot shaft/wrist/gripper channels at the model's frame size (``model.json`` gives it; resize other masks by area
first, as :meth:`TipDetector.parts_tensor` does, or, for ``model.frame: gripper``, warp them into the gripper frame
of :mod:`tooltipnet.models.gripper_frame`: :meth:`TipDetector.frame_parts`), outputs ``tips`` ``(B, 2, 2)`` (frame
pixels, project convention), ``confidence`` ``(B, 2)`` and ``coarse`` ``(B, 2, 2)``. The batch axis is dynamic.

The int8 graph (:func:`export_onnx_int8`) is onnxruntime's static QDQ quantisation of the convolutions, calibrated
on a few dozen masks; everything after the last convolution (soft-argmax decoding, the crops) stays float32. It
runs about twice as fast on CPUs with VNNI/AMX int8 units; docs/benchmarks.md has its accuracy next to float32's.
"""

from __future__ import annotations

import json
import tempfile
import warnings
from pathlib import Path
from typing import Sequence

import numpy as np
import torch

from tooltipnet.errors import InputError
from tooltipnet.io.atomic import atomic_path, write_text_atomic
from tooltipnet.models.detector import WEIGHTS_NAME, TipDetector, check_labels, no_answer_status
from tooltipnet.models.weights import CONFIG_NAME, INT8_ONNX_NAME, ONNX_NAME

__all__ = ["FORMAT_VERSION", "INT8_ONNX_NAME", "ONNX_NAME", "ONNX_OPSET", "OnnxTipModel", "export_onnx",
           "export_onnx_int8", "export_weights", "float_convolutions", "onnx_fingerprint"]

FORMAT_VERSION = 1
ONNX_OPSET = 17
#: ONNX metadata key holding :func:`tooltipnet.models.weights.weights_fingerprint` of the exporting weights.
FINGERPRINT_KEY = "tooltipnet_weights"


def _stamp(path: Path, detector: TipDetector) -> None:
    import onnx

    from tooltipnet.models.weights import weights_fingerprint

    model = onnx.load(str(path))
    del model.metadata_props[:]
    entry = model.metadata_props.add()
    entry.key, entry.value = FINGERPRINT_KEY, weights_fingerprint(detector.original_net)
    onnx.save(model, str(path))


def onnx_fingerprint(path: str | Path) -> str | None:
    """The weights fingerprint an exported ONNX file carries (None for a file this project did not write)."""
    import onnx

    try:
        model = onnx.load(str(path), load_external_data=False)
    except Exception:  # a damaged file; OnnxTipModel says so when it is opened
        return None
    return next((p.value for p in model.metadata_props if p.key == FINGERPRINT_KEY), None)


def export_weights(detector: TipDetector, out_dir: str | Path, meta: dict | None = None) -> Path:
    """Write ``out_dir/model.safetensors`` and ``out_dir/model.json`` (and the detector's confidence calibration,
    ``model.calibration.json``, when it has one, with the other kinds that lay beside its weights); returns the
    weights path."""
    from safetensors.torch import save_file

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    state = {k: v.detach().contiguous().clone() for k, v in detector.original_net.state_dict().items()}
    weights = out_dir / WEIGHTS_NAME
    with atomic_path(weights) as tmp:
        save_file(state, str(tmp))
    doc = {
        "format_version": FORMAT_VERSION,
        "model": detector.config.to_dict(),
        "input": ("one-hot parts (shaft, wrist, gripper) at frame_size (W, H); tooltipnet.labels"
                  + ("; in the gripper frame, tooltipnet.models.gripper_frame" if detector.config.frame == "gripper"
                     else "")),
        "pixel_convention": "x right, y down; origin at the centre of the top-left pixel (tooltipnet.coords)",
        "meta": {**detector.meta, **(meta or {})},
    }
    doc["meta"].pop("calibration", None)  # a path on the exporting machine; the file itself travels below
    write_text_atomic(out_dir / CONFIG_NAME, json.dumps(doc, indent=1, default=str))
    from tooltipnet.eval.calibration import DEFAULT_CALIBRATION, calibration_path

    written = set()
    if detector.calibration is not None:
        kind = detector.calibration_kind or DEFAULT_CALIBRATION  # one's own calibration: the export's default
        detector.calibration.save(calibration_path(weights, kind))
        written.add(kind)
    for kind, source in detector.calibration_files.items():
        target = calibration_path(weights, kind)
        if kind not in written and source.resolve() != target.resolve():
            write_text_atomic(target, source.read_text())
    return weights


class _OnnxPipeline(torch.nn.Module):
    def __init__(self, detector: TipDetector):
        super().__init__()
        self.net = detector.net

    def forward(self, parts: torch.Tensor):
        out = self.net(parts)
        conf = out["confidence"]
        if "refine_heatmaps" in out:
            conf = torch.sqrt(conf * out["refine_heatmaps"].flatten(2).amax(-1).clamp(0, 1))
        return out["tips"], conf, out["coarse"]


def export_onnx(detector: TipDetector, path: str | Path) -> Path:
    """Write the whole coarse + refine pipeline as ONNX (opset 17) and check it loads in onnxruntime."""
    import onnx

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    w, h = detector.config.frame_size
    model = _OnnxPipeline(detector).eval().to(memory_format=torch.contiguous_format)
    dummy = torch.zeros(1, 3, h, w, device=detector.device)  # a detector moved to a GPU exports from there
    dummy[:, 2, h // 2 - 8: h // 2 + 8, w // 2 - 4: w // 2 + 4] = 1.0
    # The TorchScript exporter (dynamo=False), deprecated since torch 2.9 but working in the pinned 2.14.1. The
    # torch.export one exports this pipeline too (outputs within 2e-5 px of PyTorch's, checked in session 19), but
    # only at opset 18, and it names nodes node_conv2d_N where float_convolutions reads module paths.
    # The tracer warns that the neck's test of each branch's shape against the fused size becomes a constant. So it
    # should: only the batch axis is dynamic, and onnxruntime refuses any other height or width, so the constant
    # holds for every input the file accepts. Left in, the warning told every user the export might be wrong.
    with atomic_path(path) as tmp, torch.inference_mode(), warnings.catch_warnings():
        warnings.filterwarnings("ignore", message="Converting a tensor to a Python boolean",
                                category=torch.jit.TracerWarning)
        # The deprecation of the exporter chosen above, and of its logging helper: the choice is made, and said.
        warnings.filterwarnings("ignore", message="You are using the legacy TorchScript-based ONNX export",
                                category=DeprecationWarning)
        warnings.filterwarnings("ignore", message="The feature will be removed", category=DeprecationWarning,
                                module=r"torch\.onnx\.")
        torch.onnx.export(model, (dummy,), str(tmp), input_names=["parts"],
                          output_names=["tips", "confidence", "coarse"],
                          dynamic_axes={"parts": {0: "batch"}, "tips": {0: "batch"}, "confidence": {0: "batch"},
                                        "coarse": {0: "batch"}},
                          opset_version=ONNX_OPSET, dynamo=False)
        onnx.checker.check_model(str(tmp))
        _stamp(tmp, detector)
    detector.net.to(memory_format=torch.channels_last)
    return path


def float_convolutions(conv_names: Sequence[str]) -> list[str]:
    """The convolutions the int8 export keeps in float32: the backbone's first one, which reads the area-averaged
    coverage fractions that carry every edge's sub-pixel position (quantising it too cost 0.01-0.02 of accuracy on
    flawed masks, docs/benchmarks.md). ``conv_names`` in graph order."""
    return [name for name in conv_names if "/backbone/" in name][:1]


def export_onnx_int8(detector: TipDetector, path: str | Path, calibration_masks: Sequence[np.ndarray],
                     reduce_range: bool = True) -> Path:
    """Write the pipeline as ONNX with int8 convolutions (static, per-channel weights, QDQ format), the activation
    ranges measured on ``calibration_masks`` (label maps of any size; those without a gripper are skipped). The
    first backbone convolution stays float32 (:func:`float_convolutions`).

    ``reduce_range`` (default): weights in 7 bits, so that the file gives the same answers on every x86 CPU. On a
    CPU without VNNI, onnxruntime multiplies uint8 by int8 in pairs summed into int16, which saturates with full
    8-bit weights: on an AVX2 AMD EPYC the bundled model's tips moved 0.26 px median from float32 with 8 bits and
    0.11 px with 7 (sim test, 600 frames, the same accuracy and speed), and a barely trained model's flat heatmaps
    flipped 4 of 6 peaks (docs/bench-model.md, "int8 inference")."""
    import onnx
    from onnxruntime.quantization import (CalibrationDataReader, CalibrationMethod, QuantFormat, QuantType,
                                          quantize_static)
    from onnxruntime.quantization.shape_inference import quant_pre_process

    class Feeds(CalibrationDataReader):
        def __init__(self, batches: list[np.ndarray]):
            self._batches = iter(batches)

        def get_next(self):
            x = next(self._batches, None)
            return None if x is None else {"parts": x}

    parts = []
    for i, labels in enumerate(calibration_masks):
        labels = check_labels(labels, f"calibration mask {i}")
        if no_answer_status(labels) is None:
            parts.append(detector.frame_parts(labels)[0].numpy()[None])
    if len(parts) < 8:
        raise InputError(f"int8 export: {len(parts)} calibration masks with a gripper; give at least 8 (a few "
                         f"dozen like the ones the model will see, e.g. clean and flawed)")
    path = Path(path)
    with tempfile.TemporaryDirectory() as tmp:
        plain = export_onnx(detector, Path(tmp) / "float.onnx")
        prepared = Path(tmp) / "prepared.onnx"
        quant_pre_process(str(plain), str(prepared))  # shape inference + graph clean-up, as onnxruntime advises
        convs = [n.name for n in onnx.load(str(prepared)).graph.node if n.op_type == "Conv"]
        keep = set(float_convolutions(convs))
        with atomic_path(path) as out:
            quantize_static(str(prepared), str(out), Feeds(parts), quant_format=QuantFormat.QDQ,
                            op_types_to_quantize=["Conv"], nodes_to_quantize=[c for c in convs if c not in keep],
                            per_channel=True, activation_type=QuantType.QUInt8, weight_type=QuantType.QInt8,
                            calibrate_method=CalibrationMethod.MinMax, reduce_range=reduce_range)
            onnx.checker.check_model(str(out))
            _stamp(out, detector)
    return path


class OnnxTipModel:
    """The exported pipeline in onnxruntime: ``parts (B, 3, H, W)`` numpy -> ``tips (B, 2, 2)``, ``confidence``."""

    def __init__(self, path: str | Path, threads: int = 2):
        import onnxruntime as ort

        path = Path(path)
        if not path.is_file():
            raise InputError(f"{path}: no such ONNX model")
        opts = ort.SessionOptions()
        opts.intra_op_num_threads = threads
        opts.inter_op_num_threads = 1
        try:
            self.session = ort.InferenceSession(str(path), opts, providers=["CPUExecutionProvider"])
        except Exception as exc:  # onnxruntime raises its own exception types for damaged files
            raise InputError(f"{path}: not a loadable ONNX model ({type(exc).__name__})") from None

    def __call__(self, parts):
        tips, conf, coarse = self.session.run(None, {"parts": parts.astype("float32", copy=False)})
        return {"tips": tips, "confidence": conf, "coarse": coarse}
