"""The test oracle: a float64 NumPy ray caster that intersects every ray with every cell.

Slow by design (rays x cells), for small meshes and small images only. It is
independent of the OpenCL kernels: intersections in float64, segment
integrals through SciPy's ``erfcx`` and ``dawsn`` (SciPy is a test
dependency). Every renderer must match it within 1/255 per channel.
"""

from __future__ import annotations

import numpy as np

from viewer.model import Camera, TetMesh, TransferFunction


def psi(gf: np.ndarray, gb: np.ndarray) -> np.ndarray:
    """integral_0^1 exp(-gf u - (gb - gf) u^2 / 2) du, float64, vectorized (gf, gb >= 0)."""
    from scipy.special import dawsn, erfcx

    gf = np.asarray(gf, dtype=np.float64)
    gb = np.asarray(gb, dtype=np.float64)
    delta = gb - gf
    zeta = np.exp(-0.5 * (gf + gb))
    q = np.sqrt(2 * np.abs(delta))
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        up = np.sqrt(np.pi) / q * (erfcx(gf / q) - zeta * erfcx(gb / q))
        down = 2 / q * (dawsn(gf / q) - zeta * dawsn(gb / q))
        const = np.where(gf + gb > 0, (1 - zeta) / (0.5 * (gf + gb)), 1.0)
    out = np.where(delta > 0, up, down)
    out = np.where(np.abs(delta) <= 1e-9 * np.maximum(gf, gb) + 1e-300, const, out)
    # small optical depth: Taylor series of exp(-T) (avoids 0/0 as q -> 0)
    a, b = gf, 0.5 * delta
    m = [a / 2 + b / 3, a * a / 3 + a * b / 2 + b * b / 5,
         a ** 3 / 4 + 0.6 * a * a * b + 0.5 * a * b * b + b ** 3 / 7,
         a ** 4 / 5 + 2 / 3 * a ** 3 * b + 6 / 7 * a * a * b * b + 0.5 * a * b ** 3 + b ** 4 / 9,
         a ** 5 / 6 + 5 / 7 * a ** 4 * b + 10 / 8 * a ** 3 * b * b + 10 / 9 * a * a * b ** 3
         + 5 / 10 * a * b ** 4 + b ** 5 / 11]
    taylor = 1 - m[0] + m[1] / 2 - m[2] / 6 + m[3] / 24 - m[4] / 120
    return np.where(np.maximum(gf, gb) <= 0.05, taylor, out)


def _piece(cf: np.ndarray, tf_: np.ndarray, cb: np.ndarray, tb: np.ndarray, length: np.ndarray):
    gf, gb = tf_ * length, tb * length
    zeta = np.exp(-0.5 * (gf + gb))
    p = psi(gf, gb)
    rgb = cf * (1 - p)[..., None] + cb * (p - zeta)[..., None]
    return rgb, zeta


def integrate_segments(tf: TransferFunction, sf: np.ndarray, sb: np.ndarray,
                       length: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Exact colour (premultiplied, (m, 3)) and transmittance (m,) of m segments, float64.

    Each segment is split at every colour *and* opacity control point.
    """
    sf = np.asarray(sf, np.float64)
    sb = np.asarray(sb, np.float64)
    length = np.asarray(length, np.float64)
    ks, _, _ = tf.breakpoints()
    edges = np.concatenate([[-np.inf], ks, [np.inf]])
    lo, hi = np.minimum(sf, sb), np.maximum(sf, sb)
    ds = sb - sf
    pieces = []
    for j in range(edges.size - 1):  # interval j of the scalar axis, pieces in scalar order
        a = np.clip(edges[j], lo, hi)
        b = np.clip(edges[j + 1], lo, hi)
        with np.errstate(divide="ignore", invalid="ignore"):
            frac = np.where(ds != 0, (b - a) / np.abs(ds), np.where((lo >= edges[j]) & (lo < edges[j + 1]), 1.0, 0.0))
        # endpoints in ray order
        s0 = np.where(ds >= 0, a, b)
        s1 = np.where(ds >= 0, b, a)
        rgb, zeta = _piece(tf.rgb(s0), tf.tau(s0), tf.rgb(s1), tf.tau(s1), length * frac)
        pieces.append((rgb, zeta))
    rgb_asc, t_asc = np.zeros(sf.shape + (3,)), np.ones(sf.shape)
    for rgb, zeta in pieces:
        rgb_asc += t_asc[..., None] * rgb
        t_asc *= zeta
    rgb_dsc, t_dsc = np.zeros(sf.shape + (3,)), np.ones(sf.shape)
    for rgb, zeta in reversed(pieces):
        rgb_dsc += t_dsc[..., None] * rgb
        t_dsc *= zeta
    up = (ds >= 0)[..., None]
    return np.where(up, rgb_asc, rgb_dsc), np.where(ds >= 0, t_asc, t_dsc)


def _faces(mesh: TetMesh, eye: np.ndarray):
    """Outward face planes in eye space; each face from its vertices in a canonical order."""
    cells = mesh.cells.astype(np.int64)
    v = eye[cells]  # (t, 4, 3)
    n_all, h_all, w_all = [], [], []
    for i in range(4):
        idx = np.stack([cells[:, (i + k) % 4] for k in (1, 2, 3)], axis=1)
        order = np.argsort(idx, axis=1)
        pts = np.take_along_axis(v[:, [(i + 1) % 4, (i + 2) % 4, (i + 3) % 4]], order[..., None], axis=1)
        n = np.cross(pts[:, 1] - pts[:, 0], pts[:, 2] - pts[:, 0])
        h = np.einsum("ij,ij->i", n, pts[:, 0])
        hv = h - np.einsum("ij,ij->i", n, v[:, i])
        flip = hv < 0
        sgn = np.where(flip, -1.0, 1.0)
        n_all.append(n * sgn[:, None])
        h_all.append(h * sgn)
        with np.errstate(divide="ignore"):
            w_all.append(1.0 / np.abs(hv))
    n = np.stack(n_all, 1)
    # a ray inside a face plane: the origin perturbed by eps*x + eps^2*y decides (as kernels/raytet.h)
    claims = (n[..., 0] < 0) | ((n[..., 0] == 0) & (n[..., 1] < 0))
    return n, np.stack(h_all, 1), np.stack(w_all, 1), claims


def render_reference(mesh: TetMesh, camera: Camera, tf: TransferFunction, width: int, height: int,
                     over_background: bool = False) -> np.ndarray:
    """Premultiplied RGBA (height, width, 4) float64; with ``over_background`` the RGB is over tf.background."""
    eye = camera.to_eye(mesh.points)
    n, h, w, claims = _faces(mesh, eye)
    good = np.isfinite(w).all(axis=1)
    n, h, w, claims = n[good], h[good], w[good], claims[good]
    scal = mesh.scalar.astype(np.float64)[mesh.cells[good]]  # (t, 4)
    o, d = camera.rays(width, height)
    o = o.reshape(-1, 3)
    d = d.reshape(-1, 3)
    dlen = np.linalg.norm(d, axis=1)
    out = np.zeros((o.shape[0], 4))
    step = max(1, 2_000_000 // max(1, 4 * n.shape[0]))
    for r0 in range(0, o.shape[0], step):
        out[r0:r0 + step] = _cast(o[r0:r0 + step], d[r0:r0 + step], dlen[r0:r0 + step],
                                  n, h, w, claims, scal, tf)
    img = out.reshape(height, width, 4)
    if over_background:
        img = img.copy()
        img[..., :3] += (1 - img[..., 3:4]) * np.asarray(tf.background)
    return img


def _cast(o, d, dlen, n, h, w, claims, scal, tf):
    den = np.einsum("cfk,rk->rcf", n, d)
    num = h[None] - np.einsum("cfk,rk->rcf", n, o)
    with np.errstate(divide="ignore", invalid="ignore"):
        z = num / den
    zin = np.max(np.where(den < 0, z, 0.0), axis=2)
    zout = np.min(np.where(den > 0, z, np.inf), axis=2)
    outside = ((den == 0) & ((num < 0) | ((num == 0) & ~claims[None]))).any(axis=2)
    hit = (zin < zout) & ~outside
    ri, ci = np.nonzero(hit)
    zf, zb = zin[ri, ci], zout[ri, ci]

    def scalar_at(zz):
        p = o[ri] + zz[:, None] * d[ri]
        lam = np.clip((h[ci] - np.einsum("mfk,mk->mf", n[ci], p)) * w[ci], 0, 1)
        return (lam * scal[ci]).sum(1) / np.maximum(lam.sum(1), 1e-300)

    sf, sb = scalar_at(zf), scalar_at(zb)
    rgb, trans = integrate_segments(tf, sf, sb, (zb - zf) * dlen[ri])
    res = np.zeros((o.shape[0], 4))
    if ri.size == 0:
        return res
    order = np.lexsort((zf, ri))
    ri, rgb, trans = ri[order], rgb[order], trans[order]
    acc_rgb = np.zeros((o.shape[0], 3))
    acc_t = np.ones(o.shape[0])
    start = np.searchsorted(ri, np.arange(o.shape[0]))
    rank = np.arange(ri.size) - start[ri]
    for k in range(int(rank.max()) + 1):
        sel = rank == k
        rr = ri[sel]
        acc_rgb[rr] += acc_t[rr, None] * rgb[sel]
        acc_t[rr] *= trans[sel]
    res[:, :3] = acc_rgb
    res[:, 3] = 1 - acc_t
    return res
