"""The ``vo`` stage: NeuroSLAM's scanline visual odometry over ``/camera/image``.

The maths lives in ``stages.scanline_vo``; this adapter decodes the image, picks the ramp mode from the
frame index (the frame index is the image's index in its source, as NeuroSLAM's ``KEY_POINT_SET``
expects) and dead-reckons the pose the way NeuroSLAM's main loop does:
``yaw += dyaw; x += v cos(yaw); y += v sin(yaw); z += dz``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import ClassVar

import cv2
import numpy as np

from pipeline.stage import FrameInputs, Port, StageError
from schemas import CompressedImage, Pose, PoseInFrame, Quaternion, Vector3, VoOdometry
from stages import scanline_vo as svo

ODOMETRY_TOPIC = "/vo/odometry"
POSE_TOPIC = "/vo/pose"
POSE_FRAME_ID = "odom"


@dataclass(frozen=True)
class VoState:
    """Kernels are built at the first frame, when the image size is known."""

    kernels: svo.ScanlineVoKernels | None = None
    shape: tuple[int, int] | None = None
    vo: svo.ScanlineVoState | None = None
    x: float = 0.0
    y: float = 0.0
    z: float = 0.0
    yaw: float = 0.0


_last_decoded: list[tuple[bytes, np.ndarray]] = []
"""The last image decoded and its pixels: vo and vt read the same /camera/image message each frame, and
the PNG decode (~2 ms) is the largest cost of a frame, so the second reader reuses the first's pixels.
A memo of a pure function keyed by the bytes object itself (identity, then equality), so it cannot
change a result; the array is read-only so no reader can alter what the other sees."""


def decode_gray(image: CompressedImage, frame: int, stage: str = "vo") -> np.ndarray:
    """The image as 8-bit grayscale, read-only; a clear error naming the stage and frame if it does not
    decode."""
    if _last_decoded:
        data, gray = _last_decoded[0]
        if data is image.data or data == image.data:
            return gray
    gray = cv2.imdecode(np.frombuffer(image.data, dtype=np.uint8), cv2.IMREAD_GRAYSCALE)
    if gray is None:
        raise StageError(f"stage {stage}: the {image.format or 'unknown'} image at frame {frame} cannot be decoded")
    gray.flags.writeable = False
    _last_decoded[:] = [(image.data, gray)]
    return gray


class VoStage:
    name: ClassVar[str] = "vo"
    VERSION: ClassVar[int] = 1
    Params: ClassVar[type] = svo.ScanlineVoParams
    inputs: ClassVar[tuple[Port, ...]] = (Port("/camera/image", CompressedImage),)
    outputs: ClassVar[tuple[Port, ...]] = (Port(ODOMETRY_TOPIC, VoOdometry), Port(POSE_TOPIC, PoseInFrame))

    def setup(self, params: svo.ScanlineVoParams) -> svo.ScanlineVoParams:
        return params

    def init(self, ctx: svo.ScanlineVoParams) -> VoState:
        return VoState()

    def step(self, ctx: svo.ScanlineVoParams, state: VoState, inputs: FrameInputs
             ) -> tuple[VoState, dict[str, object]]:
        image: CompressedImage = inputs["/camera/image"]
        gray = decode_gray(image, inputs.frame)
        kernels, vo_state = state.kernels, state.vo
        if kernels is None or vo_state is None:
            try:
                kernels = svo.build_kernels(ctx, gray.shape)
            except ValueError as exc:
                raise StageError(f"stage vo at frame {inputs.frame}: {exc}") from None
            vo_state = svo.init_state(kernels)
        elif gray.shape != state.shape:
            raise StageError(f"stage vo: image at frame {inputs.frame} is {gray.shape[1]}x{gray.shape[0]}, "
                             f"earlier frames were {state.shape[1]}x{state.shape[0]}")  # type: ignore[index]
        vo_state, r = svo.step(kernels, vo_state, gray, inputs.frame)
        yaw = state.yaw + r.yaw_rot_v_rad
        x = state.x + r.trans_v * math.cos(yaw)
        y = state.y + r.trans_v * math.sin(yaw)
        z = state.z + r.height_v
        odo = VoOdometry(
            frame=inputs.frame, timestamp=inputs.timestamp, trans_v=float(r.trans_v),
            yaw_rot_v_rad=float(r.yaw_rot_v_rad), height_v=float(r.height_v), mode=int(r.mode),
            yaw_offset_px=int(r.yaw_offset), yaw_score=float(r.yaw_score),
            height_offset_px=int(r.height_offset), height_score=float(r.height_score),
            trans_accepted=bool(r.trans_accepted), yaw_accepted=bool(r.yaw_accepted),
            height_accepted=bool(r.height_accepted))
        pose = PoseInFrame(inputs.timestamp, POSE_FRAME_ID,
                           Pose(Vector3(x, y, z), Quaternion.from_yaw(yaw)))
        new = VoState(kernels, tuple(gray.shape), vo_state, x, y, z, yaw)  # type: ignore[arg-type]
        return new, {ODOMETRY_TOPIC: odo, POSE_TOPIC: pose}
