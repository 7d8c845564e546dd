"""``pipeline ingest``: frames from a folder, video or bag, validated and recorded with their times.

Writes ``/camera/image`` (``foxglove.CompressedImage``, original bytes, ``log_time`` = sensor time),
``/groundtruth/pose`` (``foxglove.PoseInFrame``) when ground truth is given, and provenance.
Nothing is recorded under the final name unless every frame checked out.

Imported odometry (``--odometry FILE``, pipeline.sources.odometry) is written as ``/vo/odometry``
(``VoOdometry``) and ``/vo/pose`` (``PoseInFrame``), the channels the cells and the map read, with channel
metadata ``source=import``; ``pipeline run REC --stages hdcn,gcn,expmap`` then runs on it. With images it is
sampled at each image's time (pose i of a KITTI file belongs to image i); without images every pose is a
frame (indices 0..N-1, times from the file). Running ``vo`` on the recording later replaces both channels.
"""

from __future__ import annotations

import hashlib
import zlib
import json
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from pipeline import provenance, topics
from pipeline.errors import PipelineError
from pipeline.recording import RecordingWriter, check_output
from pipeline.sources import SourceFrame
from pipeline.sources import groundtruth as gtio
from pipeline.sources import odometry as odio
from pipeline.sources.bag import iter_bag
from pipeline.sources.folder import iter_files, list_images
from pipeline.sources.timestamps import (check_fps, check_time_ns, read_times, times_from_fps,
                                         times_from_names)
from pipeline.sources.video import VIDEO_SUFFIXES, iter_video
from schemas import CompressedImage, Pose, PoseInFrame, Quaternion, Vector3, VoOdometry

IMAGE_TOPIC = topics.CAMERA_IMAGE
GT_TOPIC = topics.GROUNDTRUTH_POSE
ODOMETRY_TOPIC = topics.VO_ODOMETRY  # the topic name the cells read (stages/hdcn.py, stages/gcn.py)
ODOMETRY_POSE_TOPIC = topics.VO_POSE
NOTHING_TO_INGEST = ("nothing to ingest: give a SOURCE (an image folder, a video or an .mcap bag) and/or "
                     "--odometry FILE --odometry-format tum|kitti|csv")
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
    odometry: Path | None = None
    """Odometry file to import as /vo/odometry and /vo/pose (pipeline.sources.odometry)."""
    odometry_format: str | None = None
    """tum, kitti or csv."""
    odometry_scale: float = odio.DEFAULT_SCALE
    """Grid cells per metre (trans_v and height_v)."""
    odometry_yaw: str = "heading"
    """heading (the body's orientation) or motion (the direction of travel)."""
    odometry_axes: str | None = None
    """robot, camera or zup-camera (tum, kitti); None: the format's default."""


@dataclass
class IngestResult:
    path: Path
    frames: int
    gt_frames: int
    skipped: list[dict[str, object]] = field(default_factory=list)
    width: int = 0
    height: int = 0
    odometry_frames: int = 0
    warnings: list[str] = field(default_factory=list)


def _png_damage(data: bytes) -> str | None:
    """Why a PNG's chunk structure is broken (a chunk CRC, a cut file), checked here so that libpng never
    sees it (libpng prints its own lines on stderr)."""
    pos = 8
    while pos + 12 <= len(data):
        length = int.from_bytes(data[pos:pos + 4], "big")
        kind = data[pos + 4:pos + 8]
        end = pos + 12 + length
        if not kind.isalpha():
            return "not a decodable image (its PNG chunks are damaged)"
        if end > len(data):
            return "truncated PNG (no IEND chunk)"
        if zlib.crc32(data[pos + 4:end - 4]) != int.from_bytes(data[end - 4:end], "big"):
            return f"not a decodable image (PNG chunk {kind.decode('ascii')} fails its CRC)"
        if kind == b"IEND":
            return None
        pos = end
    return "truncated PNG (no IEND chunk)"


def image_size(data: bytes, fmt: str) -> tuple[int, int] | str:
    """(height, width) of a decodable image, or why it is not one."""
    if not data:
        return fmt if fmt.startswith("unreadable") else "empty file"
    if fmt == "png":
        damage = _png_damage(data)
        if damage is not None:
            return damage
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
        elif opts.fps is not None:
            stamps, source = times_from_fps(len(paths), opts.fps), f"--fps {opts.fps:g}"
        else:
            named = times_from_names([p.stem for p in paths])
            hint = "pass --fps RATE (e.g. --fps 10) or --times FILE (KITTI times.txt or a TUM 't path' list)"
            if named is None:
                raise PipelineError(f"{folder}: {len(paths)} images but no timestamps: {hint}")
            if all(p.stem.isdigit() for p in paths):
                # KITTI's 000000.png are frame numbers: read as seconds they would silently make 1 Hz.
                raise PipelineError(f"{folder}: {len(paths)} images named by whole numbers ({paths[0].name} .. "
                                    f"{paths[-1].name}), frame numbers rather than times in seconds (TUM names "
                                    f"such as 1305031102.175304.png are times): {hint}")
            stamps, source = named, "numeric file names"
    frames = (SourceFrame(f.index, f.name, f.data, f.format, stamps[f.index])
              for f in iter_files(paths, opts.skip_bad))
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
    fps = check_fps(opts.fps) if opts.fps is not None else 0.0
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


def _check_options(source: Path | None, opts: IngestOptions) -> None:
    if opts.every < 1:
        raise PipelineError(f"--every must be at least 1, got {opts.every}")
    if opts.gt is not None and opts.gt_format not in gtio.GT_FORMATS:
        raise PipelineError(f"--gt needs --gt-format {' or '.join(gtio.GT_FORMATS)}")
    if opts.odometry is None:
        if source is None:
            raise PipelineError(NOTHING_TO_INGEST)
        if opts.odometry_format is not None or opts.odometry_axes is not None:
            raise PipelineError("--odometry-format and --odometry-axes need --odometry FILE")
        return
    if opts.odometry_format is None:
        raise PipelineError(f"--odometry needs --odometry-format {', '.join(odio.ODOMETRY_FORMATS)}")
    if opts.odometry_format not in odio.ODOMETRY_FORMATS:
        raise PipelineError(f"unknown odometry format {opts.odometry_format!r} "
                            f"(formats: {', '.join(odio.ODOMETRY_FORMATS)})")
    if source is None:
        if opts.topic:
            raise PipelineError("--topic picks the image channel of an MCAP SOURCE; there is no SOURCE")
        if opts.odometry_format != "kitti" and (opts.times or opts.fps):
            raise PipelineError(f"{opts.odometry_format} odometry carries its own times; --times and --fps are "
                                f"for images or KITTI odometry")


def _read_track(source: Path | None, opts: IngestOptions) -> odio.PlanarTrack:
    assert opts.odometry is not None and opts.odometry_format is not None
    track = odio.read_odometry(opts.odometry, opts.odometry_format, opts.odometry_axes)
    if track.times_ns is not None or source is not None:
        return track  # with images, KITTI pose i belongs to image i
    if opts.times:
        return odio.with_times(track, read_times(opts.times).times_ns, f"times file {Path(opts.times).name}")
    if opts.fps is not None:
        return odio.with_times(track, times_from_fps(len(track), opts.fps), f"--fps {opts.fps:g}")
    raise PipelineError(f"{opts.odometry}: KITTI poses have no times: pass --times FILE (KITTI times.txt, one "
                        f"line per pose) or --fps RATE (e.g. --fps 10)")


class _Writer:
    """Ground truth and odometry of each recorded frame, shared by image and odometry-only ingests."""

    def __init__(self, out: RecordingWriter, opts: IngestOptions, track: odio.PlanarTrack | None,
                 kitti: np.ndarray | None, tum: tuple[np.ndarray, np.ndarray] | None) -> None:
        self.out, self.opts, self.track, self.kitti, self.tum = out, opts, track, kitti, tum
        self.max_gap = round(opts.gt_max_gap_s * 1e9)
        self.gt_frames = self.odometry_frames = 0
        self.converter = odio.OdometryConverter(opts.odometry_scale, opts.odometry_yaw) if track else None
        if opts.gt is not None:
            out.add_channel(GT_TOPIC, PoseInFrame, metadata={"format": str(opts.gt_format), "file": str(opts.gt)})
        if track is not None:
            meta = {"source": "import", "file": str(opts.odometry), "format": track.format,
                    "axes": track.axes, "yaw": opts.odometry_yaw, "scale": repr(float(opts.odometry_scale))}
            out.add_channel(ODOMETRY_TOPIC, VoOdometry, metadata=meta)
            out.add_channel(ODOMETRY_POSE_TOPIC, PoseInFrame, metadata=meta)

    def frame(self, index: int, t_ns: int, sample: np.ndarray | None) -> None:
        pose = None
        if self.kitti is not None:
            pose = self.kitti[index]
        elif self.tum is not None:
            pose = gtio.interpolate(self.tum[0], self.tum[1], t_ns, self.max_gap)
        if pose is not None:
            self.out.write(GT_TOPIC, PoseInFrame(t_ns, GT_FRAME_IDS[str(self.opts.gt_format)], Pose(
                Vector3(*map(float, pose[:3])), Quaternion(*map(float, pose[3:])))), index, t_ns)
            self.gt_frames += 1
        if sample is not None:
            assert self.converter is not None
            odo, odo_pose = self.converter.step(index, t_ns, sample)
            self.out.write(ODOMETRY_TOPIC, odo, index, t_ns)
            self.out.write(ODOMETRY_POSE_TOPIC, odo_pose, index, t_ns)
            self.odometry_frames += 1

    def sample(self, index: int, t_ns: int) -> np.ndarray | None:
        """The track at an image: by index for KITTI poses without times, else by time (None outside)."""
        track = self.track
        if track is None:
            return None
        if track.times_ns is None:
            if index >= len(track):
                raise PipelineError(f"{track.path} has {len(track)} poses; the source has more frames "
                                    f"(KITTI odometry needs one pose per image)")
            return track.xyzh[index].copy()
        return track.at(t_ns)

    def metadata(self, opts: IngestOptions) -> dict[str, str]:
        track = self.track
        if track is None:
            return {}
        return {
            "odometry_file": str(opts.odometry),
            "odometry_format": track.format,
            "odometry_axes": track.axes,
            "odometry_yaw": opts.odometry_yaw,
            "odometry_scale": repr(float(opts.odometry_scale)),
            "odometry_time_source": track.time_source,
            "odometry_poses": str(len(track)),
            "odometry_frames": str(self.odometry_frames),
            "odometry_sha256": hashlib.sha256(Path(track.path).read_bytes()).hexdigest(),
        }

    def warnings(self) -> list[str]:
        if self.converter is None or self.track is None:
            return []
        return self.converter.warnings(self.track.path, self.track.axes)


def _read_gt(opts: IngestOptions, total: int | None, unit: str = "image"
             ) -> tuple[np.ndarray | None, tuple[np.ndarray, np.ndarray] | None]:
    if opts.gt is None:
        return None, None
    if opts.gt_format == "kitti":
        kitti = gtio.read_kitti(opts.gt)
        if total is not None and len(kitti) != total:
            raise PipelineError(f"{opts.gt} has {len(kitti)} poses but the source has {total} {unit}s; "
                                f"KITTI ground truth needs one pose per {unit}")
        return kitti, None
    return None, gtio.read_tum(opts.gt)


def _ingest_odometry_only(out_path: Path, opts: IngestOptions, force: bool, command: str,
                          progress: Callable[[int], None] | None) -> IngestResult:
    """Every pose (every --every-th) is a frame; frame indices are the poses' positions in the file."""
    assert opts.odometry is not None
    track = _read_track(None, opts)
    assert track.times_ns is not None
    kitti, tum = _read_gt(opts, len(track), "odometry pose")
    result = IngestResult(out_path, 0, 0)
    manifest = hashlib.sha256()
    with RecordingWriter(out_path, force=force) as out:
        out.add_metadata(provenance.RUN, provenance.run_record(command))
        w = _Writer(out, opts, track, kitti, tum)
        for index in range(0, len(track), opts.every):
            t_ns = check_time_ns(int(track.times_ns[index]), f"{track.path}: pose {index + 1}")
            w.frame(index, t_ns, track.xyzh[index])
            manifest.update(f"{index} {t_ns} ".encode())
            result.frames += 1
            if progress is not None:
                progress(1)
        result.gt_frames, result.odometry_frames = w.gt_frames, w.odometry_frames
        result.warnings = w.warnings()
        out.add_metadata(provenance.SOURCE, {
            "kind": "odometry",
            "path": str(opts.odometry),
            "name": Path(opts.odometry).name,
            "frames": str(result.frames),
            "source_frames": str(len(track)),
            "every": str(opts.every),
            "width": "0",
            "height": "0",
            "time_source": track.time_source,
            "gt_file": str(opts.gt or ""),
            "gt_format": str(opts.gt_format or "") if opts.gt else "",
            "gt_frames": str(result.gt_frames),
            "skipped": "[]",
            "manifest_sha256": manifest.hexdigest(),
            **w.metadata(opts),
        })
    return result


def ingest(source: Path | None, out_path: Path, opts: IngestOptions, *, force: bool = False, command: str = "",
           progress: Callable[[int], None] | None = None) -> IngestResult:
    """Record ``source`` (images) and/or ``opts.odometry`` at ``out_path``; see the module docstring."""
    out_path = Path(out_path)
    _check_options(source, opts)
    check_output(out_path, force)
    if source is None:
        return _ingest_odometry_only(out_path, opts, force, command, progress)
    source = Path(source)
    total: int | None = None
    bag = None
    video_notes: list[str] = []
    if source.is_dir():
        kind = "image_folder"
        time_source, frames, total = _folder_frames(source, opts)
    elif source.suffix.lower() == ".mcap":
        kind = "mcap"
        bag, topic, frames = iter_bag(source, opts.topic)
        if bag.recovery:
            raise PipelineError(f"{bag.recovery}; refusing to ingest a damaged bag")
        time_source, frames = _retime(frames, opts, 0.0, f"message stamps of {topic}")
    elif source.suffix.lower() in VIDEO_SUFFIXES:
        kind = "video"
        fps, frames = iter_video(source, video_notes)
        time_source, frames = _retime(frames, opts, fps, "video container stamps")
    elif source.exists():
        raise PipelineError(f"{source}: not a folder, an .mcap bag or a video ({', '.join(VIDEO_SUFFIXES)})")
    else:
        raise PipelineError(f"{source}: no such file or folder")

    kitti, tum = _read_gt(opts, total)
    track = _read_track(source, opts) if opts.odometry is not None else None
    if track is not None and track.times_ns is None and total is not None and len(track) != total:
        raise PipelineError(f"{track.path} has {len(track)} poses but {source} has {total} images; "
                            f"KITTI odometry needs one pose per image")

    result = IngestResult(out_path, 0, 0)
    manifest = hashlib.sha256()
    first_name = ""
    first_t: int | None = None
    last_t: int | None = None
    last_name = ""
    seen_count = 0
    with RecordingWriter(out_path, force=force) as out:
        out.add_metadata(provenance.RUN, provenance.run_record(command))
        out.add_channel(IMAGE_TOPIC, CompressedImage, metadata={"source": str(source)})
        w = _Writer(out, opts, track, kitti, tum)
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
            check_time_ns(f.t_ns, f"{f.name} (frame {f.index}, {time_source})")
            if last_t is not None and f.t_ns <= last_t:
                word = "duplicate" if f.t_ns == last_t else "decreasing"
                raise PipelineError(f"{word} timestamps: {f.name} (frame {f.index}) at {f.t_ns / 1e9:.9f} s "
                                    f"follows {last_name} at {last_t / 1e9:.9f} s ({time_source})")
            first_t = f.t_ns if first_t is None else first_t
            last_t, last_name = f.t_ns, f.name
            out.write(IMAGE_TOPIC, CompressedImage(f.t_ns, opts.camera_frame_id, f.data, f.format),
                      f.index, f.t_ns)
            manifest.update(f"{f.index} {f.t_ns} {f.name} ".encode())
            manifest.update(hashlib.sha256(f.data).digest())
            w.frame(f.index, f.t_ns, w.sample(f.index, f.t_ns))
            result.frames += 1
            if progress is not None:
                progress(1)
        if bag is not None and bag.recovery:  # a damaged chunk met while reading the bag
            raise PipelineError(f"{bag.recovery}; refusing to ingest a damaged bag")
        if kitti is not None and seen_count != len(kitti):
            raise PipelineError(f"{opts.gt} has {len(kitti)} poses but the source has {seen_count} frames")
        if track is not None and track.times_ns is None and seen_count != len(track):
            raise PipelineError(f"{track.path} has {len(track)} poses but the source has {seen_count} frames; "
                                f"KITTI odometry needs one pose per image")
        if result.frames == 0:
            raise PipelineError(f"{source}: every frame was skipped as unreadable; nothing to record")
        if track is not None and w.odometry_frames == 0:
            assert first_t is not None and last_t is not None
            raise PipelineError(f"{track.path} covers {track.time_range()} but the images cover "
                                f"{first_t / 1e9:.6f} .. {last_t / 1e9:.6f} s ({time_source}): no image time "
                                f"falls inside the odometry (are both on the same clock?)")
        result.gt_frames, result.odometry_frames = w.gt_frames, w.odometry_frames
        result.warnings = video_notes + w.warnings()
        if track is not None and w.odometry_frames < result.frames:
            result.warnings.append(f"{track.path} covers {track.time_range()}: {result.frames - w.odometry_frames} "
                                   f"of {result.frames} images fall outside it and have no odometry")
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
            **w.metadata(opts),
        })
    return result
