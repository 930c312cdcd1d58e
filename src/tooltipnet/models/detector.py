"""Inference: part labels of any size in, the two jaw tips in the pixels of that same image out.

    detector = TipDetector.from_checkpoint("runs/cpu/export")   # or a .ckpt, or TipDetector.pretrained()
    prediction = detector.predict(labels)                        # labels (H, W) uint8, tooltipnet.labels.Part
    prediction.tips, prediction.confidence, prediction.status

Weights come as safetensors with a JSON config beside them (``model.safetensors`` + ``model.json``, written by
:func:`tooltipnet.models.export.export_weights`); Lightning ``.ckpt`` files load too (read with
``weights_only=True``), for use straight after training.

A mask of another size is resized to the network's frame by area averaging of its one-hot parts (an edge pixel
becomes a fractional coverage, not a jagged step), and the tips are mapped back with
:func:`tooltipnet.coords.resize_points`; a model of ``model.frame: gripper`` takes the mask's gripper frame
(:mod:`tooltipnet.models.gripper_frame`) instead and maps the tips back by its affine map. A mask without a
gripper gets no answer (NaN tips) with a status word saying why; a mask that is not a label map at all (an RGB
photo, values past the labels) is an :class:`~tooltipnet.errors.InputError`.
"""

from __future__ import annotations

import os
import warnings
from pathlib import Path
from typing import Callable, Sequence

import cv2
import numpy as np
import torch

from tooltipnet.coords import resize_points
from tooltipnet.eval.calibration import (CALIBRATION_KINDS, TipCalibration, calibrate_prediction, calibration_path,
                                         resolve_calibration)
from tooltipnet.errors import InputError, TooltipnetError
from tooltipnet.labels import NUM_LABELS, Part, one_hot
from tooltipnet.models.network import ModelConfig, ToolTipNet
from tooltipnet.models.weights import INT8_ONNX_NAME, ONNX_NAME, WEIGHTS_NAME, read_state_dict
from tooltipnet.prediction import NO_GRIPPER, OK, SHAFT_ONLY, TipPrediction

#: Where the bundled CPU-preset weights live inside the package.
ASSET_DIR = Path(__file__).resolve().parent.parent / "assets" / "model"
#: The name by which a checkpoint option (``--checkpoint``, ``train.init_from``) takes the bundled weights.
BUNDLED = "bundled"
PRECISIONS = ("32", "bf16")  # TipDetector.precision
#: What runs the network: PyTorch, or onnxruntime on the exported float32 / int8 pipeline beside the weights.
RUNTIMES = {"torch": None, "onnx": ONNX_NAME, "onnx-int8": INT8_ONNX_NAME}


def checkpoint_path(source: str | Path) -> Path:
    """Where a checkpoint option points: :data:`BUNDLED` is the package's own weights (:data:`ASSET_DIR`)."""
    return ASSET_DIR if str(source) == BUNDLED else Path(source)


def check_precision(precision: str, name: str = "precision") -> str:
    """``precision`` if it is one of :data:`PRECISIONS`, else a one-line :class:`InputError` naming ``name`` (the
    attribute, or the command-line flag that set it)."""
    if precision not in PRECISIONS:
        raise InputError(f"{name} {precision!r}: choose one of {', '.join(PRECISIONS)}")
    return precision


def check_runtime(runtime: str, name: str = "runtime") -> str:
    """``runtime`` if it is one of :data:`RUNTIMES`, else a one-line :class:`InputError`."""
    if runtime not in RUNTIMES:
        raise InputError(f"{name} {runtime!r}: choose one of {', '.join(RUNTIMES)}")
    return runtime


def check_runtime_device(runtime: str, device: str | torch.device, runtime_name: str = "runtime",
                         device_name: str = "device") -> torch.device:
    """The ``torch.device`` for ``device`` (:func:`tooltipnet.hardware.check_device`) if ``runtime`` can run there,
    else a one-line :class:`InputError`: onnxruntime runs the ONNX files on the CPU."""
    from tooltipnet.hardware import check_device

    onnx_file = RUNTIMES[check_runtime(runtime, runtime_name)]
    chosen = check_device(device, device_name)
    if onnx_file is not None and chosen.type != "cpu":
        raise InputError(f"{device_name} {str(device)!r}: {runtime_name} {runtime} runs its ONNX file on the CPU; "
                         f"use {runtime_name} torch on a GPU")
    return chosen


def check_labels(labels: np.ndarray, where: str = "mask") -> np.ndarray:
    """A part label map ``(H, W)`` as uint8, or an :class:`InputError` saying what kind of thing it is instead."""
    a = np.asarray(labels)
    if a.ndim == 3 and a.shape[-1] in (3, 4):
        raise InputError(f"{where}: a {a.shape[1]}x{a.shape[0]} colour image, not a part label map; read colour "
                         f"masks with tooltipnet.io.masks.read_mask (a photo is not a mask)")
    if a.ndim != 2:
        raise InputError(f"{where}: expected a 2-D label map (H, W), got an array of shape {a.shape}")
    if a.shape[0] < 8 or a.shape[1] < 8:
        raise InputError(f"{where}: a {a.shape[1]}x{a.shape[0]} mask is too small")
    if not (np.issubdtype(a.dtype, np.integer) or np.issubdtype(a.dtype, np.bool_)):
        if not np.all(np.equal(np.mod(a, 1), 0)):
            raise InputError(f"{where}: label map of non-integer values ({a.dtype})")
    if a.size and (a.min() < 0 or a.max() >= NUM_LABELS):
        values = np.unique(a)
        raise InputError(f"{where}: values {values[:6].tolist()} are not part labels 0..{NUM_LABELS - 1} "
                         f"(background, shaft, wrist, gripper); decode other encodings with "
                         f"tooltipnet.io.masks.read_mask")
    return a.astype(np.uint8, copy=False)


def no_answer_status(labels: np.ndarray) -> str | None:
    """The status word for a mask the network cannot answer for (no gripper), else ``None``."""
    if not np.any(labels == Part.GRIPPER):
        present = set(np.unique(labels).tolist()) - {int(Part.BACKGROUND)}
        return SHAFT_ONLY if present == {int(Part.SHAFT)} else NO_GRIPPER
    return None


def _read_json(path: Path) -> dict:
    from tooltipnet.io.yamlfile import read_json_file

    return read_json_file(path, "model config", "no such model config (expected beside the weights)")


def _several_instruments_message(names: Sequence[str], total: int) -> str:
    shown = ", ".join(names[:3]) + (", ..." if len(names) > 3 else "")
    return (f"{len(names)} of {total} masks look as if they hold several instruments ({shown}); the answer is for "
            "one instrument per mask: tooltipnet.instances.detect_instances answers for each")


class TipDetector:
    """A trained ToolTipNet ready for inference (eval mode, ``threads`` CPU threads, on the CPU unless moved to a
    GPU with :meth:`to`)."""

    def __init__(self, net: ToolTipNet, meta: dict | None = None, threads: int | None = 2, fuse: bool = True,
                 calibration: TipCalibration | None = None, min_frame_confidence: float | None = None,
                 precision: str = "32"):
        self.net = net.eval()
        #: Where :meth:`run` runs the network (:meth:`to`); the mask's frame is built on the CPU either way.
        self.device = torch.device("cpu")
        self.precision = precision  # checked by the property below
        self.threads = threads
        self.runtime = "torch"
        self._onnx = None  # an OnnxTipModel once use_onnx() was called
        #: Maps the raw confidence (heatmap peaks) to P(tip within 10 px), fitted on held-out masks by
        #: ``tooltipnet calibrate-confidence``; None: predictions carry the raw confidence.
        self.calibration = calibration
        #: With a calibration: frames whose calibrated frame confidence falls below this answer "no tip".
        self.min_frame_confidence = min_frame_confidence
        #: Which of :data:`~tooltipnet.eval.calibration.CALIBRATION_KINDS` :attr:`calibration` is; None for a
        #: calibration file of the user's own.
        self.calibration_kind: str | None = None
        #: The calibrations that lay beside the weights this detector was loaded from, by kind: export carries them.
        self.calibration_files: dict[str, Path] = {}
        self.original_net = self.net  # unfused: what export writes, so the weights load into a fresh ToolTipNet
        self.config: ModelConfig = net.cfg
        self.meta = dict(meta or {})
        if threads:
            torch.set_num_threads(int(threads))
        if fuse:
            self._fuse()
        self.net = self.net.to(memory_format=torch.channels_last)

    def _fuse(self) -> None:
        """Fold BatchNorm into the convolutions (fewer ops at batch 1), kept only if the answer is unchanged."""
        import copy

        from tooltipnet.models.network import fuse_batchnorm

        w, h = self.config.frame_size
        probe = torch.zeros(2, 3, h, w)
        probe[:, 2, h // 3: h // 3 + 20, w // 3: w // 3 + 40] = 1.0
        probe[:, 1, h // 3 + 5: h // 3 + 15, : w // 3] = 1.0
        fused = copy.deepcopy(self.net)
        if not fuse_batchnorm(fused):
            return
        with torch.inference_mode():
            a, b = self.net(probe)["tips"], fused.eval()(probe)["tips"]
        if torch.allclose(a, b, atol=1e-3):
            self.net = fused.to(memory_format=torch.channels_last)

    @property
    def precision(self) -> str:
        """The arithmetic of :meth:`run`: ``"32"``, or ``"bf16"`` (the convolutions under bfloat16 autocast, for
        AMX/AVX512-BF16 CPUs, where it is faster; slower elsewhere: :func:`tooltipnet.hardware.cpu_has_fast_bf16`;
        decoding stays float32). Checked on every assignment."""
        return self._precision

    @precision.setter
    def precision(self, value: str) -> None:
        self._precision = check_precision(value)
        if value == "bf16" and self.device.type == "cpu":
            from tooltipnet.hardware import slow_bf16_warning

            slow = slow_bf16_warning("TipDetector.precision 'bf16'")
            if slow:
                warnings.warn(slow, RuntimeWarning, stacklevel=2)

    def to(self, device: str | torch.device) -> "TipDetector":
        """Run the network on ``device`` (``"cpu"``, ``"cuda"``, ``"cuda:1"``, ``"mps"``) from now on; returns the
        detector, as ``torch.nn.Module.to`` does. The gripper frame is still cut from the mask on the CPU and the
        answers come back as numpy arrays. A device this machine lacks is an :class:`InputError`, and the model
        stays where it was; so is a GPU for a detector that runs its ONNX file (onnxruntime runs it on the CPU)."""
        chosen = check_runtime_device(self.runtime, device)
        self.net = self.net.to(chosen)
        self.device = chosen
        return self

    def use_onnx(self, path: str | Path, runtime: str = "onnx") -> "TipDetector":
        """Run the network in onnxruntime from ``path``, an ONNX pipeline exported from these same weights
        (``tooltipnet export --onnx [--int8]``); resizing, "no tip" answers and the confidence calibration stay
        as they are, :attr:`precision` no longer applies (the file has its own arithmetic). A file exported from
        other weights is an :class:`InputError` (export stamps a fingerprint)."""
        from tooltipnet.models.export import OnnxTipModel, onnx_fingerprint
        from tooltipnet.models.weights import weights_fingerprint

        path = Path(path)
        check_runtime_device(runtime, self.device)
        model = OnnxTipModel(path, threads=self.threads or 2)
        ours, theirs = weights_fingerprint(self.original_net), onnx_fingerprint(path)
        if theirs != ours:
            raise InputError(f"{path}: exported from other weights (fingerprint {theirs or 'missing'}, these "
                             f"weights {ours}); export it again with 'tooltipnet export --onnx'")
        self._onnx, self.runtime = model, check_runtime(runtime)
        return self

    # -- loading --------------------------------------------------------------------------------------------------
    @classmethod
    def from_state(cls, model_config: dict, state: dict[str, torch.Tensor], source: str, meta: dict | None = None,
                   threads: int | None = 2, fuse: bool = True) -> "TipDetector":
        try:
            cfg = ModelConfig.from_dict(dict(model_config))
        except TypeError as exc:
            raise InputError(f"{source}: model config does not fit: {exc}") from None
        net = ToolTipNet(cfg)
        own = net.state_dict()
        missing = sorted(set(own) - set(state))
        unexpected = sorted(set(state) - set(own))
        wrong = sorted(k for k in set(own) & set(state) if own[k].shape != state[k].shape)
        if missing or unexpected or wrong:
            what = (f"{len(missing)} missing (e.g. {missing[0]})" if missing else
                    f"{len(unexpected)} unexpected (e.g. {unexpected[0]})" if unexpected else
                    f"{wrong[0]} is {tuple(state[wrong[0]].shape)}, the model wants {tuple(own[wrong[0]].shape)}")
            raise InputError(f"{source}: weights do not fit a {cfg.backbone} ToolTipNet: {what}")
        net.load_state_dict(state)
        return cls(net, meta, threads, fuse)

    @classmethod
    def from_checkpoint(cls, path: str | Path, threads: int | None = 2, fuse: bool = True,
                        calibrated: bool = True, runtime: str = "torch",
                        device: str | torch.device = "cpu",
                        calibration: str | Path | None = None) -> "TipDetector":
        """From an exported folder (``model.safetensors`` + ``model.json``), a ``.safetensors`` file with its
        ``.json`` beside it, or a Lightning ``.ckpt`` of a training run. A confidence calibration beside the
        weights (``<name>.calibration.json``, fitted on flawed masks) is applied unless ``calibrated=False``;
        ``calibration="clean"`` takes the one fitted on clean masks (``<name>.calibration-clean.json``) and a
        ``.json`` path a calibration of your own (:func:`tooltipnet.eval.calibration.resolve_calibration`).
        ``runtime`` ``"onnx"`` or ``"onnx-int8"`` runs the ONNX pipeline exported beside the weights
        (``model.onnx`` / ``model.int8.onnx``; the bundled model ships the int8 one) in onnxruntime, on the CPU.
        ``device``: where the torch runtime runs the network (:meth:`to`). ``path`` ``"bundled"``
        (:data:`BUNDLED`) names the package's own weights."""
        path = checkpoint_path(path)
        chosen = check_runtime_device(runtime, device)  # before the weights load
        detector = cls._load(Path(path), threads, fuse).to(chosen)
        calib = resolve_calibration(path, calibration) if calibrated else None
        detector.calibration_files = {kind: f for kind in CALIBRATION_KINDS
                                      if (f := calibration_path(path, kind)).is_file()}
        if calib is not None:
            detector.calibration = TipCalibration.load(calib)
            detector.calibration_kind = next((k for k, f in detector.calibration_files.items() if f == calib), None)
            detector.meta["calibration"] = str(calib)
        if RUNTIMES[runtime] is not None:
            folder = Path(path) if Path(path).is_dir() else Path(path).parent
            onnx_path = folder / RUNTIMES[runtime]
            if not onnx_path.is_file():
                flags = "--onnx --int8" if runtime == "onnx-int8" else "--onnx"
                raise InputError(f"{onnx_path}: no such file for runtime {runtime}; write it with 'tooltipnet "
                                 f"export --checkpoint {path} --out {folder} {flags}'")
            detector.use_onnx(onnx_path, runtime)
        return detector

    @classmethod
    def _load(cls, path: Path, threads: int | None, fuse: bool) -> "TipDetector":
        # The one existence check of a checkpoint: evaluate, track and the other commands come through here.
        if not path.exists():
            raise InputError(f"{path}: no such checkpoint")
        if path.is_dir():
            if not (path / WEIGHTS_NAME).is_file():
                raise InputError(f"{path}: a folder without {WEIGHTS_NAME}; give an exported folder ('tooltipnet "
                                 "export'), a .safetensors or a training run's .ckpt")
            path = path / WEIGHTS_NAME
        if path.suffix == ".ckpt":
            try:
                ckpt = torch.load(str(path), map_location="cpu", weights_only=True)
            except Exception as exc:  # torch raises many types for a damaged file
                raise InputError(f"{path}: not a readable checkpoint (truncated or corrupt?): "
                                 f"{type(exc).__name__}") from None
            try:
                model_cfg = ckpt["hyper_parameters"]["config"]["model"]
                state = {k[len("net."):]: v for k, v in ckpt["state_dict"].items() if k.startswith("net.")}
            except (KeyError, TypeError):
                raise InputError(f"{path}: not a tooltipnet training checkpoint (no model config inside)") from None
            meta = {"source": str(path), "epoch": ckpt.get("epoch"), "global_step": ckpt.get("global_step")}
            return cls.from_state(model_cfg, state, str(path), meta, threads, fuse)
        if path.suffix != ".safetensors":
            raise InputError(f"{path}: expected a .safetensors, a .ckpt or an exported folder")
        doc = _read_json(path.with_suffix(".json"))
        if "model" not in doc:
            raise InputError(f"{path.with_suffix('.json')}: no 'model' section")
        return cls.from_state(doc["model"], read_state_dict(path), str(path), doc.get("meta", {}), threads, fuse)

    #: Alias of :meth:`from_checkpoint`.
    load = from_checkpoint

    @classmethod
    def pretrained(cls, threads: int | None = 2, calibrated: bool = True, runtime: str = "torch",
                   device: str | torch.device = "cpu", calibration: str | Path | None = None) -> "TipDetector":
        """The CPU-preset weights bundled with the package (``tooltipnet/assets/model/``); ``runtime="onnx-int8"``
        runs their shipped int8 ONNX pipeline in onnxruntime (about twice as fast, docs/benchmarks.md);
        ``device="cuda"`` runs them on a GPU (:meth:`to`). ``calibration="clean"``: the confidence calibration
        fitted on clean masks (rendered or hand-labelled) instead of the default one, fitted on flawed, SAM-2-like
        masks (:meth:`from_checkpoint`)."""
        weights = ASSET_DIR / WEIGHTS_NAME
        if not weights.is_file():
            raise TooltipnetError(f"no bundled model weights in {ASSET_DIR} (this build ships none yet); train one "
                                  f"with 'tooltipnet train --config configs/cpu.yaml' and pass --checkpoint")
        return cls.from_checkpoint(weights, threads, calibrated=calibrated, runtime=runtime, device=device,
                                   calibration=calibration)

    # -- inference ------------------------------------------------------------------------------------------------
    def parts_tensor(self, labels: np.ndarray) -> torch.Tensor:
        """Labels ``(H, W)`` -> one-hot parts ``(3, H', W')`` at the network's frame size (area resampling)."""
        parts = one_hot(labels)  # (3, H, W) float32
        w, h = self.config.frame_size
        if parts.shape[1:] != (h, w):
            parts = np.stack([cv2.resize(c, (w, h), interpolation=cv2.INTER_AREA) for c in parts])
        return torch.from_numpy(np.ascontiguousarray(parts))

    def frame_parts(self, labels: np.ndarray) -> tuple[torch.Tensor, Callable[[np.ndarray], np.ndarray]]:
        """Labels ``(H, W)`` with a gripper -> the network's input ``(3, S, S)`` or ``(3, H', W')`` and the map of
        frame points back to the mask's pixels (``model.frame``: the gripper frame or the resized image)."""
        if self.config.frame == "gripper":
            frame = self.config.gripper_frame(labels)
            if frame is None:
                raise InputError("mask has no gripper")  # callers answer such masks with no_answer_status first
            return torch.from_numpy(one_hot(frame.warp(labels))), frame.to_image
        size = (labels.shape[1], labels.shape[0])
        return self.parts_tensor(labels), lambda tips: resize_points(tips, self.config.frame_size, size)

    @torch.inference_mode()
    def run(self, parts: torch.Tensor) -> dict[str, np.ndarray]:
        """The raw network on a batch ``(B, 3, H, W)`` at frame size -> numpy ``tips``, ``coarse`` ``(B, 2, 2)``
        and ``confidence`` ``(B, 2)``, frame pixels."""
        if self._onnx is not None:
            out = self._onnx(parts.numpy())
            return {k: np.asarray(out[k], dtype=np.float64) for k in ("tips", "coarse", "confidence")}
        parts = parts.to(self.device, non_blocking=True)
        with torch.autocast(self.device.type, dtype=torch.bfloat16, enabled=self.precision == "bf16"):
            out = self.net(parts.contiguous(memory_format=torch.channels_last))
        conf = out["confidence"]
        if "refine_heatmaps" in out:
            refine_peak = out["refine_heatmaps"].flatten(2).amax(-1).clamp(0, 1)
            conf = torch.sqrt(conf * refine_peak)
        # To the CPU before float64: MPS has no float64.
        return {"tips": out["tips"].cpu().double().numpy(), "coarse": out["coarse"].cpu().double().numpy(),
                "confidence": conf.cpu().double().numpy()}

    def __call__(self, labels: np.ndarray) -> TipPrediction:
        """The detector as the commands and evaluations call it (a mask -> :class:`TipPrediction`): :meth:`predict`
        without its several-instrument warning, since they check frames themselves (once per run, not per frame)
        or hand it one instrument at a time."""
        return self.predict(labels, check_several=False)

    def predict(self, labels: np.ndarray | str | os.PathLike, where: str = "mask",
                check_several: bool = True) -> TipPrediction:
        """One label map ``(H, W)``, or a mask file (read by :func:`tooltipnet.io.masks.read_mask`, whose encoding it
        tells by itself) -> :class:`TipPrediction` in its own pixels. The answer is for one instrument:
        where the mask seems to hold several (:func:`tooltipnet.instances.looks_like_several_instruments`, 0.3 ms
        on most masks) a ``UserWarning`` says so, unless ``check_several=False``;
        :func:`tooltipnet.instances.detect_instances` answers for each."""
        if where == "mask" and isinstance(labels, (str, os.PathLike)):
            where = str(labels)
        (prediction,), several = self._predict_batch([labels], 16, [where], check_several)
        if several:
            warnings.warn(_several_instruments_message(several, 1), UserWarning, stacklevel=2)
        return prediction

    def predict_batch(self, masks: Sequence[np.ndarray | str | os.PathLike], batch_size: int = 16,
                      wheres: Sequence[str] | None = None, check_several: bool = False) -> list[TipPrediction]:
        """Many label maps (any sizes) or mask files -> one :class:`TipPrediction` each, run ``batch_size`` at a
        time.
        ``check_several``: one ``UserWarning`` naming the masks that seem to hold several instruments. Off by
        default here, unlike :meth:`predict`: evaluations and speed benchmarks call this on thousands of masks of
        one instrument, and the check costs about 2 ms on a flawed one (``docs/benchmarks.md``)."""
        results, several = self._predict_batch(masks, batch_size, wheres, check_several)
        if several:
            warnings.warn(_several_instruments_message(several, len(masks)), UserWarning, stacklevel=2)
        return results

    def _predict_batch(self, masks: Sequence[np.ndarray], batch_size: int, wheres: Sequence[str] | None,
                       check_several: bool) -> tuple[list[TipPrediction], list[str]]:
        """:meth:`predict_batch`'s work, and the names of the masks that seem to hold several instruments (each
        public caller warns itself, so that the warning points at the user's line)."""
        from tooltipnet.instances import looks_like_several_instruments

        wheres = list(wheres) if wheres is not None else [
            str(m) if isinstance(m, (str, os.PathLike)) else f"mask {i}" for i, m in enumerate(masks)]
        several: list[str] = []
        results: list[TipPrediction | None] = [None] * len(masks)
        todo: list[tuple[int, tuple[int, int]]] = []
        tensors: list[torch.Tensor] = []

        def flush() -> None:
            if not tensors:
                return
            # One mask needs no copy; stacking a single 4 MB frame cost 2 ms at batch 1 (a quarter of int8's time).
            out = self.run(tensors[0][None] if len(tensors) == 1 else torch.stack(tensors))
            for j, (i, to_image) in enumerate(todo):
                tips = to_image(out["tips"][j])
                pred = TipPrediction(tips, np.clip(out["confidence"][j], 0.0, 1.0), OK)
                if self.calibration is not None:
                    pred = calibrate_prediction(pred, self.calibration, self.min_frame_confidence)
                results[i] = pred
            todo.clear(), tensors.clear()

        for i, labels in enumerate(masks):
            if isinstance(labels, (str, os.PathLike)):
                from tooltipnet.io.masks import read_mask

                labels = read_mask(labels)
            labels = check_labels(labels, wheres[i])
            if check_several and looks_like_several_instruments(labels):
                several.append(wheres[i])
            status = no_answer_status(labels)
            if status is not None:
                results[i] = TipPrediction.no_answer(status)
                continue
            parts, to_image = self.frame_parts(labels)
            todo.append((i, to_image))
            tensors.append(parts)
            if len(tensors) >= batch_size:
                flush()
        flush()
        return results, several  # type: ignore[return-value]
