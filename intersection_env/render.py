"""Pictures of the intersection: numpy raster drawing (fast, no display needed) and a matplotlib window.

The geometry is :func:`intersection_env.rewards.car_distance`'s: car 1 drives along the x
axis (left to right), car 2 along the y axis (bottom to top), the crossing square
[−W/2, W/2]² at the origin, and a car whose front is at d occupies [d − R/2 − L, d − R/2]
along its road. The picture shows the roads around the crossing, each car's danger zone
(the front positions d ∈ [R/2 − θW/2, R/2 + W/2 + L] at which it counts as inside), the
cars, and the time.
"""

from __future__ import annotations

import warnings

import numpy as np
from numpy.typing import ArrayLike, NDArray

from .params import DEFAULT_PARAMS, GameParams

__all__ = ["CAR_COLORS", "HumanWindow", "IntersectionRenderer"]

CAR_COLORS = ((31, 119, 180), (255, 127, 14))
"""RGB of car 1 (blue) and car 2 (orange)."""

_GRASS = (96, 140, 82)
_ROAD = (70, 70, 74)
_CROSSING = (95, 95, 100)
_TEXT = (255, 255, 255)
_COLLISION = (220, 30, 30)

# 3x5 bitmap glyphs, rows top to bottom ("#" = ink): just what the labels need.
_GLYPHS = {
    "0": ("###", "#.#", "#.#", "#.#", "###"),
    "1": (".#.", "##.", ".#.", ".#.", "###"),
    "2": ("###", "..#", "###", "#..", "###"),
    "3": ("###", "..#", "###", "..#", "###"),
    "4": ("#.#", "#.#", "###", "..#", "..#"),
    "5": ("###", "#..", "###", "..#", "###"),
    "6": ("###", "#..", "###", "#.#", "###"),
    "7": ("###", "..#", ".#.", ".#.", ".#."),
    "8": ("###", "#.#", "###", "#.#", "###"),
    "9": ("###", "#.#", "###", "..#", "###"),
    ".": ("...", "...", "...", "...", ".#."),
    "-": ("...", "...", "###", "...", "..."),
    "=": ("...", "###", "...", "###", "..."),
    " ": ("...", "...", "...", "...", "..."),
    "t": (".#.", "###", ".#.", ".#.", ".##"),
    "s": ("...", "###", "##.", "..#", "###"),
    "c": ("...", "###", "#..", "#..", "###"),
    "a": ("...", "##.", "..#", "###", "###"),
    "r": ("...", "###", "#..", "#..", "#.."),
    "θ": (".#.", "#.#", "###", "#.#", ".#."),
}
_GLYPH_MASKS = {ch: np.array([[c == "#" for c in row] for row in rows]) for ch, rows in _GLYPHS.items()}
_SCALED: dict[tuple[str, int], NDArray[np.bool_]] = {}


def _blend(image: NDArray[np.uint8], rows: slice, cols: slice, color: tuple[int, int, int], alpha: float) -> None:
    patch = image[rows, cols].astype(np.float32)
    image[rows, cols] = (patch * (1.0 - alpha) + np.asarray(color, np.float32) * alpha + 0.5).astype(np.uint8)


def draw_text(image: NDArray[np.uint8], text: str, row: int, col: int, scale: int, color=_TEXT) -> None:
    """Write ``text`` (digits, ". - = t s c a r θ" and spaces) with its top-left corner at (row, col)."""
    height, width = image.shape[:2]
    for ch in text:
        big = _SCALED.get((ch, scale))
        if big is None:
            mask = _GLYPH_MASKS.get(ch, _GLYPH_MASKS[" "])
            big = _SCALED[(ch, scale)] = np.kron(mask, np.ones((scale, scale), dtype=bool))
        r1, c1 = min(row + big.shape[0], height), min(col + big.shape[1], width)
        if r1 > row and c1 > col >= 0:
            image[row:r1, col:c1][big[: r1 - row, : c1 - col]] = color
        col += 4 * scale


class IntersectionRenderer:
    """Draws frames of the game as H×W×3 uint8 arrays with numpy only (≈0.1 ms per frame).

    Parameters
    ----------
    params : GameParams
        Geometry (road length, car length and width).
    size : int
        Image height and width [px].
    view : float, optional
        Half-width of the square view around the crossing [m]. Default: the farthest initial
        position from the crossing plus 5 m (25 m for the paper's game), at most R/2.
    """

    def __init__(self, params: GameParams = DEFAULT_PARAMS, size: int = 512, view: float | None = None) -> None:
        if isinstance(size, bool) or not isinstance(size, (int, np.integer)) or size < 64:
            raise ValueError(f"size must be an integer number of pixels >= 64; got {size!r}")
        if view is None:
            view = min(
                params.crossing, max(abs(params.crossing - params.d0_low), abs(params.crossing - params.d0_high)) + 5.0
            )
        if not (isinstance(view, (int, float)) and np.isfinite(view) and view > 0):
            raise ValueError(f"view must be a positive half-width in metres; got {view!r}")
        self.params = params
        self.size = int(size)
        self.view = float(view)
        """Half-width of the square view around the crossing [m]."""
        self._px_per_m = self.size / (2.0 * self.view)
        self._backgrounds: dict[tuple[float, float], NDArray[np.uint8]] = {}
        base = np.empty((self.size, self.size, 3), dtype=np.uint8)
        base[:] = _GRASS
        w = params.car_width / 2.0
        h = self.view
        start, end = -params.crossing, params.road_length - params.crossing  # the roads span d in [0, R]
        self._fill(base, (max(start, -h), min(end, h)), (-w, w), _ROAD)  # road 1 (horizontal)
        self._fill(base, (-w, w), (max(start, -h), min(end, h)), _ROAD)  # road 2 (vertical)
        self._fill(base, (-w, w), (-w, w), _CROSSING)
        self._base = base

    # world [m] -> pixel index ranges (rows grow downwards, world y upwards)
    def _cols(self, x0: float, x1: float) -> slice:
        c0 = round((x0 + self.view) * self._px_per_m)
        c1 = round((x1 + self.view) * self._px_per_m)
        c0, c1 = max(0, min(self.size, c0)), max(0, min(self.size, c1))
        return slice(c0, min(self.size, max(c1, c0 + 1)))  # at least 1 px wide when inside the view

    def _rows(self, y0: float, y1: float) -> slice:
        r0 = round((self.view - y1) * self._px_per_m)
        r1 = round((self.view - y0) * self._px_per_m)
        r0, r1 = max(0, min(self.size, r0)), max(0, min(self.size, r1))
        return slice(r0, min(self.size, max(r1, r0 + 1)))

    def _fill(self, image, xs, ys, color, alpha: float = 1.0) -> None:
        if xs[1] < -self.view or xs[0] > self.view or ys[1] < -self.view or ys[0] > self.view:
            return  # entirely outside the view
        rows, cols = self._rows(*ys), self._cols(*xs)
        if alpha >= 1.0:
            image[rows, cols] = color
        else:
            _blend(image, rows, cols, color, alpha)

    def _background(self, theta1: float, theta2: float) -> NDArray[np.uint8]:
        key = (theta1, theta2)
        if key not in self._backgrounds:
            p = self.params
            img = self._base.copy()
            w = p.car_width / 2.0
            # danger zones in world coordinates along each road: front positions minus R/2
            z1 = (p.zone_entry(theta1) - p.crossing, p.zone_exit - p.crossing)
            z2 = (p.zone_entry(theta2) - p.crossing, p.zone_exit - p.crossing)
            self._fill(img, z1, (-w, w), CAR_COLORS[0], alpha=0.45)
            self._fill(img, (-w, w), z2, CAR_COLORS[1], alpha=0.45)
            if len(self._backgrounds) > 16:  # θ is per episode; keep the cache small
                self._backgrounds.clear()
            self._backgrounds[key] = img
        return self._backgrounds[key]

    def frame(self, x: ArrayLike, t: float, theta: ArrayLike) -> NDArray[np.uint8]:
        """One picture.

        Parameters
        ----------
        x : array (4,)
            Joint state (d1, v1, d2, v2) [m, m/s].
        t : float
            Time [s], printed in the top-left corner.
        theta : array (2,)
            (θ1, θ2), which set the shaded danger zones.

        Returns
        -------
        array (size, size, 3) uint8
        """
        d1, _, d2, _ = np.asarray(x, dtype=np.float64).tolist()
        theta1, theta2 = np.asarray(theta, dtype=np.float64).tolist()
        p = self.params
        img = self._background(theta1, theta2).copy()
        w, length, c = p.car_width / 2.0, p.car_length, p.crossing
        front1, front2 = d1 - c, d2 - c
        self._fill(img, (front1 - length, front1), (-w, w), CAR_COLORS[0])
        self._fill(img, (-w, w), (front2 - length, front2), CAR_COLORS[1])
        # a dark strip at each car's front shows its heading
        nose = min(0.6, length / 4)
        self._fill(img, (front1 - nose, front1), (-w, w), (20, 40, 80))
        self._fill(img, (-w, w), (front2 - nose, front2), (110, 50, 0))
        scale = max(1, self.size // 160)
        lo, hi = p.physical_zone
        if lo <= d1 <= hi and lo <= d2 <= hi:  # the cars overlap: red frame
            edge = 2 * scale
            img[:edge], img[-edge:], img[:, :edge], img[:, -edge:] = _COLLISION, _COLLISION, _COLLISION, _COLLISION
        draw_text(img, f"t={t:.2f}s", 2 * scale, 2 * scale, scale)
        draw_text(img, f"car1 θ={theta1:g}", self.size - 8 * scale, 2 * scale, scale, CAR_COLORS[0])
        label = f"car2 θ={theta2:g}"
        draw_text(img, label, 2 * scale, self.size - (4 * len(label) + 2) * scale, scale, CAR_COLORS[1])
        return img


class HumanWindow:
    """A matplotlib window that shows frames; without an interactive backend it warns once and shows nothing."""

    def __init__(self, title: str = "uncontrolled intersection", fps: float = 20.0) -> None:
        import matplotlib
        import matplotlib.pyplot as plt

        self._plt = plt
        self._pause = 1.0 / fps
        backend = matplotlib.get_backend().lower()
        self.interactive = not (
            backend in {"agg", "pdf", "ps", "svg", "pgf", "cairo", "template"} or "inline" in backend
        )
        if not self.interactive:
            warnings.warn(
                f"render_mode='human' needs an interactive matplotlib backend (found {backend!r}, no display?); "
                "nothing will be shown. Use render_mode='rgb_array' to get images.",
                stacklevel=3,
            )
        self._title = title
        self._fig = None
        self._image = None

    def show(self, frame: NDArray[np.uint8]) -> None:
        """Draw ``frame`` (H, W, 3) uint8 and let the GUI process events for one frame period."""
        if not self.interactive:
            return
        plt = self._plt
        if self._fig is None or not plt.fignum_exists(self._fig.number):
            self._fig, ax = plt.subplots(num=self._title)
            ax.set_axis_off()
            self._image = ax.imshow(frame)
            plt.show(block=False)
        else:
            self._image.set_data(frame)
        self._fig.canvas.draw_idle()
        plt.pause(self._pause)

    def close(self) -> None:
        """Close the window."""
        if self._fig is not None:
            self._plt.close(self._fig)
            self._fig = None
