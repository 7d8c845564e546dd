"""Images from an MCAP file: ROS 2 bags (``sensor_msgs/msg/CompressedImage`` or ``Image``, CDR) and
Foxglove ``foxglove.CompressedImage`` / ``foxglove.RawImage`` (protobuf) channels.

Compressed images keep their original bytes; raw images are stored losslessly as PNG.
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import cv2
import numpy as np

from pipeline.errors import PipelineError
from pipeline.recording import Recording
from pipeline.sources import SourceFrame
from pipeline.sources.folder import image_format
from pipeline.sources.ros2 import CdrError, decode_compressed_image, decode_image
from pipeline.sources.video import encode_png

ROS_COMPRESSED = "sensor_msgs/msg/CompressedImage"
ROS_RAW = "sensor_msgs/msg/Image"
FOX_COMPRESSED = "foxglove.CompressedImage"
FOX_RAW = "foxglove.RawImage"
IMAGE_SCHEMAS = (ROS_COMPRESSED, ROS_RAW, FOX_COMPRESSED, FOX_RAW)

_CHANNELS = {"mono8": 1, "8UC1": 1, "mono16": 1, "16UC1": 1, "rgb8": 3, "bgr8": 3, "8UC3": 3,
             "rgba8": 4, "bgra8": 4, "8UC4": 4}


def raw_to_array(width: int, height: int, encoding: str, step: int, data: bytes, bigendian: bool,
                 where: str) -> np.ndarray:
    """A raw image buffer as an OpenCV array (gray, BGR or BGRA), honouring row padding."""
    channels = _CHANNELS.get(encoding)
    if channels is None:
        raise PipelineError(f"{where}: raw image encoding {encoding!r} is not supported "
                            f"({', '.join(_CHANNELS)})")
    wide = encoding in ("mono16", "16UC1")
    dtype = np.dtype(">u2" if bigendian else "<u2") if wide else np.dtype(np.uint8)
    row = width * channels * dtype.itemsize
    step = step or row
    if step < row or len(data) < step * (height - 1) + row:
        raise PipelineError(f"{where}: raw image is {len(data)} bytes, too short for {width}x{height} "
                            f"{encoding} with step {step}")
    rows = np.frombuffer(data, dtype=np.uint8, count=step * height if len(data) >= step * height else -1)
    rows = np.lib.stride_tricks.as_strided(rows, shape=(height, row), strides=(step, 1))
    img = np.ascontiguousarray(rows).view(dtype).reshape(height, width, channels)
    if wide:
        img = img.astype(np.uint16)
    if channels == 1:
        return img[:, :, 0]
    if encoding == "rgb8":
        return cv2.cvtColor(img, cv2.COLOR_RGB2BGR)
    if encoding == "rgba8":
        return cv2.cvtColor(img, cv2.COLOR_RGBA2BGRA)
    return img


def _compressed_format(declared: str, data: bytes) -> str:
    text = declared.lower()
    if "png" in text:
        return "png"
    if "jpeg" in text or "jpg" in text:
        return "jpeg"
    return image_format(data, Path("x." + (text or "bin")))


def image_topics(rec: Recording) -> list[str]:
    return sorted(t for t, c in rec.channels.items() if c.schema_name in IMAGE_SCHEMAS)


def iter_bag(path: Path, topic: str | None) -> tuple[Recording, str, Iterator[SourceFrame]]:
    """(the opened file, the chosen topic, its frames with their header stamps)."""
    rec = Recording(path)
    topics = image_topics(rec)
    if topic is None:
        if not topics:
            listed = ", ".join(f"{t} [{c.schema_name}]" for t, c in sorted(rec.channels.items())) or "none"
            raise PipelineError(f"{path}: no image channel (channels: {listed}); "
                                f"supported: {', '.join(IMAGE_SCHEMAS)}")
        if len(topics) > 1:
            raise PipelineError(f"{path}: several image channels ({', '.join(topics)}); pick one with --topic")
        topic = topics[0]
    info = rec.channel(topic)
    if info.schema_name not in IMAGE_SCHEMAS:
        raise PipelineError(f"{path}: channel {topic} is {info.schema_name!r}, not an image "
                            f"({', '.join(IMAGE_SCHEMAS)})")
    schema = info.schema_name
    decode = rec.decoder(topic) if schema.startswith("foxglove.") else None

    def frames() -> Iterator[SourceFrame]:
        for index, m in enumerate(rec.messages([topic])):
            where = f"{path} {topic} message {index}"
            try:
                if schema == ROS_COMPRESSED:
                    img = decode_compressed_image(m.data)
                    stamp, data, fmt = img.stamp_ns, img.data, _compressed_format(img.format, img.data)
                elif schema == ROS_RAW:
                    img = decode_image(m.data)
                    arr = raw_to_array(img.width, img.height, img.encoding, img.step, img.data,
                                       img.is_bigendian, where)
                    stamp, data, fmt = img.stamp_ns, encode_png(arr, where), "png"
                else:
                    assert decode is not None
                    pb = decode(m.data)
                    stamp = pb.timestamp.seconds * 1_000_000_000 + pb.timestamp.nanos
                    if schema == FOX_COMPRESSED:
                        data, fmt = pb.data, _compressed_format(pb.format, pb.data)
                    else:
                        arr = raw_to_array(pb.width, pb.height, pb.encoding, pb.step, pb.data, False, where)
                        data, fmt = encode_png(arr, where), "png"
            except CdrError as exc:
                raise PipelineError(f"{where}: {exc}") from None
            yield SourceFrame(index, f"{topic}#{index}", bytes(data), fmt, stamp if stamp > 0 else m.log_time)

    return rec, topic, frames()
