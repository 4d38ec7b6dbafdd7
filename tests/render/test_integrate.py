"""The exact segment integral: closed form vs quadrature, and the OpenCL header vs the float64 oracle."""

from __future__ import annotations

import numpy as np
import pytest
from oracle import integrate_segments, psi

from viewer.model import TransferFunction

scipy = pytest.importorskip("scipy")


def _quad_psi(gf: float, gb: float) -> float:
    from scipy.integrate import quad

    return quad(lambda u: np.exp(-gf * u - (gb - gf) * u * u / 2), 0, 1, epsabs=1e-14, epsrel=1e-12)[0]


def test_psi_closed_form_matches_quadrature():
    rng = np.random.default_rng(1)
    pairs = np.concatenate([rng.uniform(0, 3, (100, 2)), rng.uniform(0, 0.1, (50, 2)),
                            rng.uniform(0, 80, (50, 2)), [[0, 0], [2, 2], [0.05, 0.0501], [90, 0], [0, 90]]])
    for gf, gb in pairs:
        assert psi(gf, gb) == pytest.approx(_quad_psi(gf, gb), rel=1e-9, abs=1e-15)


def _brute_segment(tf: TransferFunction, sf: float, sb: float, length: float, n: int = 200_000):
    """Midpoint rule on the ODE, float64: colour and transmittance of one segment."""
    t = (np.arange(n) + 0.5) / n
    s = sf + (sb - sf) * t
    dt = length / n
    tau = tf.tau(s)
    c = tf.rgb(s)
    depth = np.cumsum(tau * dt) - 0.5 * tau * dt
    rgb = (c * (tau * np.exp(-depth) * dt)[:, None]).sum(0)
    return rgb, float(np.exp(-(tau * dt).sum()))


NARROW = TransferFunction(color=[[0, 0.1, 0.2, 0.9], [1, 0.9, 0.3, 0.1]],
                          opacity=[[0, 0.0], [0.48, 0.0], [0.5, 1.0], [0.52, 0.0], [1, 0.05]],
                          unit_distance=0.05)


@pytest.mark.parametrize("sf,sb,length", [(0.0, 1.0, 1.0), (1.0, 0.0, 1.0), (0.49, 0.51, 0.3),
                                          (0.3, 0.3, 2.0), (-0.5, 1.5, 0.7), (0.51, 0.2, 0.01)])
def test_oracle_segment_matches_brute_force(sf, sb, length):
    rgb, T = integrate_segments(NARROW, np.array([sf]), np.array([sb]), np.array([length]))
    brgb, bT = _brute_segment(NARROW, sf, sb, length)
    assert np.allclose(rgb[0], brgb, atol=2e-6)
    assert T[0] == pytest.approx(bT, abs=2e-6)


SEGMENT_KERNEL = r"""
#include "integrate.h"
__kernel void psi_k(__global const float2 *g, __global float *out) {
    int i = get_global_id(0);
    out[i] = (float)ug_psi(R(g[i].x), R(g[i].y));
}
__kernel void seg_k(__global const float4 *seg, __global const float8 *tf, int n, __global float4 *out) {
    int i = get_global_id(0);
    ug_ray ray; ray.rgb = (float3)(0.0f); ray.T = 1.0f;
    ug_segment(&ray, tf, n, seg[i].x, seg[i].y, seg[i].z);
    out[i] = (float4)(ray.rgb, ray.T);
}
"""


@pytest.fixture(scope="module")
def prog():
    cl = pytest.importorskip("pyopencl")
    from viewer.render.cl import get_runtime, kernels_dir

    rt = get_runtime()
    return rt, cl.Program(rt.context, SEGMENT_KERNEL).build(options=[f"-I{kernels_dir()}"])


def test_kernel_psi_matches_oracle(prog):
    import pyopencl as cl

    rt, prg = prog
    rng = np.random.default_rng(2)
    g = np.concatenate([rng.uniform(0, 3, (2000, 2)), rng.uniform(0, 0.12, (2000, 2)),
                        rng.uniform(0, 200, (2000, 2)), rng.exponential(1e-3, (500, 2))]).astype(np.float32)
    g[:300, 1] = g[:300, 0]  # constant extinction
    out = np.empty(len(g), np.float32)
    mf = cl.mem_flags
    gb = cl.Buffer(rt.context, mf.READ_ONLY | mf.COPY_HOST_PTR, hostbuf=g)
    ob = cl.Buffer(rt.context, mf.WRITE_ONLY, out.nbytes)
    prg.psi_k(rt.queue, (len(g),), None, gb, ob)
    cl.enqueue_copy(rt.queue, out, ob)
    ref = psi(g[:, 0].astype(np.float64), g[:, 1].astype(np.float64))
    assert np.max(np.abs(out - ref) / ref) < 2e-6


def test_kernel_segment_matches_oracle(prog):
    import pyopencl as cl

    rt, prg = prog
    rng = np.random.default_rng(3)
    m = 5000
    seg = np.zeros((m, 4), np.float32)
    seg[:, 0] = rng.uniform(-0.2, 1.2, m)
    seg[:, 1] = rng.uniform(-0.2, 1.2, m)
    seg[:500, 1] = seg[:500, 0]
    seg[:, 2] = rng.exponential(0.3, m)
    table = NARROW.table()
    out = np.empty((m, 4), np.float32)
    mf = cl.mem_flags
    sb = cl.Buffer(rt.context, mf.READ_ONLY | mf.COPY_HOST_PTR, hostbuf=seg)
    tb = cl.Buffer(rt.context, mf.READ_ONLY | mf.COPY_HOST_PTR, hostbuf=table)
    ob = cl.Buffer(rt.context, mf.WRITE_ONLY, out.nbytes)
    prg.seg_k(rt.queue, (m,), None, sb, tb, np.int32(len(table)), ob)
    cl.enqueue_copy(rt.queue, out, ob)
    rgb, T = integrate_segments(NARROW, seg[:, 0].astype(np.float64), seg[:, 1].astype(np.float64),
                                seg[:, 2].astype(np.float64))
    assert np.max(np.abs(out[:, :3] - rgb)) < 1e-5
    assert np.max(np.abs(out[:, 3] - T)) < 1e-5
