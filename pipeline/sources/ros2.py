"""Just enough CDR to read ``sensor_msgs/msg/CompressedImage`` and ``sensor_msgs/msg/Image``.

ROS 2 bags serialise messages as XCDR1 (4-byte encapsulation header, then fields aligned to their
size relative to the end of that header). Only these two message layouts are needed, so they are
read directly instead of depending on a full ROS 2 type system.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass


class CdrError(ValueError):
    pass


class _Cdr:
    def __init__(self, data: bytes) -> None:
        if len(data) < 4:
            raise CdrError("message shorter than its CDR header")
        kind = data[1]
        if data[0] != 0 or kind not in (0, 1):
            raise CdrError(f"unsupported CDR encapsulation {data[:2].hex()}")
        self.end = "<" if kind == 1 else ">"
        self.buf = memoryview(data)[4:]
        self.pos = 0

    def _align(self, n: int) -> None:
        self.pos += (-self.pos) % n

    def _take(self, fmt: str, size: int) -> int:
        self._align(size)
        if self.pos + size > len(self.buf):
            raise CdrError("message is truncated")
        (value,) = struct.unpack_from(self.end + fmt, self.buf, self.pos)
        self.pos += size
        return value

    def u8(self) -> int:
        return self._take("B", 1)

    def i32(self) -> int:
        return self._take("i", 4)

    def u32(self) -> int:
        return self._take("I", 4)

    def string(self) -> str:
        n = self.u32()
        raw = self._bytes(n)
        return raw.rstrip(b"\x00").decode("utf-8", errors="replace")

    def _bytes(self, n: int) -> bytes:
        if self.pos + n > len(self.buf):
            raise CdrError("message is truncated")
        out = bytes(self.buf[self.pos:self.pos + n])
        self.pos += n
        return out

    def octets(self) -> bytes:
        return self._bytes(self.u32())


@dataclass(frozen=True)
class Ros2Image:
    stamp_ns: int
    frame_id: str
    format: str = ""
    data: bytes = b""
    height: int = 0
    width: int = 0
    encoding: str = ""
    is_bigendian: bool = False
    step: int = 0


def _header(r: _Cdr) -> tuple[int, str]:
    sec = r.i32()
    nsec = r.u32()
    return sec * 1_000_000_000 + nsec, r.string()


def decode_compressed_image(data: bytes) -> Ros2Image:
    r = _Cdr(data)
    stamp, frame_id = _header(r)
    fmt = r.string()
    return Ros2Image(stamp, frame_id, format=fmt, data=r.octets())


def decode_image(data: bytes) -> Ros2Image:
    r = _Cdr(data)
    stamp, frame_id = _header(r)
    height, width = r.u32(), r.u32()
    encoding = r.string()
    bigendian = bool(r.u8())
    step = r.u32()
    return Ros2Image(stamp, frame_id, data=r.octets(), height=height, width=width, encoding=encoding,
                     is_bigendian=bigendian, step=step)
