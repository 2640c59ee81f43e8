"""One colour per robot, the same in report.png and in the rerun recording."""

from __future__ import annotations

import colorsys

# matplotlib's tab10 and tab20 (the report's palettes), as 0-255 RGB
_TAB10 = (
    (31, 119, 180), (255, 127, 14), (44, 160, 44), (214, 39, 40), (148, 103, 189),
    (140, 86, 75), (227, 119, 194), (127, 127, 127), (188, 189, 34), (23, 190, 207),
)  # fmt: skip
_TAB20 = (
    (31, 119, 180), (174, 199, 232), (255, 127, 14), (255, 187, 120), (44, 160, 44),
    (152, 223, 138), (214, 39, 40), (255, 152, 150), (148, 103, 189), (197, 176, 213),
    (140, 86, 75), (196, 156, 148), (227, 119, 194), (247, 182, 210), (127, 127, 127),
    (199, 199, 199), (188, 189, 34), (219, 219, 141), (23, 190, 207), (158, 218, 229),
)  # fmt: skip


def robot_rgb(i: int, n: int) -> tuple[int, int, int]:
    """Robot i of n: tab10 up to 10 robots, tab20 up to 20, then evenly spaced hues."""
    if n <= 10:
        return _TAB10[i % 10]
    if n <= 20:
        return _TAB20[i % 20]
    r, g, b = colorsys.hsv_to_rgb((i % n) / n, 0.75, 0.85)
    return round(r * 255), round(g * 255), round(b * 255)
