"""Object boxes for ECoT's VISIBLE OBJECTS: OWLv2 detections of the instruction's object phrases."""

from lerobot_emma.objects.detect import (
    METHODS,
    ObjectDetectorConfig,
    detect_objects,
    load_object_detector,
    object_phrases,
)

__all__ = ["METHODS", "ObjectDetectorConfig", "detect_objects", "load_object_detector", "object_phrases"]
