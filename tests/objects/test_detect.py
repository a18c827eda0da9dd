"""VISIBLE OBJECTS boxes: the instruction's phrases detected by OWLv2 (a tiny random one, saved to a local
folder as a user's copy of the weights would be), in the builder and alone."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from detector_fixtures import make_tiny_owl
from lerobot.datasets.lerobot_dataset import LeRobotDataset

from lerobot_emma import schema
from lerobot_emma.convert import BuildConfig, build, read_report
from lerobot_emma.gripper.detector import OwlSamDetector
from lerobot_emma.labels import ecot
from lerobot_emma.objects import ObjectDetectorConfig, detect_objects, load_object_detector, object_phrases


@pytest.fixture(scope="module")
def owl_folder(tmp_path_factory) -> Path:
    folder = tmp_path_factory.mktemp("owl")
    model, processor = make_tiny_owl()
    model.save_pretrained(folder)
    processor.save_pretrained(folder)
    return folder


@pytest.mark.parametrize(
    ("instruction", "phrases"),
    [
        ("put carrot on plate", ("carrot", "plate")),
        ("Put the red spoon into the pot.", ("red spoon", "pot")),
        ("open the drawer", ("drawer",)),
        ("put it on it", ("it",)),
        ("wipe", ()),
    ],
)
def test_phrases_are_the_instructions_object_and_target(instruction, phrases):
    assert object_phrases(instruction) == phrases


def test_boxes_per_phrase_are_owls_best_and_unknown_under_the_threshold():
    detector = OwlSamDetector(*make_tiny_owl(), batch_size=2)
    frames = np.random.default_rng(0).integers(0, 256, (5, 48, 64, 3), dtype=np.uint8)
    boxes, scores = detector.best_boxes(frames, ("carrot", "plate"))
    found = detect_objects(frames, ("carrot", "plate"), detector, score_threshold=0.0)
    assert list(found) == ["carrot", "plate"] and found["plate"].shape == (5, 4)
    np.testing.assert_array_equal(found["plate"], boxes[:, 1])
    assert ((boxes >= 0) & (boxes <= 1)).all() and (boxes[..., 2:] >= boxes[..., :2]).all()
    threshold = float(np.median(scores[:, 0]))
    some = detect_objects(frames, ("carrot", "plate"), detector, score_threshold=threshold)
    np.testing.assert_array_equal(np.isnan(some["carrot"]).all(axis=1), scores[:, 0] < threshold)
    assert detect_objects(frames, (), detector, 0.0) == {}
    with pytest.raises(ValueError, match="at least one query"):
        detector.best_boxes(frames, ())


def test_bad_config():
    with pytest.raises(ValueError, match="method must be one of"):
        ObjectDetectorConfig(method="dino")


def _rows(root: Path) -> list[dict]:
    dataset = LeRobotDataset("local/bridge_emma", root=root)
    return [dataset[i] for i in range(len(dataset))]


def test_the_builder_writes_the_detected_boxes_as_ecots_visible_objects(
    bridge_rlds_sample: Path, owl_folder: Path, tmp_path: Path
):
    config = ObjectDetectorConfig(method="owlv2", owl_model=str(owl_folder), score_threshold=0.0)
    root = tmp_path / "ds"
    build(
        BuildConfig(data_dir=bridge_rlds_sample, root=root, limit=2, use_videos=False, object_detector=config)
    )
    detector = load_object_detector(config)
    rows = _rows(root)
    frames = np.stack(
        [(row["observation.images.image_0"].numpy().transpose(1, 2, 0) * 255).round() for row in rows]
    )
    for row, frame in zip(rows, frames.astype(np.uint8), strict=True):
        phrases = object_phrases(row["task"])
        assert phrases  # the sample's instructions name what they move
        boxes = detect_objects(frame[None], phrases, detector, 0.0)
        expected = ecot.visible_objects([(name, box[0] * ecot.IMAGE_SIZE) for name, box in boxes.items()])
        assert row[schema.ECOT_VISIBLE_OBJECTS] == expected
        assert row[schema.ECOT_VISIBLE_OBJECTS].startswith(f"{phrases[0]} [")
    report = read_report(root)
    assert report["settings"]["object_detector"] == "owlv2"
    assert schema.ECOT_VISIBLE_OBJECTS not in report["ecot_unknown_frames"]


def test_without_weights_the_boxes_stay_unknown_with_the_reason(bridge_rlds_sample: Path, tmp_path: Path):
    config = ObjectDetectorConfig(method="owlv2", owl_model=str(tmp_path / "no_such_model"))
    root = tmp_path / "ds"
    summary = build(
        BuildConfig(data_dir=bridge_rlds_sample, root=root, limit=2, use_videos=False, object_detector=config)
    )
    assert summary.converted == 2
    assert all(row[schema.ECOT_VISIBLE_OBJECTS] == "" for row in _rows(root))
    [(note, count)] = read_report(root)["objects_notes"].items()
    assert note.startswith("no detector weights available: boxes left unknown") and count == 2
