"""The stream's observer hook: one call per row, before it is yielded, with the frame and the pair's flow."""

from __future__ import annotations

import pytest

from deepvo.runtime.model.session import VisualOdometer
from deepvo.runtime.motion.head import HeadMotion
from deepvo.runtime.sources.frames import Frame
from deepvo.runtime.stream.pipeline import RunStats, stream_poses

pytest.importorskip(
    "onnx", reason="builds its test models with onnx: pip install 'deepvo[export]' (or onnx alone)"
)


def test_the_observer_sees_every_row_with_its_frame_and_flow(tiny_model, make_frames):
    images = make_frames(5)
    frames = [Frame(k, k / 10.0, None if k == 2 else image, "broken") for k, image in enumerate(images)]
    odometer = VisualOdometer(model_dir=tiny_model, provider="cpu")
    seen = []

    def observer(frame, record, flow):
        seen.append((frame.index, record.frame, record.motion, None if flow is None else flow.shape))

    yielded = []
    for record in stream_poses(
        frames=frames, estimator=HeadMotion(odometer=odometer), stats=RunStats(), observer=observer
    ):
        yielded.append(record.frame)
        assert seen[-1][1] == record.frame  # observed before it reached the consumer
    flow_shape = (1, 2, odometer.height, odometer.width)
    assert seen == [
        (0, 0, "start", None),
        (1, 1, "head", flow_shape),
        (2, 2, "skipped", None),
        (3, 3, "head", flow_shape),
        (4, 4, "head", flow_shape),
    ]
    assert yielded == [0, 1, 2, 3, 4]
