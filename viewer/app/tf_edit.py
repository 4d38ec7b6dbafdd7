"""Edits of a transfer function, as pure functions (the editor panel calls these; tests too).

Each returns a new validated :class:`TransferFunction`; control points stay
strictly increasing in the scalar, opacities in [0, 1], at least two points.
"""

from __future__ import annotations

import numpy as np

from viewer.model.transfer import TransferFunction

MIN_GAP = 1e-6  # relative to the scalar range: keeps points strictly increasing


def _gap(tf: TransferFunction) -> float:
    lo, hi = scalar_span(tf)
    return max((hi - lo) * MIN_GAP, 1e-12)


def scalar_span(tf: TransferFunction) -> tuple[float, float]:
    """The scalar interval covered by the colour and opacity points together."""
    s = np.concatenate([np.asarray(tf.opacity)[:, 0], np.asarray(tf.color)[:, 0]])
    return float(s.min()), float(s.max())


def _replace(tf: TransferFunction, **kw: object) -> TransferFunction:
    d = tf.to_dict()
    d.update(kw)
    return TransferFunction.from_dict(d)


def move_opacity_point(tf: TransferFunction, i: int, s: float, a: float) -> TransferFunction:
    """Move opacity point ``i`` to (s, a), kept between its neighbours; the end points keep their s."""
    pts = [list(p) for p in tf.opacity]
    g = _gap(tf)
    if 0 < i < len(pts) - 1:
        s = min(max(s, pts[i - 1][0] + g), pts[i + 1][0] - g)
    else:
        s = pts[i][0]  # the ends fix the scalar range; change it with rescale()
    pts[i] = [float(s), float(min(max(a, 0.0), 1.0))]
    return _replace(tf, opacity=pts)


def add_opacity_point(tf: TransferFunction, s: float, a: float) -> TransferFunction:
    """Insert a point at (s, a) (inside the range; a point already at s is moved instead)."""
    pts = [list(p) for p in tf.opacity]
    lo, hi = pts[0][0], pts[-1][0]
    s = min(max(float(s), lo), hi)
    xs = [p[0] for p in pts]
    j = int(np.searchsorted(xs, s))
    if j < len(pts) and abs(xs[j] - s) <= _gap(tf):
        pts[j][1] = float(min(max(a, 0.0), 1.0))
    elif 0 < j < len(pts):
        pts.insert(j, [s, float(min(max(a, 0.0), 1.0))])
    return _replace(tf, opacity=pts)


def remove_opacity_point(tf: TransferFunction, i: int) -> TransferFunction:
    """Remove an inner opacity point (the two ends stay)."""
    if not 0 < i < len(tf.opacity) - 1:
        return tf
    return _replace(tf, opacity=[p for k, p in enumerate(tf.opacity) if k != i])


def move_color_point(tf: TransferFunction, i: int, s: float) -> TransferFunction:
    pts = [list(p) for p in tf.color]
    g = _gap(tf)
    lo = pts[i - 1][0] + g if i > 0 else -np.inf
    hi = pts[i + 1][0] - g if i < len(pts) - 1 else np.inf
    pts[i][0] = float(min(max(s, lo), hi))
    return _replace(tf, color=pts)


def set_color(tf: TransferFunction, i: int, rgb: tuple[float, float, float]) -> TransferFunction:
    pts = [list(p) for p in tf.color]
    pts[i][1:] = [float(min(max(c, 0.0), 1.0)) for c in rgb]
    return _replace(tf, color=pts)


def add_color_point(tf: TransferFunction, s: float) -> TransferFunction:
    """Insert a colour point at s with the colour the function has there."""
    pts = [list(p) for p in tf.color]
    xs = [p[0] for p in pts]
    if any(abs(x - s) <= _gap(tf) for x in xs):
        return tf
    j = int(np.searchsorted(xs, s))
    pts.insert(j, [float(s), *map(float, tf.rgb(s))])
    return _replace(tf, color=pts)


def remove_color_point(tf: TransferFunction, i: int) -> TransferFunction:
    if len(tf.color) <= 2:
        return tf
    return _replace(tf, color=[p for k, p in enumerate(tf.color) if k != i])


def rescale(tf: TransferFunction, lo: float, hi: float) -> TransferFunction:
    """Map every colour and opacity point linearly from the current span onto [lo, hi]."""
    if not hi > lo:
        raise ValueError("scalar range needs min < max")
    a, b = scalar_span(tf)
    k = (hi - lo) / ((b - a) or 1.0)
    opacity = [[lo + (s - a) * k, v] for s, v in tf.opacity]
    color = [[lo + (s - a) * k, *c] for s, *c in tf.color]
    return _replace(tf, opacity=opacity, color=color)


def set_unit_distance(tf: TransferFunction, d: float) -> TransferFunction:
    return _replace(tf, unit_distance=float(max(d, 1e-12)))
