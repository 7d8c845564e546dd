"""Image folders, in natural order (``img2`` before ``img10``), or in the order a times list gives."""

from __future__ import annotations

import re
from collections.abc import Iterator
from pathlib import Path

from pipeline.errors import PipelineError
from pipeline.sources import SourceFrame

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".jpe", ".bmp", ".dib", ".tif", ".tiff", ".pgm", ".ppm",
                  ".pbm", ".pnm", ".webp", ".jp2", ".sr", ".ras", ".exr", ".hdr", ".pic", ".avif")


def natural_key(name: str) -> list[object]:
    return [int(t) if t.isdigit() else t.lower() for t in re.split(r"(\d+)", name)]


def image_format(data: bytes, path: Path) -> str:
    """Format name as foxglove.CompressedImage spells it, from the bytes (the suffix only as fallback)."""
    if data.startswith(b"\x89PNG\r\n\x1a\n"):
        return "png"
    if data.startswith(b"\xff\xd8"):
        return "jpeg"
    if data[:4] == b"RIFF" and data[8:12] == b"WEBP":
        return "webp"
    suffix = path.suffix.lower().lstrip(".")
    return {"jpg": "jpeg", "jpe": "jpeg", "tif": "tiff"}.get(suffix, suffix)


def list_images(folder: Path) -> list[Path]:
    if not folder.is_dir():
        raise PipelineError(f"{folder}: not a folder")
    files = [p for p in folder.iterdir() if p.is_file() and not p.name.startswith(".")]
    images = sorted((p for p in files if p.suffix.lower() in IMAGE_SUFFIXES), key=lambda p: natural_key(p.name))
    if not images:
        what = f"{len(files)} files, none an image" if files else "it is empty"
        raise PipelineError(f"{folder}: no images found ({what}; looked for "
                            f"{', '.join(s for s in IMAGE_SUFFIXES[:6])}, ...)")
    return images


def iter_files(paths: list[Path], skip_unreadable: bool = False) -> Iterator[SourceFrame]:
    """The files' bytes in order. An unreadable file is an error, or with ``skip_unreadable`` a frame
    with no bytes (``pipeline.ingest`` then records it as skipped, with the reason in ``format``)."""
    for index, path in enumerate(paths):
        try:
            data = path.read_bytes()
        except OSError as exc:
            if skip_unreadable:
                yield SourceFrame(index, path.name, b"", f"unreadable ({exc.strerror or exc})")
                continue
            raise PipelineError(f"{path}: cannot read ({exc.strerror or exc}); pass --skip-bad to leave it "
                                f"out") from None
        yield SourceFrame(index, path.name, data, image_format(data, path))
