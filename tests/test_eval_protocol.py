"""The Table 1 protocol: frames with a true tip outside the image can be left out, and are counted."""

import json

import numpy as np

from tooltipnet.eval.truth import load_dataset_dir
from tooltipnet.io.coco import AnnotatedImage, TipInstance, write_coco


def test_tips_inside_keeps_frames_with_both_tips_on_the_image(tmp_path):
    images = [
        AnnotatedImage("masks/0.png", 64, 48, [TipInstance([[10, 10], [20, 12]])], image_id=0),
        AnnotatedImage("masks/1.png", 64, 48, [TipInstance([[10, 10], [70, 12]], [2, 1])], image_id=1),
        AnnotatedImage("masks/2.png", 64, 48, [TipInstance([[10, 10], [20, 12]])], image_id=2,
                       meta={"tips_inside": [True, False]}),  # the simulator's flag wins over the coordinates
    ]
    write_coco(tmp_path / "annotations.json", images)
    (tmp_path / "split.json").write_text(json.dumps({"train": [], "test": [0, 1, 2]}))
    everything = load_dataset_dir(tmp_path, "test")
    inside = load_dataset_dir(tmp_path, "test", tips_inside=True)
    assert len(everything.frames) == 3 and everything.excluded_tips_outside == 0
    assert [f.name for f in inside.frames] == ["masks/0.png"] and inside.excluded_tips_outside == 2
    np.testing.assert_allclose(inside.frames[0].tips, [[10, 10], [20, 12]])
