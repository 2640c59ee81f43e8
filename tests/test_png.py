"""report.png's writer (zenform/outputs/png.py): a file any PNG reader decodes to
the pixels given, its stream made of pieces whose Adler-32s are combined."""

from __future__ import annotations

import io
import itertools
import zlib

import numpy as np
from hypothesis import given
from hypothesis import strategies as st
from PIL import Image

from zenform.outputs.png import CHUNK_ROWS, adler32_combine, chunks, png_bytes


@given(st.binary(max_size=3000), st.binary(max_size=3000))
def test_adler32_combine_is_the_adler32_of_the_concatenation(a, b):
    assert adler32_combine(zlib.adler32(a), zlib.adler32(b), len(b)) == zlib.adler32(a + b)


def test_the_chunks_cover_every_row_once():
    for h in (1, CHUNK_ROWS - 1, CHUNK_ROWS, CHUNK_ROWS + 1, 1620):
        spans = chunks(h)
        assert spans[0][0] == 0 and spans[-1][1] == h
        assert all(b == c for (_, b), (c, _) in itertools.pairwise(spans))
        assert all(0 < b - a <= CHUNK_ROWS for a, b in spans)


def test_a_reader_decodes_the_pixels_written():
    rng = np.random.default_rng(7)
    for h, alpha in ((3 * CHUNK_ROWS + 5, 255), (CHUNK_ROWS, 255), (70, 128)):
        rgba = rng.integers(0, 256, (h, 9, 4), dtype=np.uint8)
        rgba[..., 3] = 255
        rgba[0, 0, 3] = alpha  # one pixel not opaque: the file is RGBA
        data = png_bytes(rgba, 100.0, "zenform")
        with Image.open(io.BytesIO(data)) as im:
            im.load()  # PIL checks the stream (zlib checks its Adler-32)
            assert im.mode == ("RGB" if alpha == 255 else "RGBA")
            px = np.asarray(im)
        want = rgba[..., :3] if alpha == 255 else rgba
        assert np.array_equal(px, want)
        assert round(im.info["dpi"][0]) == 100
