"""Build TFRecord payloads that are damaged in one chosen way, from real sample records."""

from __future__ import annotations

from collections.abc import Callable

from lerobot_emma.bridge.tfrecord import Example


def edit_example(record: bytes, edit: Callable) -> bytes:
    """Parse a record as `tf.train.Example`, let `edit(example)` change it, serialise it again."""
    example = Example()
    example.ParseFromString(record)
    edit(example)
    return example.SerializeToString()


def nan_state(record: bytes) -> bytes:
    def edit(example):
        values = example.features.feature["steps/observation/state"].float_list.value
        values[3] = float("nan")

    return edit_example(record, edit)


def short_actions(record: bytes) -> bytes:
    def edit(example):
        values = example.features.feature["steps/action"].float_list.value
        del values[-7:]

    return edit_example(record, edit)


def black_primary_camera(record: bytes) -> bytes:
    def edit(example):
        black = example.features.feature["steps/observation/image_3"].bytes_list.value[0]
        images = example.features.feature["steps/observation/image_0"].bytes_list.value
        for i in range(len(images)):
            images[i] = black

    return edit_example(record, edit)
