"""Writing movie files: H.264 MP4 through imageio's ffmpeg plugin, or GIF through pillow.

Every file is written beside its destination and renamed into place, so an interrupted or
failed write leaves any earlier file as it was. A failure to write (no space left, an unwritable
folder, ffmpeg failing) is a :class:`MovieWriteError`, an ``OSError`` naming what failed; an
error while the frames are produced (reading a run) is a
:class:`~volatility.data.records.RunError`. MP4 frames need sides that are multiples of 16.
"""

from __future__ import annotations

import contextlib
import errno
import math
import os
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path

import numpy as np

from volatility.data.records import RunError

__all__ = ["FORMATS", "MovieWriteError", "write_movie", "write_atomically", "movie_destination",
           "check_fps", "MIN_FPS", "MAX_FPS"]

FORMATS = ("mp4", "gif")
MIN_FPS, MAX_FPS = 0.01, 1000.0
"""The frame rates a movie may have: a GIF keeps each frame's duration in hundredths of a second
(at most 655 s), and ffmpeg refuses rates far outside these."""


def check_fps(fps: float, what: str = "fps") -> float:
    """``fps`` as a float; a ``ValueError`` naming ``what`` unless it lies in
    :data:`MIN_FPS`..:data:`MAX_FPS` frames per second."""
    try:
        value = float(fps)
    except (TypeError, ValueError):
        raise ValueError(f"{what} must be a number of frames per second, got {fps!r}") from None
    if not (math.isfinite(value) and MIN_FPS <= value <= MAX_FPS):
        raise ValueError(f"{what} must lie in {MIN_FPS:g}..{MAX_FPS:g} frames per second, got "
                         f"{fps:g}")
    return value


class MovieWriteError(OSError):
    """The movie file could not be written (no space left, an unwritable folder, ffmpeg
    failing): ``errno``, ``strerror`` (one line) and ``filename`` (the destination) say what;
    nothing was written and an earlier file at the destination is unchanged."""


def movie_destination(out: str | os.PathLike | None, default: Callable[[str], Path],
                      format: str | None, fps: float | None) -> tuple[Path, str]:
    """``(path, format)`` of a movie: ``out`` (its suffix added where it lacks the format's),
    else ``default(format)``; the format from ``format`` or ``out``'s suffix (default mp4). A
    ``ValueError`` for an unknown format or an ``fps`` that is not a positive number."""
    fmt = (format or (Path(out).suffix.lstrip(".").lower() if out else "mp4")) or "mp4"
    if fmt not in FORMATS:
        raise ValueError(f"format {fmt!r}: use one of {', '.join(FORMATS)}")
    if fps is not None:
        check_fps(fps)
    path = Path(out) if out is not None else default(fmt)
    if path.suffix.lower() != f".{fmt}":
        path = path.with_name(path.name + f".{fmt}")
    return path, fmt


def write_movie(frames: np.ndarray | Sequence[np.ndarray], path: str | os.PathLike,
                fps: float = 15.0, format: str | None = None) -> Path:
    """Write frames (uint8 ``[n, height, width, 3]``, e.g. from :func:`movie_frames`) to a file.

    MP4 (H.264, yuv420p; both sides must be multiples of 16) or GIF, from ``format`` or the
    suffix of ``path``; written beside the destination and renamed into place.
    """
    path = Path(path)
    fmt = (format or path.suffix.lstrip(".").lower()) or "mp4"
    if fmt not in FORMATS:
        raise ValueError(f"format {fmt!r}: use one of {', '.join(FORMATS)}")
    check_fps(fps)
    frames = [np.asarray(f) for f in frames]
    if not frames:
        raise ValueError("no frames to write")
    shape = frames[0].shape
    if any(f.shape != shape or f.dtype != np.uint8 for f in frames) or len(shape) != 3 or \
            shape[2] != 3:
        raise ValueError("frames must all be uint8 arrays of one shape [height, width, 3]")
    if fmt == "mp4" and (shape[0] % 16 or shape[1] % 16):
        raise ValueError(f"an MP4's frame sides must be multiples of 16, got {shape[1]} x "
                         f"{shape[0]}")
    write_atomically(path, fmt, iter(frames), fps)
    return path


def write_atomically(path: Path, fmt: str, frames: Iterator[np.ndarray], fps: float) -> None:
    """Write beside ``path`` and rename into place; a failure to write is a MovieWriteError.
    A rate outside :data:`MIN_FPS`..:data:`MAX_FPS` (a default derived from the frames' spacing,
    say) is clamped into it; a rate a user gives is checked first (:func:`check_fps`)."""
    from volatility.data.outputs import staged_file

    fps = min(max(float(fps), MIN_FPS), MAX_FPS) if math.isfinite(fps) else check_fps(fps)
    try:
        with staged_file(path, suffix=f".{fmt}") as temporary:  # ffmpeg needs the suffix
            (_write_mp4 if fmt == "mp4" else _write_gif)(temporary, _produced(frames), fps)
    except MovieWriteError as error:
        raise MovieWriteError(error.errno, error.strerror, str(path)) from None
    except OSError as error:  # making the folder, the temporary file, the rename, PIL
        raise MovieWriteError(error.errno, _one_line(error.strerror or str(error)),
                              str(path)) from None


def _produced(frames: Iterator[np.ndarray]) -> Iterator[np.ndarray]:
    """The frames; an OSError while producing one is a read error, not a failure to write."""
    iterator = iter(frames)
    while True:
        try:
            frame = next(iterator)
        except StopIteration:
            return
        except OSError as error:
            raise RunError(f"cannot read the runs while drawing the movie ({type(error).__name__}"
                           f": {_one_line(str(error))}): a read error") from None
        yield frame


def _one_line(text: str) -> str:
    lines = [line.strip() for line in str(text).strip().splitlines() if line.strip()]
    return lines[-1] if lines else "unknown error"


MP4_SETTINGS = {"codec": "libx264", "pixelformat": "yuv420p", "quality": None,
                "output_params": ["-crf", "10"], "macro_block_size": 16}
"""The encoder settings of an MP4 (imageio's ffmpeg plugin): H.264, yuv420p, constant rate
factor 10 (near lossless: the maps' cells keep their colours), sides multiples of 16."""


def _write_mp4(path: Path, frames: Iterator[np.ndarray], fps: float) -> None:
    """H.264 through imageio's ffmpeg plugin (:data:`MP4_SETTINGS`). ffmpeg's messages are
    collected in its report file (``FFREPORT``, errors only), not shown; any of them, or a
    closed pipe, is one MovieWriteError (imageio itself does not look at ffmpeg's exit
    status: a full disk would pass unnoticed)."""
    import tempfile

    import imageio.v2 as iio

    frames = iter(frames)
    first = next(frames, None)
    if first is None:
        raise ValueError("no frames to write")
    with tempfile.TemporaryDirectory(prefix="volatility-ffmpeg-") as folder:
        report = Path(folder) / "ffmpeg.log"
        settings = {**MP4_SETTINGS, "output_params": list(MP4_SETTINGS["output_params"])}
        writer = iio.get_writer(path, format="FFMPEG", mode="I", fps=fps,
                                ffmpeg_log_level="quiet", **settings)
        failure = ""
        try:
            with _environ("FFREPORT", f"file={_escaped(report)}:level=16"):
                failure = _append(writer, first)  # ffmpeg starts with the first frame
            for frame in frames if not failure else ():  # reading errors propagate as they are
                failure = _append(writer, frame)
                if failure:
                    break
        finally:
            writer.close()  # waits for ffmpeg to finish the file
        messages = _report(report)
    if messages or failure:
        raise _ffmpeg_failure(messages or failure, path)


def _append(writer, frame: np.ndarray) -> str:
    """Give ffmpeg one frame: '' or, where it quit (its report says why) or did not start,
    what the pipe said."""
    try:
        writer.append_data(np.ascontiguousarray(frame, dtype=np.uint8))
    except OSError as error:
        return _one_line(str(error).split("FFMPEG COMMAND")[0]) or "ffmpeg quit"
    return ""


@contextlib.contextmanager
def _environ(name: str, value: str):
    """``os.environ[name] = value`` for the block (a process ffmpeg started meanwhile reads
    it), restored after."""
    before = os.environ.get(name)
    os.environ[name] = value
    try:
        yield
    finally:
        if before is None:
            os.environ.pop(name, None)
        else:
            os.environ[name] = before


def _escaped(path: Path) -> str:
    """``path`` as a value in ``FFREPORT`` (its ``:`` and ``\\`` escaped)."""
    return str(path).replace("\\", "\\\\").replace(":", "\\:").replace("'", "\\'")


def _report(report: Path) -> str:
    """ffmpeg's messages in its report, without the command line it starts with."""
    try:
        lines = report.read_text(errors="replace").splitlines()
    except OSError:
        return ""
    if lines and lines[0].startswith("Command line"):
        lines = lines[2:]
    return "\n".join(line for line in lines if line.strip())


def _ffmpeg_failure(messages: str, path: Path) -> MovieWriteError:
    for number in (errno.ENOSPC, errno.EDQUOT, errno.EACCES, errno.EROFS, errno.EIO):
        if os.strerror(number) in messages:
            return MovieWriteError(number, os.strerror(number), str(path))
    return MovieWriteError(errno.EIO, f"ffmpeg failed ({_one_line(messages)})", str(path))


def _write_gif(path: Path, frames: Iterator[np.ndarray], fps: float) -> None:
    from PIL import Image

    images = [Image.fromarray(f).quantize(colors=255, method=Image.Quantize.MEDIANCUT)
              for f in frames]
    if not images:
        raise ValueError("no frames to write")
    images[0].save(path, format="GIF", save_all=True, append_images=images[1:],
                   duration=max(20, int(round(1000 / fps))), loop=0, disposal=1)
