"""Export a trained model for users: safetensors weights + JSON config (no pickle), and ONNX.

The ONNX graph is the whole pipeline, coarse network and refiner: input ``parts`` ``(B, 3, H, W)`` float32, the
one-hot shaft/wrist/gripper channels at the model's frame size (``model.json`` gives it; resize other masks by area
first, as :meth:`TipDetector.parts_tensor` does), outputs ``tips`` ``(B, 2, 2)`` (frame pixels, project
convention), ``confidence`` ``(B, 2)`` and ``coarse`` ``(B, 2, 2)``. The batch axis is dynamic.
"""

from __future__ import annotations

import json
from pathlib import Path

import torch

from tooltipnet.errors import InputError
from tooltipnet.io.atomic import atomic_path, write_text_atomic
from tooltipnet.models.detector import CONFIG_NAME, WEIGHTS_NAME, TipDetector

FORMAT_VERSION = 1
ONNX_NAME = "model.onnx"
ONNX_OPSET = 17


def export_weights(detector: TipDetector, out_dir: str | Path, meta: dict | None = None) -> Path:
    """Write ``out_dir/model.safetensors`` and ``out_dir/model.json`` (and the detector's confidence calibration,
    ``model.calibration.json``, when it has one); returns the weights path."""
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
        "input": "one-hot parts (shaft, wrist, gripper) at frame_size (W, H); tooltipnet.labels",
        "pixel_convention": "x right, y down; origin at the centre of the top-left pixel (tooltipnet.coords)",
        "meta": {**detector.meta, **(meta or {})},
    }
    doc["meta"].pop("calibration", None)  # a path on the exporting machine; the file itself travels below
    write_text_atomic(out_dir / CONFIG_NAME, json.dumps(doc, indent=1, default=str))
    if detector.calibration is not None:
        from tooltipnet.eval.calibration import calibration_path

        detector.calibration.save(calibration_path(weights))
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
    dummy = torch.zeros(1, 3, h, w)
    dummy[:, 2, h // 2 - 8: h // 2 + 8, w // 2 - 4: w // 2 + 4] = 1.0
    with atomic_path(path) as tmp, torch.inference_mode():
        torch.onnx.export(model, (dummy,), str(tmp), input_names=["parts"],
                          output_names=["tips", "confidence", "coarse"],
                          dynamic_axes={"parts": {0: "batch"}, "tips": {0: "batch"}, "confidence": {0: "batch"},
                                        "coarse": {0: "batch"}},
                          opset_version=ONNX_OPSET, dynamo=False)
        onnx.checker.check_model(str(tmp))
    detector.net.to(memory_format=torch.channels_last)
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
