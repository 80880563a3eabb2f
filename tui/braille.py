"""Braille drawing: a terminal cell holds 2x4 dots, which on usual fonts (cells twice as tall
as wide) are near-square, so a view drawn with the same centimetres per dot on both axes keeps
the obstacles round and to scale. No dependency and no clock: the same data always draws the
same characters (snapshot tests), and a redraw is a few numpy operations (10 Hz in little CPU).
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import ArrayLike, NDArray
from rich.segment import Segment
from rich.style import Style

FloatArray = NDArray[np.float64]

# the bit of dot (row dy 0..3, column dx 0..1) inside a braille character (U+2800 + bits)
_DOT_BITS = np.array([[0x01, 0x08], [0x02, 0x10], [0x04, 0x20], [0x40, 0x80]], dtype=np.uint8)


@dataclass(frozen=True)
class Frame:
    """World (u, v) in cm to dots: the same scale on both axes, v upwards, the content centred."""

    cols: int
    rows: int
    u_min: float
    v_min: float
    cm_per_dot: float

    @classmethod
    def fit(cls, cols: int, rows: int, lo: ArrayLike, hi: ArrayLike) -> Frame:
        """The largest scale that shows the box [lo, hi] in cols x rows cells."""
        lo_a, hi_a = np.asarray(lo, dtype=float), np.asarray(hi, dtype=float)
        span = np.maximum(hi_a - lo_a, 1e-6)
        w, h = max(2 * cols, 1), max(4 * rows, 1)
        cm = float(max(span[0] / (w - 1), span[1] / (h - 1), 1e-6))
        centre = 0.5 * (lo_a + hi_a)
        return cls(cols, rows, centre[0] - 0.5 * (w - 1) * cm, centre[1] - 0.5 * (h - 1) * cm, cm)

    def dots(self, uv: ArrayLike) -> NDArray[np.int64]:
        """(N, 2) world points -> (N, 2) dot (column, row from the top), rounded."""
        p = np.asarray(uv, dtype=float).reshape(-1, 2)
        col = np.rint((p[:, 0] - self.u_min) / self.cm_per_dot)
        row = (4 * self.rows - 1) - np.rint((p[:, 1] - self.v_min) / self.cm_per_dot)
        return np.stack([col, row], axis=1).astype(np.int64)

    def cell(self, u: float, v: float) -> tuple[int, int]:
        """The cell (column, row) that holds world point (u, v)."""
        (dc, dr) = self.dots([[u, v]])[0]
        return int(dc) // 2, int(dr) // 4


@dataclass
class Layer:
    """Dots of one colour. Layers drawn later cover earlier ones cell by cell."""

    style: Style
    bits: NDArray[np.uint8]


@dataclass
class Canvas:
    frame: Frame
    layers: list[Layer] = field(default_factory=list)
    labels: dict[tuple[int, int], tuple[str, Style]] = field(default_factory=dict)

    def layer(self, style: Style) -> Layer:
        lay = Layer(style, np.zeros((self.frame.rows, self.frame.cols), dtype=np.uint8))
        self.layers.append(lay)
        return lay

    def points(self, layer: Layer, uv: ArrayLike) -> None:
        d = self.frame.dots(uv)
        keep = (d[:, 0] >= 0) & (d[:, 0] < 2 * self.frame.cols)
        keep &= (d[:, 1] >= 0) & (d[:, 1] < 4 * self.frame.rows)
        d = d[keep]
        np.bitwise_or.at(
            layer.bits, (d[:, 1] // 4, d[:, 0] // 2), _DOT_BITS[d[:, 1] % 4, d[:, 0] % 2]
        )

    def polyline(self, layer: Layer, uv: ArrayLike) -> None:
        """Straight segments between consecutive points, a dot at least every half dot."""
        p = np.asarray(uv, dtype=float).reshape(-1, 2)
        if len(p) < 2:
            self.points(layer, p)
            return
        seg = np.diff(p, axis=0)
        step = 0.5 * self.frame.cm_per_dot
        n = np.clip(np.ceil(np.hypot(seg[:, 0], seg[:, 1]) / step), 1, 4000).astype(np.int64)
        which = np.repeat(np.arange(len(seg)), n)
        first = np.cumsum(n) - n
        t = (np.arange(int(n.sum())) - first[which] + 1) / n[which]
        self.points(layer, np.vstack([p[:1], p[which] + t[:, None] * seg[which]]))

    def circle(self, layer: Layer, centre: ArrayLike, radius: float) -> None:
        c = np.asarray(centre, dtype=float).reshape(2)
        k = int(max(12, np.ceil(2 * np.pi * radius / (0.5 * self.frame.cm_per_dot))))
        a = np.linspace(0.0, 2 * np.pi, k, endpoint=False)
        self.points(layer, c + radius * np.stack([np.cos(a), np.sin(a)], axis=1))

    def label(self, u: float, v: float, text: str, style: Style) -> None:
        """A character (or a short word) over the dots, starting at the cell of (u, v)."""
        col, row = self.frame.cell(u, v)
        for i, ch in enumerate(text):
            if 0 <= col + i < self.frame.cols and 0 <= row < self.frame.rows:
                self.labels[(col + i, row)] = (ch, style)

    def lines(self, background: Style | None = None) -> list[list[Segment]]:
        """One list of segments per row: runs of one style, braille or spaces (vectorised:
        this runs for every view at every state)."""
        rows, cols = self.frame.rows, self.frame.cols
        top = np.full((rows, cols), -1, dtype=np.int64)
        bits = np.zeros((rows, cols), dtype=np.int64)
        for i, lay in enumerate(self.layers):
            on = lay.bits != 0
            top[on] = i
            bits[on] = lay.bits[on]
        styles = [lay.style for lay in self.layers]
        styles.append(background or Style())  # index -1: the blank cells
        codes = np.where(top >= 0, 0x2800 + bits, 0x20)
        label_rows: dict[int, list[tuple[int, str, Style]]] = {}
        for (c, r), (ch, st) in self.labels.items():
            label_rows.setdefault(r, []).append((c, ch, st))
        out: list[list[Segment]] = []
        for r in range(rows):
            chars = list(map(chr, codes[r].tolist()))
            sid = top[r].tolist()
            for c, ch, st in label_rows.get(r, ()):
                chars[c] = ch
                sid[c] = len(styles)
                styles.append(st)
            cuts = [0, *(np.flatnonzero(np.diff(np.array(sid))) + 1).tolist(), cols]
            out.append(
                [Segment("".join(chars[a:b]), styles[sid[a]]) for a, b in itertools.pairwise(cuts)]
            )
        return out

    def text(self) -> str:
        """The drawing as plain text (tests read it)."""
        return "\n".join("".join(s.text for s in row) for row in self.lines())
