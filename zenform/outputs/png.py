"""An RGBA image as a PNG file, without matplotlib (report workers' parent writes it).

The image data (IDAT) is one zlib stream made of pieces: every CHUNK_ROWS rows
are deflated on their own (a fresh compressor each, ended by a sync flush, the
last by the stream's end) and the pieces are joined, with the Adler-32 of the
whole put together from theirs. A piece is then the same bytes whichever
process deflates it: the report workers deflate the rows of their own band
beside each other, and the parent only joins them (zenform/outputs/drawing.py),
into the file one process writes from the whole image (`png_bytes`).
"""

from __future__ import annotations

import struct
import zlib
from collections.abc import Sequence
from pathlib import Path

import numpy as np

PNG_LEVEL = 3  # zlib level of report.png
CHUNK_ROWS = 64  # image rows per piece of the stream (about 350 kB of RGB rows)

_ADLER_MOD = 65521  # the largest prime below 2**16 (RFC 1950)

# one deflated piece: (its bytes, the Adler-32 of its input, its input's length)
Piece = tuple[bytes, int, int]


def _chunk(kind: bytes, data: bytes) -> bytes:
    return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))


def adler32_combine(a1: int, a2: int, len2: int) -> int:
    """The Adler-32 of A + B from adler32(A), adler32(B) and len(B) (RFC 1950:
    s1 is 1 + the sum of the bytes, s2 the sum of s1 after each byte)."""
    s1a, s2a = a1 & 0xFFFF, a1 >> 16
    s1b, s2b = a2 & 0xFFFF, a2 >> 16
    s1 = (s1a + s1b - 1) % _ADLER_MOD
    s2 = (s2a + s2b + len2 * (s1a - 1)) % _ADLER_MOD
    return (s2 << 16) | s1


def chunks(height: int) -> list[tuple[int, int]]:
    """Each piece's rows [start, stop) of an image `height` rows tall."""
    return [(a, min(a + CHUNK_ROWS, height)) for a in range(0, height, CHUNK_ROWS)]


def filtered_rows(px: np.ndarray) -> np.ndarray:
    """(H, W, C) pixels as PNG scanlines: filter type 0 (None), then the row."""
    h = px.shape[0]
    rows = np.empty((h, 1 + px.shape[1] * px.shape[2]), dtype=np.uint8)
    rows[:, 0] = 0
    rows[:, 1:] = px.reshape(h, -1)
    return rows


def deflate_piece(px: np.ndarray, last: bool, level: int = PNG_LEVEL) -> Piece:
    """The piece of a chunk's pixels (H, W, C): `last` ends the stream."""
    data = filtered_rows(px)
    z = zlib.compressobj(level, zlib.DEFLATED, -15)  # raw deflate: the header is the file's
    body = z.compress(data) + z.flush(zlib.Z_FINISH if last else zlib.Z_SYNC_FLUSH)
    return body, zlib.adler32(data), data.nbytes


def opaque(rgba: np.ndarray) -> bool:
    """Every pixel's alpha is 255 (the image is written as RGB)."""
    return bool((rgba[..., 3] == 255).all())


def png_from_pieces(
    width: int,
    height: int,
    channels: int,
    pieces: Sequence[Piece],
    dpi: float,
    software: str,
    level: int = PNG_LEVEL,
) -> bytes:
    """The PNG file of an image whose chunks (`chunks(height)`) were deflated
    by `deflate_piece`, in order."""
    # zlib's header for this level (RFC 1950: 32 kB window; FLEVEL as zlib sets it)
    flevel = 0 if level < 2 else 1 if level < 6 else 2 if level == 6 else 3
    cmf = 0x78
    flg = flevel << 6
    flg += 31 - (cmf * 256 + flg) % 31
    adler = 1
    for _, a, n in pieces:
        adler = adler32_combine(adler, a, n)
    stream = bytes([cmf, flg]) + b"".join(p for p, _, _ in pieces) + struct.pack(">I", adler)
    ppm = round(dpi / 0.0254)  # pixels per metre
    color = 2 if channels == 3 else 6
    return b"".join(
        [
            b"\x89PNG\r\n\x1a\n",
            _chunk(b"IHDR", struct.pack(">IIBBBBB", width, height, 8, color, 0, 0, 0)),
            _chunk(b"tEXt", b"Software\x00" + software.encode("latin-1")),
            _chunk(b"pHYs", struct.pack(">IIB", ppm, ppm, 1)),
            _chunk(b"IDAT", stream),
            _chunk(b"IEND", b""),
        ]
    )


def png_bytes(rgba: np.ndarray, dpi: float, software: str, level: int = PNG_LEVEL) -> bytes:
    """An (H, W, 4) uint8 image as a PNG: RGB when every pixel is opaque (a figure
    on its white face), else RGBA; rows unfiltered, then deflated at `level`.

    What savefig would write, pixel for pixel, in a third of its time (PIL
    tries five filters on every row: 0.15 s for 486 kB of the paper's report;
    unfiltered rows deflated at level 3: 0.05 s for 546 kB, in one process).
    Its Software (`software`) and pHYs chunks are written as matplotlib's are.
    """
    h, w = rgba.shape[:2]
    px = rgba[..., :3] if opaque(rgba) else rgba
    spans = chunks(h)
    pieces = [deflate_piece(px[a:b], b == h, level) for a, b in spans]
    return png_from_pieces(w, h, px.shape[2], pieces, dpi, software, level)


def write_atomic(path: str | Path, data: bytes) -> Path:
    """`data` written to `path` atomically: a reader never sees half a file,
    and a failed write leaves none."""
    path = Path(path)
    tmp = path.with_name(f".{path.name}.tmp")
    try:
        tmp.write_bytes(data)
        tmp.replace(path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    return path


def save_png(rgba: np.ndarray, path: str | Path, dpi: float, software: str) -> Path:
    """png_bytes(rgba) written to `path` atomically."""
    return write_atomic(path, png_bytes(rgba, dpi, software))
