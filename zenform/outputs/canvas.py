"""The report's Agg canvas: matplotlib's, with less work per glyph of text.

matplotlib 3.11 draws text one glyph at a time in Python
(`RendererAgg._draw_text_glyphs_and_boxes`), and for every glyph sets the
font's size again and builds the same rotation matrix again with numpy. On the
paper's report that loop runs 1,348 times per band of rows, and those two
repeated steps were 0.08 s of a band's 0.4 s draw (docs/performance.md). The
renderer here makes the same FreeType calls with the same arguments in the
same order, leaving out only the calls that would set what is set already, so
every pixel is matplotlib's own (tests/test_canvas.py draws text of every
kind, and a report, both ways). The loop is matplotlib 3.11's private code, so the renderer is used
only with the versions it was written against (FAST_GLYPHS); with others the
canvas is matplotlib's as it is.
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from typing import Any

import matplotlib
import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg, RendererAgg, get_hinting_flag

# The matplotlib releases whose glyph loop this one reproduces.
FAST_GLYPHS = matplotlib.__version__.startswith("3.11.") and hasattr(
    RendererAgg, "_draw_text_glyphs_and_boxes"
)


class _GlyphRenderer(RendererAgg):
    """RendererAgg whose glyph loop sets a font's size and the text's matrix
    once per run of glyphs that share them, instead of once per glyph, and
    which lays out a string in a font once per draw: a report draws the same
    tick labels on many axes."""

    def __init__(self, width: float, height: float, dpi: float) -> None:
        super().__init__(width, height, dpi)
        # (font, size, string, flags, features, language) → (the font, its glyphs'
        # places). The entry holds the font: while it does, no other font can
        # have its id(), which a font freed by matplotlib's font cache could pass
        # on (the items alone may hold only fallback fonts).
        self._layouts: dict[tuple[Any, ...], tuple[Any, list[Any]]] = {}

    def clear(self) -> None:
        # FigureCanvasAgg.draw clears the renderer before each draw: the layouts
        # go too, so they never outlive the draw (nor hold fonts beyond it)
        super().clear()
        self._layouts.clear()

    def draw_text(
        self,
        gc: Any,
        x: float,
        y: float,
        s: str,
        prop: Any,
        angle: float,
        ismath: bool | str = False,
        mtext: Any = None,
    ) -> None:
        if ismath:
            super().draw_text(gc, x, y, s, prop, angle, ismath, mtext)
            return
        font = self._prepare_font(prop)  # also sets the size the layout is measured at
        features = mtext.get_fontfeatures() if mtext is not None else None
        language = mtext.get_language() if mtext is not None else None
        size, flags = prop.get_size_in_points(), get_hinting_flag()
        # Text keeps features and language as tuples (or a str, None): hashable
        key = (id(font), size, s, flags, features, language)
        entry = self._layouts.get(key)
        if entry is None:
            entry = (font, font._layout(s, flags, features=features, language=language))
            self._layouts[key] = entry
        items = entry[1]
        self._draw_text_glyphs_and_boxes(
            gc, x, y, angle, ((i.ft_object, size, i.glyph_index, 0, 1, i.x, i.y) for i in items), ()
        )

    def _draw_text_glyphs_and_boxes(
        self, gc: Any, x: float, y: float, angle: float, glyphs: Iterable[Any], boxes: Any
    ) -> None:
        # Imported here: FAST_GLYPHS guarantees it exists, other versions never get here.
        from matplotlib.ft2font import RenderMode

        cos, sin = math.cos(math.radians(angle)), math.sin(math.radians(angle))
        flags = get_hinting_flag()
        antialiased = gc.get_antialiased()
        mode = RenderMode.NORMAL if antialiased else RenderMode.MONO
        height = self.height
        matrices: dict[tuple[float, float], Any] = {}
        sized: tuple[int, float] | None = None
        for font, size, index, slant, extend, dx, dy in glyphs:  # dy is upwards
            if sized != (id(font), size):
                # set_size also resets the font's transform, which the
                # _set_transform below replaces before every glyph anyway.
                font.set_size(size, self.dpi)
                sized = (id(font), size)
            matrix = matrices.get((slant, extend))
            if matrix is None:  # matplotlib's expression, so the same integers
                rotation = 0x10000 * np.array([[cos, -sin], [sin, cos]])
                matrix = (rotation @ [[extend, extend * slant], [0, 1]]).round().astype(int)
                matrices[(slant, extend)] = matrix
            font._set_transform(
                matrix,
                [
                    round(0x40 * (x + dx * cos - dy * sin)),
                    round(0x40 * (height - y + dx * sin + dy * cos)),  # FreeType's y is upwards
                ],
            )
            bitmap = font._render_glyph(index, flags, mode)
            buffer = bitmap.buffer
            if not antialiased:
                buffer *= 0xFF
            # The bitmap's bottom row, with y downwards as draw_text_image takes it.
            self._renderer.draw_text_image(
                buffer, bitmap.left, int(height) - bitmap.top + buffer.shape[0], 0, gc
            )
        boxes = tuple(boxes)  # a generator from draw_tex
        if boxes:  # mathtext's and TeX's rules: matplotlib's own code, no glyphs left
            super()._draw_text_glyphs_and_boxes(gc, x, y, angle, (), boxes)


class Canvas(FigureCanvasAgg):
    """FigureCanvasAgg drawing with _GlyphRenderer where FAST_GLYPHS."""

    def get_renderer(self) -> RendererAgg:
        w, h = self.get_width_height(physical=True)
        key = (w, h, self.figure.dpi)
        if self._lastKey != key:  # a new size: a new renderer, as matplotlib's does
            make = _GlyphRenderer if FAST_GLYPHS else RendererAgg
            self.renderer = make(w, h, self.figure.dpi)
            self._lastKey = key
        return self.renderer
