"""Writing episode videos (frames from :func:`hiem_envs.viz.episode_frames`) as MP4 or GIF.

MP4 goes through OpenCV's ``VideoWriter`` (``mp4v``). GIF has its own small encoder: OpenCV's writes every
frame whole and dithers flat colours, about 95 kB a frame of a map; this one keeps the map's colours exact
(one palette for the whole file) and writes of each frame only what changed since the one before, as
transparent pixels over it, so a frame costs a few kB.
"""

from __future__ import annotations

import os
from collections.abc import Iterable
from pathlib import Path
from typing import Any

import cv2
import numpy as np

#: Video formats :func:`save_video` writes, by file suffix.
VIDEO_SUFFIXES: tuple[str, ...] = (".mp4", ".gif")


def check_video_path(path: str | os.PathLike[str]) -> Path:
    """``path`` as a Path, or a ValueError naming the formats when its suffix is not one of :data:`VIDEO_SUFFIXES`.

    :param path: the file to write
    """
    p = Path(path)
    if p.suffix.lower() not in VIDEO_SUFFIXES:
        raise ValueError(f"cannot write a video as {p.name!r}: valid suffixes are {', '.join(VIDEO_SUFFIXES)}")
    return p


def save_video(
    path: str | os.PathLike[str], frames: Iterable[np.ndarray], fps: float = 4.0, hold_s: float = 1.0
) -> int:
    """Write RGB frames (all of one size) as an MP4 (OpenCV's ``mp4v``) or a GIF, by the file's suffix.

    An MP4 is written as the frames come; a GIF keeps them in memory until the end (1.2 MB a frame of
    ``hiem-video``'s apartment), so long episodes suit MP4 better.

    :param path: a ``.mp4`` or ``.gif`` file
    :param frames: (H, W, 3) RGB uint8 images
    :param fps: frames per second
    :param hold_s: seconds the last frame stays on (MP4: it is repeated ``round(hold_s * fps)`` times)
    :return: the number of frames in the file
    """
    p = check_video_path(path)
    if not fps > 0:
        raise ValueError(f"fps must be > 0, got {fps}")
    if not hold_s >= 0:
        raise ValueError(f"hold_s must be >= 0, got {hold_s}")
    p.parent.mkdir(parents=True, exist_ok=True)
    if p.suffix.lower() == ".gif":
        images = list(frames)
        _check_sizes(images)
        write_gif(p, images, fps, hold_s)
        return len(images)
    writer: Any = None
    n, last = 0, None
    try:
        for frame in frames:
            if writer is None:
                size = (frame.shape[1], frame.shape[0])
                writer = cv2.VideoWriter(os.fspath(p), cv2.VideoWriter.fourcc(*"mp4v"), float(fps), size)
                if not writer.isOpened():
                    raise OSError(f"could not open {p} for writing (OpenCV's mp4v codec)")
                first = frame
            _check_sizes([first, frame], n)
            last = np.ascontiguousarray(frame[..., ::-1])
            writer.write(last)
            n += 1
        if last is None:
            raise ValueError("no frames to write")
        for _ in range(int(round(hold_s * fps))):
            writer.write(last)
            n += 1
    finally:
        if writer is not None:
            writer.release()
    return n


def _check_sizes(frames: list[np.ndarray], index: int | None = None) -> None:
    if not frames:
        raise ValueError("no frames to write")
    shape = frames[0].shape
    if len(shape) != 3 or shape[2] != 3 or frames[0].dtype != np.uint8:
        raise ValueError(f"frames must be (H, W, 3) uint8 RGB images, got {frames[0].dtype} {shape}")
    for i, f in enumerate(frames):
        if f.shape != shape:
            k = i if index is None else index
            raise ValueError(f"frame {k} is {f.shape[1]}x{f.shape[0]}, the first is {shape[1]}x{shape[0]}")


# ----------------------------------------------------------------------------- GIF
_TRANSPARENT = 255  # the palette index of "as in the frame before"; the colours use 0..254


def write_gif(path: str | os.PathLike[str], frames: list[np.ndarray], fps: float = 4.0, hold_s: float = 1.0) -> None:
    """Write RGB frames as a looping GIF with one palette (:func:`gif_palette`).

    :param path: the file
    :param frames: (H, W, 3) RGB uint8 images of one size
    :param fps: frames per second (GIF counts in hundredths of a second)
    :param hold_s: seconds the last frame stays on
    """
    _check_sizes(frames)
    h, w = frames[0].shape[:2]
    palette = gif_palette(frames)
    delay = max(2, int(round(100 / fps)))  # browsers slow down delays under 2 hundredths
    out = bytearray(b"GIF89a")
    out += np.array([w, h], dtype="<u2").tobytes() + bytes([0xF7, 0, 0])  # a global table of 256 colours
    table = np.zeros((256, 3), dtype=np.uint8)
    table[: len(palette)] = palette
    out += table.tobytes()
    out += b"\x21\xff\x0bNETSCAPE2.0\x03\x01\x00\x00\x00"  # loop forever
    previous: np.ndarray | None = None
    for i, frame in enumerate(frames):
        index = quantize(frame, palette)
        region = (0, 0, w, h)
        if previous is not None:
            changed = index != previous
            ys, xs = np.nonzero(changed)
            if ys.size == 0:  # the same picture again: one transparent pixel
                region, block = (0, 0, 1, 1), np.array([[_TRANSPARENT]], dtype=np.uint8)
            else:
                x0, x1, y0, y1 = int(xs.min()), int(xs.max()) + 1, int(ys.min()), int(ys.max()) + 1
                region = (x0, y0, x1 - x0, y1 - y0)
                block = np.where(changed[y0:y1, x0:x1], index[y0:y1, x0:x1], _TRANSPARENT).astype(np.uint8)
        else:
            block = index
        this_delay = delay + (int(round(100 * hold_s)) if i == len(frames) - 1 else 0)
        # graphic control: keep this frame under the next one (disposal 1), index 255 transparent
        out += b"\x21\xf9\x04" + bytes([0x05]) + np.array([this_delay], dtype="<u2").tobytes()
        out += bytes([_TRANSPARENT, 0])
        out += b"\x2c" + np.array(region, dtype="<u2").tobytes() + b"\x00"
        out += bytes([8]) + _sub_blocks(lzw_encode(block.tobytes()))
        previous = index
    out += b"\x3b"
    Path(path).write_bytes(bytes(out))


def gif_palette(frames: list[np.ndarray], size: int = 255) -> np.ndarray:
    """Up to ``size`` RGB colours for ``frames``: every colour when they have no more, else the most frequent
    colours (a map's flat fills, exact) and k-means centres of the rest (camera views, anti-aliased edges).

    :param frames: (H, W, 3) RGB uint8 images
    :param size: the most colours
    """
    step = max(1, len(frames) // 50)  # 50 frames tell the colours of a whole episode
    uniques = [np.unique(_codes(f), return_counts=True) for f in frames[::step]]
    colors, where = np.unique(np.concatenate([u[0] for u in uniques]), return_inverse=True)
    counts = np.bincount(where, weights=np.concatenate([u[1] for u in uniques]).astype(np.float64))
    if colors.size <= size:
        return _rgb(colors)
    order = np.argsort(-counts, kind="stable")
    exact, rest = order[: size // 2], order[size // 2 :]
    rng = np.random.default_rng(0)
    picks = rng.choice(rest, size=20_000, p=counts[rest] / counts[rest].sum())  # pixels, by frequency
    sample = _rgb(colors[picks]).astype(np.float32)
    k = min(size - exact.size, len(np.unique(sample, axis=0)))
    criteria = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 20, 0.5)
    cv2.setRNGSeed(0)
    _, _, centres = cv2.kmeans(sample, k, None, criteria, 1, cv2.KMEANS_PP_CENTERS)
    return np.concatenate([_rgb(colors[exact]), np.clip(np.round(centres), 0, 255).astype(np.uint8)])


def quantize(frame: np.ndarray, palette: np.ndarray) -> np.ndarray:
    """The palette index of every pixel of ``frame``: its own colour where the palette has it, else the nearest.

    :param frame: (H, W, 3) RGB uint8
    :param palette: (n, 3) RGB uint8, n <= 255
    """
    codes = _codes(frame)
    colors, inverse = np.unique(codes.ravel(), return_inverse=True)
    rgb = _rgb(colors).astype(np.int32)
    dist = ((rgb[:, None, :] - palette[None].astype(np.int32)) ** 2).sum(axis=2)
    return dist.argmin(axis=1).astype(np.uint8)[inverse].reshape(codes.shape)


def _codes(frame: np.ndarray) -> np.ndarray:
    f = frame.astype(np.int32)
    return (f[..., 0] << 16) | (f[..., 1] << 8) | f[..., 2]


def _rgb(codes: np.ndarray) -> np.ndarray:
    codes = np.asarray(codes, dtype=np.int64)
    return np.stack([(codes >> 16) & 255, (codes >> 8) & 255, codes & 255], axis=-1).astype(np.uint8)


def lzw_encode(data: bytes, min_code_size: int = 8) -> bytes:
    """GIF's variable-width LZW of palette indices (codes packed from the least significant bit).

    :param data: one byte per pixel, each < ``2 ** min_code_size``
    :param min_code_size: bits of a pixel index (8 for a 256-colour table)
    """
    clear, end = 1 << min_code_size, (1 << min_code_size) + 1
    out = bytearray()
    acc = bits = 0
    width, next_code = min_code_size + 1, end + 1
    table: dict[int, int] = {}

    def emit(code: int) -> None:
        nonlocal acc, bits
        acc |= code << bits
        bits += width
        while bits >= 8:
            out.append(acc & 255)
            acc >>= 8
            bits -= 8

    emit(clear)
    if not data:
        emit(end)
        return bytes(out) + (bytes([acc]) if bits else b"")
    prefix = data[0]
    for byte in data[1:]:
        key = (prefix << 8) | byte
        code = table.get(key)
        if code is not None:
            prefix = code
            continue
        emit(prefix)
        if next_code < 4096:
            table[key] = next_code
            next_code += 1
            # the decoder adds each entry one code later, so it widens when it has read this many
            if next_code > (1 << width) and width < 12:
                width += 1
        else:  # the table is full: start afresh
            emit(clear)
            table.clear()
            width, next_code = min_code_size + 1, end + 1
        prefix = byte
    emit(prefix)
    emit(end)
    if bits:
        out.append(acc & 255)
    return bytes(out)


def _sub_blocks(data: bytes) -> bytes:
    """GIF data sub-blocks: chunks of at most 255 bytes, each after its length, then a 0."""
    out = bytearray()
    for i in range(0, len(data), 255):
        chunk = data[i : i + 255]
        out.append(len(chunk))
        out += chunk
    out.append(0)
    return bytes(out)


__all__ = ["VIDEO_SUFFIXES", "check_video_path", "gif_palette", "lzw_encode", "quantize", "save_video", "write_gif"]
