"""Camera frames to and from MP4 through PyAV, the way LeRobot encodes them.

    writer = VideoWriter(path, fps, "libsvtav1", height, width)
    writer.write(frames)                      # (N, H, W, 3) uint8 RGB, appended
    writer.close(); info = video_info(path)   # the `info` of a video feature in meta/info.json
    frames = read_frames(path, times, size)   # (M, H, W, 3) uint8 at (M,) times (S x S if given)

Encoding follows LeRobot's defaults (lerobot.datasets.video_utils): pix_fmt yuv420p, a keyframe
every 2 frames (g=2: any frame decodes from the frame before it), libsvtav1 at crf 30 and preset 12;
or h264 (libx264) at crf 23, x264's default (at LeRobot's crf 30 it loses twice as much). Frame k of
a file is stamped k/fps, so a frame's time is its row's time plus the episode's start in the file
(from_timestamp). yuv420p halves the chroma resolution and the codecs are lossy: decoded frames
differ from the source by a few grey levels (tests/test_lerobot.py bounds the mean at 5 of 255).
"""

from __future__ import annotations

import os
from fractions import Fraction
from pathlib import Path

import numpy as np

from fdl.interop.lerobot_format import require

GOP, SVT_PRESET = 2, 12
CRF = {"libsvtav1": 30, "h264": 23}  # LeRobot's 30 for AV1; x264's own default, of like quality


class VideoWriter:
    """One MP4 file of one camera, written frame by frame; `frames` counts what it holds."""

    def __init__(self, path: Path, fps: int, codec: str, height: int, width: int):
        if codec not in CRF:
            raise ValueError(f"video codec {codec!r} is not one of {tuple(CRF)}")
        av = require("av")
        os.environ.setdefault("SVT_LOG", "1")  # SVT-AV1 prints its whole configuration otherwise
        path.parent.mkdir(parents=True, exist_ok=True)
        self.path, self.fps, self.frames = path, fps, 0
        self._container = av.open(str(path), "w")
        options = {"g": str(GOP), "crf": str(CRF[codec])}
        if codec == "libsvtav1":
            options["preset"] = str(SVT_PRESET)
        self._stream = self._container.add_stream(codec, rate=fps, options=options)
        self._stream.height, self._stream.width, self._stream.pix_fmt = height, width, "yuv420p"
        self._av = av

    def write(self, frames: np.ndarray) -> None:
        """Append (N, H, W, 3) uint8 RGB frames."""
        for image in frames:
            frame = self._av.VideoFrame.from_ndarray(np.ascontiguousarray(image), format="rgb24")
            frame.pts, frame.time_base = self.frames, Fraction(1, self.fps)
            self._container.mux(self._stream.encode(frame))
            self.frames += 1

    def close(self) -> None:
        self._container.mux(self._stream.encode(None))
        self._container.close()


def video_info(path: Path) -> dict:
    """The `info` LeRobot records for a video feature (codec, pixel format, size, fps, no audio)."""
    av = require("av")
    with av.open(str(path)) as container:
        stream = container.streams.video[0]
        return {
            "video.height": stream.height,
            "video.width": stream.width,
            "video.codec": stream.codec_context.codec.canonical_name,
            "video.pix_fmt": stream.pix_fmt,
            "video.is_depth_map": False,
            "video.fps": int(stream.base_rate),
            "video.channels": 3,
            "has_audio": bool(container.streams.audio),
        }


def read_frames(path: Path, times: np.ndarray, size: int | None = None) -> np.ndarray:
    """The frames of `path` shown at (M,) ascending `times` (s): (M, H, W, 3) uint8 RGB, S x S if
    `size` is given.

    Seeks to the keyframe before times[0] and decodes on; each time takes the frame nearest to it,
    which must lie within a third of a frame period (LeRobot's reader allows 1e-4 s).
    """
    av = require("av")
    times = np.asarray(times, np.float64)
    with av.open(str(path)) as container:
        stream = container.streams.video[0]
        period = 1.0 / float(stream.average_rate)
        container.seek(int(max(times[0] - period, 0) / stream.time_base), stream=stream)
        out, k = [], 0
        for frame in container.decode(stream):
            if k < len(times) and frame.time > times[k] + period / 3:
                raise ValueError(
                    f"{path} has no frame at {times[k]:.4f} s (next one at {frame.time:.4f} s); "
                    "the video and the data's timestamps disagree"
                )
            if k < len(times) and abs(frame.time - times[k]) <= period / 3:
                scale = {} if size is None else {"width": size, "height": size}
                image = frame.to_ndarray(format="rgb24", **scale)
                while k < len(times) and abs(frame.time - times[k]) <= period / 3:
                    out.append(image)
                    k += 1
            if k == len(times):
                return np.stack(out)
    raise ValueError(
        f"{path} ends before {times[k]:.4f} s; the episode's video span (from/to_timestamp) is "
        "wrong"
    )
