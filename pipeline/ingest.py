"""``pipeline ingest``: frames from a folder, video or bag, validated and recorded with their times.

Writes ``/camera/image`` (``foxglove.CompressedImage``, original bytes, ``log_time`` = sensor time),
``/groundtruth/pose`` (``foxglove.PoseInFrame``) when ground truth is given, and provenance.
Nothing is recorded under the final name unless every frame checked out.
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from pipeline import provenance
from pipeline.errors import PipelineError
from pipeline.recording import RecordingWriter, check_output
from pipeline.sources import SourceFrame
from pipeline.sources import groundtruth as gtio
from pipeline.sources.bag import iter_bag
from pipeline.sources.folder import iter_files, list_images
from pipeline.sources.timestamps import read_times, times_from_fps, times_from_names
from pipeline.sources.video import VIDEO_SUFFIXES, iter_video
from schemas import CompressedImage, Pose, PoseInFrame, Quaternion, Vector3

IMAGE_TOPIC = "/camera/image"
GT_TOPIC = "/groundtruth/pose"
GT_FRAME_IDS = {"kitti": "kitti_cam0", "tum": "tum_world"}


@dataclass(frozen=True)
class IngestOptions:
    """How to read a source. Times: ``times`` file, else the source's own stamps, else ``fps``."""

    times: Path | None = None
    fps: float | None = None
    gt: Path | None = None
    gt_format: str | None = None
    topic: str | None = None
    skip_bad: bool = False
    every: int = 1
    camera_frame_id: str = "camera"
    gt_max_gap_s: float = 0.2


@dataclass
class IngestResult:
    path: Path
    frames: int
    gt_frames: int
    skipped: list[dict[str, object]] = field(default_factory=list)
    width: int = 0
    height: int = 0


def image_size(data: bytes, fmt: str) -> tuple[int, int] | str:
    """(height, width) of a decodable image, or why it is not one."""
    if fmt == "png" and b"IEND" not in data[-16:]:
        return "truncated PNG (no IEND chunk)"
    if fmt == "jpeg" and b"\xff\xd9" not in data[-16:]:
        return "truncated JPEG (no end-of-image marker)"
    img = cv2.imdecode(np.frombuffer(data, dtype=np.uint8), cv2.IMREAD_UNCHANGED)
    if img is None:
        return "not a decodable image"
    return int(img.shape[0]), int(img.shape[1])


def _folder_frames(folder: Path, opts: IngestOptions) -> tuple[str, Iterator[SourceFrame], int | None]:
    times = read_times(opts.times) if opts.times else None
    if times is not None and times.images is not None:
        paths = []
        for rel in times.images:
            cand = [(times.path.parent / rel), (folder / rel), (folder / Path(rel).name)]
            found = next((c for c in cand if c.is_file()), None)
            if found is None:
                raise PipelineError(f"{times.path}: image {rel} is not in {folder}")
            paths.append(found)
        stamps, source = times.times_ns, f"times list {times.path.name}"
    else:
        paths = list_images(folder)
        if times is not None:
            if len(times.times_ns) != len(paths):
                raise PipelineError(f"{times.path} has {len(times.times_ns)} timestamps but {folder} "
                                    f"has {len(paths)} images")
            stamps, source = times.times_ns, f"times file {times.path.name}"
        elif opts.fps:
            stamps, source = times_from_fps(len(paths), opts.fps), f"--fps {opts.fps:g}"
        else:
            named = times_from_names([p.stem for p in paths])
            if named is None:
                raise PipelineError(f"{folder}: {len(paths)} images but no timestamps: pass --fps RATE "
                                    f"(e.g. --fps 10) or --times FILE (KITTI times.txt or a TUM 't path' list)")
            stamps, source = named, "numeric file names"
    frames = (SourceFrame(f.index, f.name, f.data, f.format, stamps[f.index]) for f in iter_files(paths))
    return source, frames, len(paths)


def _retime(frames: Iterator[SourceFrame], opts: IngestOptions, default_fps: float, own: str
            ) -> tuple[str, Iterator[SourceFrame]]:
    """Times for streamed sources: a times file or --fps override the source's own stamps."""
    if opts.times:
        times = read_times(opts.times).times_ns

        def from_file() -> Iterator[SourceFrame]:
            for f in frames:
                if f.index >= len(times):
                    raise PipelineError(f"{opts.times} has {len(times)} timestamps; the source has more frames")
                yield SourceFrame(f.index, f.name, f.data, f.format, times[f.index])

        return f"times file {Path(opts.times).name}", from_file()
    fps = opts.fps or 0.0
    if fps:
        return f"--fps {fps:g}", (SourceFrame(f.index, f.name, f.data, f.format, round(f.index * 1e9 / fps))
                                  for f in frames)

    def own_or_rate() -> Iterator[SourceFrame]:
        for f in frames:
            t = f.t_ns
            if t is None:
                if not default_fps:
                    raise PipelineError(f"{f.name}: the source has no timestamp for this frame; pass --fps "
                                        f"or --times")
                t = round(f.index * 1e9 / default_fps)
            yield SourceFrame(f.index, f.name, f.data, f.format, t)

    return own, own_or_rate()


def ingest(source: Path, out_path: Path, opts: IngestOptions, *, force: bool = False, command: str = "",
           progress: Callable[[int], None] | None = None) -> IngestResult:
    source = Path(source)
    out_path = Path(out_path)
    check_output(out_path, force)
    if opts.every < 1:
        raise PipelineError(f"--every must be at least 1, got {opts.every}")
    if opts.gt is not None and opts.gt_format not in gtio.GT_FORMATS:
        raise PipelineError(f"--gt needs --gt-format {' or '.join(gtio.GT_FORMATS)}")
    total: int | None = None
    if source.is_dir():
        kind = "image_folder"
        time_source, frames, total = _folder_frames(source, opts)
    elif source.suffix.lower() == ".mcap":
        kind = "mcap"
        _rec, topic, frames = iter_bag(source, opts.topic)
        if _rec.recovery:
            raise PipelineError(f"{_rec.recovery}; refusing to ingest a damaged bag")
        time_source, frames = _retime(frames, opts, 0.0, f"message stamps of {topic}")
    elif source.suffix.lower() in VIDEO_SUFFIXES:
        kind = "video"
        fps, frames = iter_video(source)
        time_source, frames = _retime(frames, opts, fps, "video container stamps")
    elif source.exists():
        raise PipelineError(f"{source}: not a folder, an .mcap bag or a video ({', '.join(VIDEO_SUFFIXES)})")
    else:
        raise PipelineError(f"{source}: no such file or folder")

    kitti = tum = None
    if opts.gt is not None:
        if opts.gt_format == "kitti":
            kitti = gtio.read_kitti(opts.gt)
            if total is not None and len(kitti) != total:
                raise PipelineError(f"{opts.gt} has {len(kitti)} poses but the source has {total} images; "
                                    f"KITTI ground truth needs one pose per image")
        else:
            tum = gtio.read_tum(opts.gt)

    result = IngestResult(out_path, 0, 0)
    manifest = hashlib.sha256()
    max_gap = round(opts.gt_max_gap_s * 1e9)
    first_name = ""
    last_t: int | None = None
    last_name = ""
    seen_count = 0
    with RecordingWriter(out_path, force=force) as out:
        out.add_metadata(provenance.RUN, provenance.run_record(command))
        out.add_channel(IMAGE_TOPIC, CompressedImage, metadata={"source": str(source)})
        if opts.gt is not None:
            out.add_channel(GT_TOPIC, PoseInFrame, metadata={"format": str(opts.gt_format),
                                                            "file": str(opts.gt)})
        for f in frames:
            seen_count = f.index + 1
            if kitti is not None and f.index >= len(kitti):
                raise PipelineError(f"{opts.gt} has {len(kitti)} poses; the source has more frames")
            if f.index % opts.every:
                continue
            size = image_size(f.data, f.format)
            if isinstance(size, str):
                if opts.skip_bad:
                    result.skipped.append({"index": f.index, "name": f.name, "reason": size})
                    continue
                raise PipelineError(f"{f.name} (frame {f.index}): {size}; pass --skip-bad to leave it out")
            if not result.frames:
                result.height, result.width = size
                first_name = f.name
            elif size != (result.height, result.width):
                raise PipelineError(f"mixed image sizes: {first_name} is {result.width}x{result.height}, "
                                    f"{f.name} (frame {f.index}) is {size[1]}x{size[0]}")
            assert f.t_ns is not None
            if last_t is not None and f.t_ns <= last_t:
                word = "duplicate" if f.t_ns == last_t else "decreasing"
                raise PipelineError(f"{word} timestamps: {f.name} (frame {f.index}) at {f.t_ns / 1e9:.9f} s "
                                    f"follows {last_name} at {last_t / 1e9:.9f} s ({time_source})")
            last_t, last_name = f.t_ns, f.name
            out.write(IMAGE_TOPIC, CompressedImage(f.t_ns, opts.camera_frame_id, f.data, f.format),
                      f.index, f.t_ns)
            manifest.update(f"{f.index} {f.t_ns} {f.name} ".encode())
            manifest.update(hashlib.sha256(f.data).digest())
            pose = None
            if kitti is not None:
                pose = kitti[f.index]
            elif tum is not None:
                pose = gtio.interpolate(tum[0], tum[1], f.t_ns, max_gap)
            if pose is not None:
                out.write(GT_TOPIC, PoseInFrame(f.t_ns, GT_FRAME_IDS[str(opts.gt_format)], Pose(
                    Vector3(*map(float, pose[:3])), Quaternion(*map(float, pose[3:])))), f.index, f.t_ns)
                result.gt_frames += 1
            result.frames += 1
            if progress is not None:
                progress(1)
        if kitti is not None and seen_count != len(kitti):
            raise PipelineError(f"{opts.gt} has {len(kitti)} poses but the source has {seen_count} frames")
        if result.frames == 0:
            raise PipelineError(f"{source}: every frame was skipped as unreadable; nothing to record")
        out.add_metadata(provenance.SOURCE, {
            "kind": kind,
            "path": str(source),
            "name": source.name,
            "frames": str(result.frames),
            "source_frames": str(seen_count),
            "every": str(opts.every),
            "width": str(result.width),
            "height": str(result.height),
            "time_source": time_source,
            "gt_file": str(opts.gt or ""),
            "gt_format": str(opts.gt_format or "") if opts.gt else "",
            "gt_frames": str(result.gt_frames),
            "skipped": json.dumps(result.skipped),
            "manifest_sha256": manifest.hexdigest(),
        })
    return result
