"""Frame-accurate MP4 frame access with PyAV: lazy frame handles, a per-thread decoder cache, and a writer.

A `VideoFrame` is a picklable handle (file, presentation time); `np.asarray(frame)` decodes it, so frame samples
carry handles through the shuffle window and only the views a batch uses are decoded (in `samples.finalize`,
where encoded PNG/JPEG frames are decoded too). Decoding seeks to the keyframe at or before the time and decodes
forward to the frame whose timestamp is nearest; a forward read of a few frames continues the open decoder
instead of seeking, so sequential reads (conversion, evaluation) decode every frame once. AV1 (dav1d), H.264 and
every other codec in PyAV's FFmpeg decode alike. A frame further than `tolerance_s` from the asked-for time raises,
naming the file, the time and the nearest frame found.
"""

from __future__ import annotations

import collections
import dataclasses
import os
import threading
from collections.abc import Sequence

import numpy as np

_CONTINUE_FRAMES = 4  # read forward instead of seeking when the target is at most this many frames ahead
_MAX_OPEN = 64  # open containers per thread (a v3.0 domain has cameras x files of them)
_local = threading.local()


class FrameTimestampError(ValueError):
    """No decoded frame lies within the tolerance of the requested time."""


def _av():
    try:
        import av
    except ImportError as e:
        raise ImportError("LeRobot video decoding needs PyAV: pip install 'xvla_jax[lerobot]' (pyarrow + av)") from e
    return av


class _Decoder:
    """One open container: seek + forward decode, remembering the last decoded frame for cheap forward reads."""

    def __init__(self, path: str):
        self.path = path
        self.container = _av().open(path)
        self.stream = self.container.streams.video[0]
        # one frame at a time: codec threads only add hand-offs (2x the CPU per frame for 224 px AV1)
        self.stream.thread_type = "NONE"
        self.stream.codec_context.thread_count = 1
        rate = self.stream.average_rate or self.stream.guessed_rate
        self.period = 1.0 / float(rate) if rate else 1.0 / 30.0
        self._frames = None  # live decode generator
        self._last = None  # (time, rgb array) of the last decoded frame

    def _seek(self, time_s: float):
        # the keyframe at or before the target; if rounding lands past the frame, `frame` retries earlier
        self.container.seek(max(round(time_s / self.stream.time_base), 0), backward=True, stream=self.stream)
        self._frames, self._last = self.container.decode(self.stream), None

    def frame(self, time_s: float, tolerance_s: float) -> np.ndarray:
        last = self._last
        if last is not None and abs(last[0] - time_s) <= tolerance_s:
            return last[1]
        ahead = last is not None and last[0] < time_s <= last[0] + _CONTINUE_FRAMES * self.period
        if not ahead:
            self._seek(time_s)
        for attempt in range(2):
            nearest = None
            for f in self._frames:
                if f.pts is None:
                    continue
                t = float(f.pts * self.stream.time_base)
                if t < time_s - tolerance_s:
                    nearest = t
                    continue
                if t <= time_s + tolerance_s:
                    self._last = (t, f.to_ndarray(format="rgb24"))
                    return self._last[1]
                nearest = t if nearest is None or abs(t - time_s) < abs(nearest - time_s) else nearest
                break
            if attempt == 0 and (nearest is None or nearest > time_s):
                # landed after the target (a seek index off by a GOP) or ran out: retry from one second earlier
                self._seek(max(time_s - 1.0, 0.0))
                continue
            break
        self._frames, self._last = None, None
        raise FrameTimestampError(
            f"{self.path}: no frame within {tolerance_s:.4g}s of t={time_s:.6f}s (nearest decoded frame: "
            f"{'none' if nearest is None else f'{nearest:.6f}s'}); the video and the Parquet timestamps disagree"
        )

    def close(self):
        self.container.close()


def _decoder(path: str) -> _Decoder:
    cache = getattr(_local, "decoders", None)
    if cache is None:
        cache = _local.decoders = collections.OrderedDict()
    dec = cache.get(path)
    if dec is None:
        dec = cache[path] = _Decoder(path)
        while len(cache) > _MAX_OPEN:
            cache.popitem(last=False)[1].close()
    cache.move_to_end(path)
    return dec


def decode(path: str, time_s: float, tolerance_s: float) -> np.ndarray:
    """The RGB uint8 [h, w, 3] frame of `path` shown at `time_s` (seconds from the file's start)."""
    return _decoder(path).frame(float(time_s), float(tolerance_s))


@dataclasses.dataclass(frozen=True)
class VideoFrame:
    """Lazy handle to one frame; `np.asarray(handle)` decodes it (RGB uint8 [h, w, 3])."""

    path: str
    time_s: float
    tolerance_s: float

    def __array__(self, dtype=None, copy=None):
        a = decode(self.path, self.time_s, self.tolerance_s)
        return a if dtype is None else a.astype(dtype)


class VideoFrames(Sequence):
    """The T frames of one episode in one video file: `frames[j]` is the handle for time `offset_s + times_s[j]`."""

    def __init__(self, path: str, offset_s: float, times_s: np.ndarray, tolerance_s: float):
        self.path, self.offset_s, self.tolerance_s = path, float(offset_s), float(tolerance_s)
        self.times_s = np.asarray(times_s, np.float64)

    def __len__(self) -> int:
        return len(self.times_s)

    def __getitem__(self, j):
        if isinstance(j, slice):
            return [self[k] for k in range(*j.indices(len(self)))]
        return VideoFrame(self.path, self.offset_s + float(self.times_s[j]), self.tolerance_s)


def write(path: str, frames: np.ndarray, fps: int, *, codec: str = "libsvtav1", gop: int = 2, crf: int = 30) -> float:
    """Encodes uint8 [T, h, w, 3] RGB frames at `fps` (frame j at j / fps); returns the duration in seconds.

    Defaults follow LeRobot's encoder (`libsvtav1`, yuv420p, g=2, crf=30); "libx264" / "h264" write H.264.
    """
    os.environ.setdefault("SVT_LOG", "1")  # SVT-AV1 prints its banner to stderr unless told errors only
    av = _av()
    frames = np.asarray(frames)
    if frames.ndim != 4 or frames.shape[-1] != 3 or frames.dtype != np.uint8:
        raise ValueError(f"{path}: expected uint8 [T, h, w, 3] frames, got {frames.dtype} {frames.shape}")
    with av.open(path, "w") as c:
        s = c.add_stream(codec, rate=fps)
        s.width, s.height, s.pix_fmt = frames.shape[2], frames.shape[1], "yuv420p"
        s.options = {"g": str(gop), "crf": str(crf)}
        for j, img in enumerate(frames):
            f = av.VideoFrame.from_ndarray(img, format="rgb24")
            f.pts = j
            for p in s.encode(f):
                c.mux(p)
        for p in s.encode():
            c.mux(p)
    return len(frames) / fps
