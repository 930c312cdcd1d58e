"""Build what ships inside the package: the sample masks of the demo and the bundled CPU-preset weights.

    python benchmarks/make_bundle.py --samples                  # tooltipnet/assets/samples/{clean,flawed}
    python benchmarks/make_bundle.py --weights runs/cpu/best.ckpt   # tooltipnet/assets/model/
    python benchmarks/make_bundle.py --int8                     # re-export only the int8 pipeline of the bundle

The samples are simulated with fixed seeds (disjoint from the training seed 0) and kept only where both tips lie
inside the image, so every sample has an answer to compare with; the flawed set passes the same kind of masks
through the real-mask flaw model. The weights are exported from a training checkpoint as safetensors + JSON, with
the int8 ONNX pipeline beside them (calibrated on the bundled samples; ``TipDetector.pretrained(runtime=
"onnx-int8")``). A checkpoint's confidence calibrations go along (``<stem>.calibration.json``, fitted on flawed
masks, and ``<stem>.calibration-clean.json``, on clean ones; ``reproduce_table1.py`` fits both).
"""

from __future__ import annotations

import argparse
import shutil
import tempfile
from pathlib import Path

import numpy as np

from tooltipnet.demo import SAMPLES_DIR
from tooltipnet.io.coco import read_coco, write_coco
from tooltipnet.sim.dataset import DatasetSpec, generate_dataset

SAMPLE_SEEDS = {"clean": 1000, "flawed": 1001}
SAMPLES_PER_SET = 24


def build_samples(out_root: Path = SAMPLES_DIR, per_set: int = SAMPLES_PER_SET) -> None:
    import json

    for name, seed in SAMPLE_SEEDS.items():
        with tempfile.TemporaryDirectory() as tmp:
            raw = Path(tmp) / name
            generate_dataset(raw, DatasetSpec(num=per_set * 2, seed=seed, realistic=(name == "flawed")),
                             workers=1, show_progress=False)
            images = [img for img in read_coco(raw / "annotations.json")
                      if all(img.meta.get("tips_inside", [True, True]))][:per_set]
            dest = out_root / name
            if dest.exists():
                shutil.rmtree(dest)
            (dest / "masks").mkdir(parents=True)
            for img in images:
                shutil.copy2(raw / img.file_name, dest / img.file_name)
                img.meta.pop("jaws_file", None)  # the jaw maps stay out of the wheel: the demo needs none
            write_coco(dest / "annotations.json", images)
            ids = [img.image_id for img in images]
            (dest / "split.json").write_text(json.dumps({"train": [], "test": ids}))
            (dest / "dataset.json").write_text((raw / "dataset.json").read_text())
            print(f"{dest}: {len(images)} masks (seed {seed}{', flawed' if name == 'flawed' else ''})")


def bundle_weights(checkpoint: Path) -> None:
    from tooltipnet.models.detector import ASSET_DIR, TipDetector
    from tooltipnet.models.export import export_weights

    detector = TipDetector.from_checkpoint(checkpoint)
    path = export_weights(detector, ASSET_DIR, meta={"source_checkpoint": checkpoint.name})
    print(f"{path}: {path.stat().st_size / 1e6:.1f} MB")
    bundle_int8(detector)


def bundle_int8(detector=None) -> None:
    """The int8 ONNX pipeline beside the bundled weights, its ranges calibrated on the bundled samples."""
    import cv2

    from tooltipnet.models.detector import ASSET_DIR, TipDetector
    from tooltipnet.models.export import INT8_ONNX_NAME, export_onnx_int8

    detector = detector or TipDetector.pretrained(calibrated=False)
    masks = [cv2.imread(str(f), cv2.IMREAD_UNCHANGED) for name in SAMPLE_SEEDS
             for f in sorted((SAMPLES_DIR / name / "masks").glob("*.png"))]
    int8 = export_onnx_int8(detector, ASSET_DIR / INT8_ONNX_NAME, masks)
    print(f"{int8}: {int8.stat().st_size / 1e6:.1f} MB (int8, calibrated on {len(masks)} sample masks)")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--samples", action="store_true", help="regenerate the bundled sample masks")
    parser.add_argument("--weights", type=Path, help="export this checkpoint as the bundled model")
    parser.add_argument("--int8", action="store_true", help="re-export only the int8 pipeline of the bundled weights")
    args = parser.parse_args()
    if not (args.samples or args.weights or args.int8):
        parser.error("give --samples, --weights CKPT and/or --int8")
    if args.samples:
        build_samples()
    if args.weights:
        bundle_weights(args.weights)
    elif args.int8:
        bundle_int8()


if __name__ == "__main__":
    np.set_printoptions(precision=3)
    main()
