"""Exclusive, atomic output files: the one way every command writes what it produces.

A writer never opens its final path. It creates a temporary file of its own beside it
(``.NAME.<random>.partial``, ``O_CREAT | O_EXCL | O_NOFOLLOW``, so two writers never share one and a
planted link is never written through), ``fsync``\\ s it and renames it over the final name. Every
failure path removes that temporary file; only an interrupted recording keeps what it wrote, moved to
``NAME.partial`` when that name is free. An output that is a symbolic link is refused, as is an
existing one without ``--force``. ``atomic_path`` serves libraries that write by file name,
``save_figure`` matplotlib figures, and ``NewFolder`` a folder of files (``pipeline synth``).
"""

from __future__ import annotations

import errno
import os
import re
import secrets
import shutil
import tempfile
from collections.abc import Callable, Iterator
from concurrent.futures import Future, ThreadPoolExecutor
from contextlib import contextmanager
from pathlib import Path
from typing import IO, Any

from pipeline.errors import PipelineError

_SHA256 = re.compile(r"[0-9a-f]{64}")


class OutputExistsError(PipelineError):
    pass


def partial_path(path: Path) -> Path:
    """Where an interrupted recording's data is kept (``NAME.partial``)."""
    path = Path(path)
    return path.with_name(path.name + ".partial")


def check_sha256(value: str, what: str) -> str:
    """A sha256 read from a file, before it becomes part of a path: exactly 64 lowercase hex digits."""
    if not isinstance(value, str) or not _SHA256.fullmatch(value):
        raise PipelineError(f"{what}: {value!r} is not a sha256 (64 hex digits); refusing to use it in a path")
    return value


def check_output(path: Path, force: bool) -> None:
    """Refuse to clobber or to write through a link: an existing output, a link at its name, or the
    partial file an interrupted run left behind (it holds everything that run recorded) need ``--force``;
    a link is refused even then."""
    path = Path(path)
    if path.is_symlink():
        raise OutputExistsError(f"{path} is a symbolic link; refusing to write through it (remove it or "
                                f"choose another output)")
    if path.is_dir():
        raise OutputExistsError(f"{path} is a folder, not a file")
    if path.exists() and not force:
        raise OutputExistsError(f"{path} already exists; pass --force to overwrite it")
    partial = partial_path(path)
    if (partial.exists() or partial.is_symlink()) and not force:
        raise OutputExistsError(f"{partial} exists, left by an interrupted run (`pipeline inspect` reads it); "
                                f"move it away or pass --force to overwrite it")


def os_error(path: Path, exc: OSError) -> PipelineError:
    """One line for a failed write: a full disk, a file-size limit, a read-only folder."""
    reason = {errno.ENOSPC: "the disk is full", errno.EFBIG: "the file-size limit was reached",
              errno.EACCES: "permission denied", errno.EROFS: "the file system is read-only",
              errno.EPERM: "permission denied"}.get(exc.errno or 0, exc.strerror or str(exc))
    return PipelineError(f"cannot write {path}: {reason}")


@contextmanager
def _undone_on_error(undo: Callable[[], None], path: Path) -> Iterator[None]:
    """Run ``undo`` (remove a temporary file or folder) when the block fails; an OSError becomes one line."""
    try:
        yield
    except OSError as exc:
        undo()
        raise os_error(path, exc) from None
    except BaseException:
        undo()
        raise


class TempFile:
    """A temporary file of one writer beside ``final``; ``commit`` renames it, ``discard`` removes it."""

    def __init__(self, final: Path, binary: bool = True) -> None:
        self.final = Path(final)
        folder = self.final.parent
        try:
            folder.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise os_error(self.final, exc) from None
        flags = os.O_WRONLY | os.O_CREAT | os.O_EXCL | getattr(os, "O_NOFOLLOW", 0) | getattr(os, "O_CLOEXEC", 0)
        for _attempt in range(16):
            tmp = folder / f".{self.final.name}.{secrets.token_hex(6)}.partial"
            try:
                fd = os.open(tmp, flags, 0o666)
                break
            except FileExistsError:
                continue
            except OSError as exc:
                raise os_error(self.final, exc) from None
        else:  # pragma: no cover - 16 collisions of 48 random bits
            raise PipelineError(f"cannot create a temporary file beside {self.final}")
        self.path = tmp
        self.file: IO[Any] = os.fdopen(fd, "wb" if binary else "w", **({} if binary else {"newline": ""}))
        self.done = False

    def _sync_close(self) -> None:
        if self.file.closed:  # written by another library (rerun's file sink) through the path
            fd = os.open(self.path, os.O_RDONLY | getattr(os, "O_NOFOLLOW", 0))
            try:
                os.fsync(fd)
            finally:
                os.close(fd)
            return
        self.file.flush()
        os.fsync(self.file.fileno())
        self.file.close()

    def commit(self) -> Path:
        """fsync, then rename over the final name (a link there is replaced, never followed)."""
        with _undone_on_error(self.discard, self.final):
            self._sync_close()
            if self.final.is_symlink():
                raise OutputExistsError(f"{self.final} became a symbolic link while writing; refusing it")
            os.replace(self.path, self.final)
        self.done = True
        _sync_folder(self.final.parent)
        return self.final

    def keep_as_partial(self) -> Path:
        """Keep what was written (an interrupted recording) as ``NAME.partial`` if that name is free,
        else under the temporary name; returns where it is."""
        try:
            self._sync_close()
        except (OSError, ValueError):
            pass
        self.done = True
        target = partial_path(self.final)
        try:
            os.link(self.path, target)  # exclusive: never replaces another run's partial file
        except OSError:
            return self.path
        self.path.unlink(missing_ok=True)
        return target

    def discard(self) -> None:
        try:
            self.file.close()
        except (OSError, ValueError):
            pass
        self.path.unlink(missing_ok=True)
        self.done = True


def _sync_folder(folder: Path) -> None:
    try:
        fd = os.open(folder, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def remove_stale_partial(final: Path) -> None:
    """After a forced write succeeded: the old interrupted run's partial file is superseded (a link
    there is removed, never followed)."""
    partial_path(final).unlink(missing_ok=True)


@contextmanager
def _written(path: Path, force: bool, checked: bool, binary: bool) -> Iterator[TempFile]:
    """A temporary file for ``path``, committed when the block ends and removed on any error."""
    path = Path(path)
    if not checked:
        check_output(path, force)
    tmp = TempFile(path, binary=binary)
    with _undone_on_error(tmp.discard, path):
        yield tmp
    tmp.commit()
    if force:
        remove_stale_partial(path)


@contextmanager
def atomic_output(path: Path, *, force: bool = False, binary: bool = False, checked: bool = False
                  ) -> Iterator[IO[Any]]:
    """Write ``path`` all at once or not at all: yields the temporary file; on any error it is removed."""
    with _written(path, force, checked, binary) as tmp:
        yield tmp.file


@contextmanager
def atomic_path(path: Path, *, force: bool = False, checked: bool = False) -> Iterator[Path]:
    """For a library that writes a file by name (torch's ONNX export, zipfile): yields this writer's
    own temporary path (created empty and exclusively, so no link stands there) to write; it is
    fsynced and renamed over ``path`` when the block ends, removed on any failure."""
    with _written(path, force, checked, binary=True) as tmp:
        tmp.file.close()
        yield tmp.path


def save_figure(fig: Any, path: Path, **savefig: Any) -> Path:
    """A matplotlib figure written atomically over ``path`` (a figure is replaced, a link refused);
    the format is the file name's suffix unless ``format=`` says otherwise."""
    path = Path(path)
    savefig.setdefault("format", path.suffix.lower()[1:] or "png")
    with atomic_output(path, force=True, binary=True) as f:
        fig.savefig(f, **savefig)
    return path


def write_bytes(path: Path, data: bytes, *, force: bool = False) -> Path:
    with atomic_output(path, force=force, binary=True) as f:
        f.write(data)
    return Path(path)


def write_text(path: Path, text: str, *, force: bool = False) -> Path:
    with atomic_output(path, force=force) as f:
        f.write(text)
    return Path(path)


@contextmanager
def atomic_outputs(paths: list[Path], *, force: bool = False) -> Iterator[list[IO[Any]]]:
    """Several outputs that appear together or not at all (eval's --json, --export-tum files): all
    are checked first, written to temporary files, and renamed only when every one was written."""
    for p in paths:
        check_output(p, force)
    temps: list[TempFile] = []
    try:
        for p in paths:
            temps.append(TempFile(p, binary=False))
        yield [t.file for t in temps]
        for t in temps:
            t._sync_close()
    except OSError as exc:
        for t in temps:
            t.discard()
        raise os_error(paths[len(temps) - 1] if temps else paths[0], exc) from None
    except BaseException:
        for t in temps:
            t.discard()
        raise
    for t in temps:
        if t.final.is_symlink():
            for u in temps:
                u.path.unlink(missing_ok=True)
            raise OutputExistsError(f"{t.final} became a symbolic link while writing; refusing it")
    for i, t in enumerate(temps):
        try:
            os.replace(t.path, t.final)
        except OSError as exc:
            for u in temps[i:]:
                u.discard()
            raise os_error(t.final, exc) from None
        t.done = True
    if force:
        for p in paths:
            remove_stale_partial(p)


def write_texts(items: list[tuple[Path, str]], *, force: bool = False) -> list[Path]:
    """Several text files that appear together or not at all (checked first, then written)."""
    paths = [Path(p) for p, _ in items]
    with atomic_outputs(paths, force=force) as files:
        for f, (_p, text) in zip(files, items):
            f.write(text)
    return paths


class NewFolder:
    """A folder that appears under its final name only when every file in it is written: a private
    temporary folder beside it (unique per writer), each file created exclusively (``O_EXCL |
    O_NOFOLLOW``) and fsynced on a helper thread (overlapping the caller's own work; fsync releases
    the GIL), the folder fsynced, then renamed. ``discard`` (and any failure of ``commit``) removes it."""

    def __init__(self, final: Path) -> None:
        self.final = Path(final)
        parent = self.final.resolve().parent
        try:
            self.path = Path(tempfile.mkdtemp(prefix=f".{self.final.name}.", suffix=".partial", dir=parent))
        except OSError as exc:
            raise os_error(self.final, exc) from None
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(self.path, 0o777 & ~umask)  # mkdtemp makes it private; the result is an ordinary folder
        self._sync = ThreadPoolExecutor(1, thread_name_prefix="fsync")
        self._pending: list[Future[None]] = []

    def write(self, name: str, data: bytes) -> None:
        target = self.path / name
        flags = os.O_WRONLY | os.O_CREAT | os.O_EXCL | getattr(os, "O_NOFOLLOW", 0) | getattr(os, "O_CLOEXEC", 0)
        try:
            fd = os.open(target, flags, 0o666)
        except OSError as exc:
            raise os_error(target, exc) from None
        try:
            view = memoryview(data)
            while view:
                view = view[os.write(fd, view):]
        except BaseException as exc:
            os.close(fd)
            if isinstance(exc, OSError):
                raise os_error(target, exc) from None
            raise
        self._pending.append(self._sync.submit(_fsync_close, fd))
        if len(self._pending) > 64:  # bound the open descriptors
            self._pending.pop(0).result()

    def _drain(self) -> None:
        pending, self._pending = self._pending, []
        errors = []
        for f in pending:
            try:
                f.result()
            except OSError as exc:
                errors.append(exc)
        self._sync.shutdown()
        if errors:
            raise os_error(self.final, errors[0])

    def commit(self, replace: bool) -> Path:
        """Rename the finished folder to the final name; with ``replace`` what is there (an existing
        folder or file, or a link, never followed) is moved aside first and removed after."""
        old: Path | None = None
        with _undone_on_error(self.discard, self.final):
            self._drain()
            _sync_folder(self.path)
            if self.final.is_symlink() or self.final.exists():
                if self.final.is_dir() and not self.final.is_symlink() and not any(self.final.iterdir()):
                    self.final.rmdir()
                elif not replace:
                    raise OutputExistsError(f"{self.final} exists; pass --force to replace it")
                else:
                    old = self.final.with_name(f".{self.final.name}.{secrets.token_hex(6)}.old")
                    os.replace(self.final, old)  # a fresh random name: nothing else stands there
            try:
                os.replace(self.path, self.final)
            except BaseException:
                if old is not None:
                    os.replace(old, self.final)  # the old folder back under its name
                raise
        _sync_folder(self.final.parent)
        if old is not None:
            if old.is_dir() and not old.is_symlink():
                shutil.rmtree(old, ignore_errors=True)
            else:
                old.unlink(missing_ok=True)
        return self.final

    def discard(self) -> None:
        try:
            self._drain()
        except PipelineError:
            pass
        shutil.rmtree(self.path, ignore_errors=True)


def _fsync_close(fd: int) -> None:
    try:
        os.fsync(fd)
    finally:
        os.close(fd)
