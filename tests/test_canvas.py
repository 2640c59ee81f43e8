"""The report's canvas (zenform/outputs/canvas.py) draws matplotlib's pixels:
every figure here is drawn on it and on matplotlib's own Agg canvas, and the
two images must be equal to the last bit."""

from __future__ import annotations

from collections.abc import Callable

import matplotlib
import numpy as np
import pytest
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from tests.test_report import tiny_raw
from zenform.config.scenario import parse_scenario
from zenform.law.simulate import simulate
from zenform.outputs.canvas import FAST_GLYPHS, Canvas, _GlyphRenderer
from zenform.outputs.metrics import compute_metrics
from zenform.outputs.report import Report


def both(make: Callable[[], Figure]) -> tuple[np.ndarray, np.ndarray]:
    """`make()`'s figure drawn on matplotlib's canvas, then a fresh one on ours."""
    images = []
    for canvas in (FigureCanvasAgg, Canvas):
        fig = make()
        canvas(fig)
        fig.canvas.draw()
        images.append(np.asarray(fig.canvas.buffer_rgba()).copy())
    return images[0], images[1]


def test_the_fast_glyph_loop_is_used_with_the_matplotlib_it_was_written_for() -> None:
    fig = Figure()
    Canvas(fig)
    renderer = fig.canvas.get_renderer()
    assert matplotlib.__version__.startswith("3.11.") == FAST_GLYPHS
    assert isinstance(renderer, _GlyphRenderer) == FAST_GLYPHS
    assert fig.canvas.get_renderer() is renderer  # kept while the size is
    fig.set_size_inches(3, 2)
    assert fig.canvas.get_renderer() is not renderer


def text_sampler(antialiased: bool) -> Figure:
    """Strings of every kind the glyph loop meets: sizes, fonts, angles, mathtext
    (sizes within one string, fraction and root rules), glyph fallback."""
    fig = Figure(figsize=(6, 4), dpi=90)
    ax = fig.add_subplot(1, 1, 1)
    ax.set_title("a) Locations of robots in XY-plane", fontsize=11)
    ax.set_xlabel("t [s]")
    ax.set_ylabel("robot (lane raised = frozen)", rotation=90)
    kw = {"antialiased": antialiased}
    ax.text(0.05, 0.9, "  min_robot_distance  0.5225", family="monospace", fontsize=9, **kw)
    ax.text(0.05, 0.75, "tilted 30°, 7 pt", rotation=30, fontsize=7, **kw)
    ax.text(0.5, 0.6, r"$E_x^2 + \frac{1}{2}\sqrt{e_\theta} \leq v_{max}$", fontsize=12, **kw)
    ax.text(0.4, 0.3, r"mixed $\omega_{ref}$ and text, −1e−03", fontsize=10, rotation=-75, **kw)
    ax.text(0.1, 0.15, "bold serif Ω ∑", family="serif", weight="bold", fontsize=13, **kw)
    # one string in two sizes and two fonts: each laid out for its own
    for i, (size, family) in enumerate([(7, "sans-serif"), (12, "sans-serif"), (12, "serif")]):
        ax.text(0.6, 0.05 + 0.1 * i, "0.5225 m", fontsize=size, family=family, **kw)
    # glyphs the first font lacks, drawn from the next one (font fallback)
    ax.text(0.05, 0.45, "x αβγ Ω", family=["cmr10", "DejaVu Sans"], fontsize=11, **kw)
    fig.suptitle("paper: N = 15, M = 7 · settled at 56.01 s")
    return fig


@pytest.mark.parametrize("antialiased", [True, False])
def test_text_of_every_kind_is_drawn_as_matplotlib_draws_it(antialiased: bool) -> None:
    theirs, ours = both(lambda: text_sampler(antialiased))
    assert (theirs != 255).any()  # something was drawn
    np.testing.assert_array_equal(ours, theirs)


def test_the_report_is_drawn_as_matplotlib_draws_it() -> None:
    sc = parse_scenario(tiny_raw())
    tr = simulate(sc)
    metrics = compute_metrics(tr, sc)

    def report() -> Figure:
        r = Report(sc)
        r.add_trajectory(tr)
        return r.add_metrics(metrics, None)

    theirs, ours = both(report)
    np.testing.assert_array_equal(ours, theirs)


def test_a_figure_drawn_again_after_its_text_and_fonts_change_is_drawn_as_matplotlib_draws_it() -> (
    None
):
    """The layouts kept for a draw do not survive into the next: a label
    changed in between, and matplotlib's font cache emptied (a freed font's id
    may be reused by another font), are drawn as on a fresh canvas."""
    from matplotlib.font_manager import _get_font

    def draw_twice(canvas: type[FigureCanvasAgg]) -> np.ndarray:
        fig = text_sampler(True)
        canvas(fig)
        fig.canvas.draw()
        fig.axes[0].set_title("the title drawn the second time", fontsize=11)
        fig.axes[0].texts[0].set_fontsize(12)
        _get_font.cache_clear()
        fig.canvas.draw()
        return np.asarray(fig.canvas.buffer_rgba()).copy()

    np.testing.assert_array_equal(draw_twice(Canvas), draw_twice(FigureCanvasAgg))
    if FAST_GLYPHS:
        fig = text_sampler(True)
        Canvas(fig)
        fig.canvas.draw()
        renderer = fig.canvas.get_renderer()
        assert renderer._layouts  # kept within a draw (the same tick labels recur)
        renderer.clear()
        assert not renderer._layouts  # and dropped with the drawing


def test_rules_given_as_a_generator_are_drawn_as_matplotlib_draws_them() -> None:
    """TeX text (RendererAgg.draw_tex) hands its rules over as a generator."""
    from matplotlib.backends.backend_agg import RendererAgg

    images = []
    for make in (RendererAgg, _GlyphRenderer):
        r = make(60, 40, 72)
        gc = r.new_gc()
        r._draw_text_glyphs_and_boxes(
            gc, 5, 30, 0, (), (b for b in [(1, 1, 20, 0.5), (3, 8, 9, 4)])
        )
        gc.restore()
        images.append(np.asarray(r.buffer_rgba()).copy())
    assert (images[0] != 0).any()  # something was drawn
    np.testing.assert_array_equal(images[1], images[0])
