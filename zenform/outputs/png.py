"""An RGBA image as a PNG file, without matplotlib (report workers' parent writes it)."""

from __future__ import annotations

import struct
import zlib
from pathlib import Path

import numpy as np

PNG_LEVEL = 3  # zlib level of report.png


def _chunk(kind: bytes, data: bytes) -> bytes:
    return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))


def png_bytes(rgba: np.ndarray, dpi: float, software: str, level: int = PNG_LEVEL) -> bytes:
    """An (H, W, 4) uint8 image as a PNG: RGB when every pixel is opaque (a figure
    on its white face), else RGBA; rows unfiltered, then deflated at `level`.

    What savefig would write, pixel for pixel, in a third of its time and smaller
    (PIL tries five filters on every row: 90 ms for 590 kB of the paper's report;
    unfiltered rows deflated at level 3: 25 ms for 550 kB). Its Software
    (`software`) and pHYs chunks are written as matplotlib's are.
    """
    h, w = rgba.shape[:2]
    px = rgba[..., :3] if bool((rgba[..., 3] == 255).all()) else rgba
    c = px.shape[2]
    rows = np.empty((h, 1 + w * c), dtype=np.uint8)
    rows[:, 0] = 0  # filter type 0 (None) on every row
    rows[:, 1:] = px.reshape(h, w * c)
    ppm = round(dpi / 0.0254)  # pixels per metre
    return b"".join(
        [
            b"\x89PNG\r\n\x1a\n",
            _chunk(b"IHDR", struct.pack(">IIBBBBB", w, h, 8, 2 if c == 3 else 6, 0, 0, 0)),
            _chunk(b"tEXt", b"Software\x00" + software.encode("latin-1")),
            _chunk(b"pHYs", struct.pack(">IIB", ppm, ppm, 1)),
            _chunk(b"IDAT", zlib.compress(rows, level)),
            _chunk(b"IEND", b""),
        ]
    )


def save_png(rgba: np.ndarray, path: str | Path, dpi: float, software: str) -> Path:
    """png_bytes(rgba) written to `path` atomically: a reader never sees half an
    image, and a failed write leaves none."""
    path = Path(path)
    data = png_bytes(rgba, dpi, software)
    tmp = path.with_name(f".{path.name}.tmp")
    try:
        tmp.write_bytes(data)
        tmp.replace(path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    return path
