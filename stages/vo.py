"""The ``vo`` stage: NeuroSLAM's scanline visual odometry over ``/camera/image``, its translation by
default from the floor's motion (``stages.ground_plane``).

The maths lives in ``stages.scanline_vo``; this adapter reads the frame's pixels (decoded once by the
runner), picks the ramp mode from the frame index (the frame index is the image's index in its source,
as NeuroSLAM's ``KEY_POINT_SET`` expects) and dead-reckons the pose the way NeuroSLAM's main loop does:
``yaw += dyaw; x += v cos(yaw); y += v sin(yaw); z += dz``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import ClassVar

from pipeline import topics
from pipeline.stage import FrameInputs, Port, StageError
from schemas import CompressedImage, Pose, PoseInFrame, Quaternion, Vector3, VoOdometry
from stages import scanline_vo as svo

ODOMETRY_TOPIC = topics.VO_ODOMETRY
POSE_TOPIC = topics.VO_POSE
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


class VoStage:
    name: ClassVar[str] = "vo"
    # 2: the translation defaults to the floor's (trans_source="ground"); a version-1 recording's params
    # have no trans_source, so replaying one takes the new default unless --set vo.trans_source=profile.
    # 3: on ramps the floor's step takes the grade under the camera and the grade in view, and the height
    # is the floor's rise (height_source="profile" keeps NeuroSLAM's height; the ramp step is new either way).
    VERSION: ClassVar[int] = 3
    Params: ClassVar[type] = svo.ScanlineVoParams
    inputs: ClassVar[tuple[Port, ...]] = (Port(topics.CAMERA_IMAGE, CompressedImage),)
    outputs: ClassVar[tuple[Port, ...]] = (Port(ODOMETRY_TOPIC, VoOdometry), Port(POSE_TOPIC, PoseInFrame))

    def setup(self, params: svo.ScanlineVoParams) -> svo.ScanlineVoParams:
        return params

    def init(self, ctx: svo.ScanlineVoParams) -> VoState:
        return VoState()

    def step(self, ctx: svo.ScanlineVoParams, state: VoState, inputs: FrameInputs
             ) -> tuple[VoState, dict[str, object]]:
        gray = inputs.gray(topics.CAMERA_IMAGE)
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
