"""Video features through PyAV: frames located by timestamp, and mp4 encoding.

A LeRobot `video` feature stores an episode's frames in an mp4 file; the frame of a
row is the decoded frame whose presentation time is nearest to the row's timestamp
(`from_timestamp + timestamp` in v3.0), and it must lie within `tolerance_s`
(LeRobot's default `1e-4` s) of it.
"""

from __future__ import annotations

from collections.abc import Callable
from fractions import Fraction
from pathlib import Path

import numpy as np

from .boundary import reading
from .errors import DatasetError

__all__ = ["decode_at_timestamps", "VideoEncoder", "video_info", "DEFAULT_TOLERANCE_S"]

DEFAULT_TOLERANCE_S = 1e-4
_GRAY = {1: "gray", 3: "rgb24", 4: "rgba"}


def decode_at_timestamps(
    path: Path,
    timestamps: np.ndarray,
    write: Callable[[int, np.ndarray], None],
    *,
    shape: tuple[int, int, int],
    tolerance_s: float = DEFAULT_TOLERANCE_S,
    where: Callable[[int], str] = str,
) -> None:
    """Decode `path` once, front to back, and hand each query its nearest frame.

    `write(i, frame)` receives the `[H, W, C]` uint8 frame nearest to
    `timestamps[i]` (seconds). Raises `DatasetError` naming `where(i)` when
    that frame is farther than `tolerance_s`, or when a frame's size differs from
    `shape`.
    """
    import av

    queries = np.asarray(timestamps, dtype=np.float64)
    order = np.argsort(queries, kind="stable")
    fmt = _GRAY.get(shape[-1], "rgb24")
    j, prev = 0, None

    def assign(candidates: list[tuple[float, np.ndarray]]) -> None:
        nonlocal j
        q = queries[order[j]]
        t, frame = min(candidates, key=lambda tf: abs(tf[0] - q))
        if not abs(t - q) < tolerance_s:
            times = ", ".join(f"{tf[0]:.6f}" for tf in candidates)
            raise DatasetError(
                f"{path}: no video frame within {tolerance_s} s of timestamp {q:.6f} "
                f"({where(int(order[j]))}); nearest decoded frames are at {times} s"
            )
        write(int(order[j]), frame)
        j += 1

    with reading(path, "the video"):
        with av.open(str(path)) as container:
            if not container.streams.video:
                raise DatasetError(f"{path}: the file has no video stream")
            stream = container.streams.video[0]
            # One decoding thread: FFmpeg worker threads calling a Python log callback
            # (installed e.g. by torchvision) can deadlock against the GIL, and small
            # frames gain nothing from threads.
            stream.codec_context.thread_count = 1
            frames = container.decode(stream)
            try:
                for frame in frames:
                    if j == len(order):
                        break
                    t = float(frame.time if frame.time is not None else frame.pts * stream.time_base)
                    cur = (t, _to_array(frame, fmt, shape, path))
                    while j < len(order) and queries[order[j]] <= t:
                        assign([cur] if prev is None else [prev, cur])
                    prev = cur
            finally:
                frames.close()
    if j < len(order):
        if prev is None:
            raise DatasetError(f"{path}: the video holds no frame")
        while j < len(order):
            assign([prev])


def _to_array(frame, fmt: str, shape: tuple[int, int, int], path: Path) -> np.ndarray:
    arr = frame.to_ndarray(format=fmt)
    if arr.ndim == 2:
        arr = arr[..., None]
    if arr.shape != tuple(shape):
        raise DatasetError(
            f"{path}: video frames have shape {arr.shape} (H, W, C); meta/info.json declares {tuple(shape)}"
        )
    return arr


class VideoEncoder:
    """Append `[T, H, W, C]` uint8 frames to one mp4 stream at a constant `fps`.

    Frame `k` of the file is shown at exactly `k / fps` seconds. The defaults follow
    LeRobot's encoder (`yuv420p`, GOP 2, CRF 30); `options` overrides codec options.
    """

    def __init__(
        self,
        path: Path,
        *,
        fps: int,
        height: int,
        width: int,
        codec: str = "libx264",
        pix_fmt: str = "yuv420p",
        options: dict[str, str] | None = None,
    ) -> None:
        import av

        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.fps = fps
        self.frames = 0
        self.bytes = 0
        defaults = {"g": "2", "crf": "30"}
        if codec == "libsvtav1":
            defaults["preset"] = "12"
        self._container = av.open(str(self.path), "w")
        self._stream = self._container.add_stream(codec, rate=fps, options={**defaults, **(options or {})})
        self._stream.width, self._stream.height = width, height
        self._stream.pix_fmt = pix_fmt
        self._stream.time_base = Fraction(1, fps)

    def encode(self, frames: np.ndarray) -> None:
        import av

        fmt = _GRAY.get(frames.shape[-1], "rgb24")
        for frame in frames:
            vf = av.VideoFrame.from_ndarray(
                np.ascontiguousarray(frame.squeeze(-1) if fmt == "gray" else frame), format=fmt
            )
            vf.pts, vf.time_base = self.frames, Fraction(1, self.fps)
            self._mux(self._stream.encode(vf))
            self.frames += 1

    def close(self) -> None:
        self._mux(self._stream.encode(None))
        self._container.close()

    def _mux(self, packets) -> None:
        for packet in packets:
            self.bytes += packet.size
            self._container.mux(packet)


def video_info(path: Path) -> dict:
    """The `info` block LeRobot records for a video feature in `meta/info.json`."""
    import av

    with av.open(str(path)) as container:
        stream = container.streams.video[0]
        return {
            "video.height": stream.height,
            "video.width": stream.width,
            "video.codec": stream.codec_context.codec.canonical_name,
            "video.pix_fmt": stream.pix_fmt,
            "video.is_depth_map": False,
            "video.fps": int(stream.base_rate),
            "video.channels": 1 if "gray" in (stream.pix_fmt or "") else 3,
            "has_audio": bool(container.streams.audio),
        }
