"""kernels/raytet.h: a brute-force OpenCL caster (every ray x every cell) vs the float64 oracle."""

from __future__ import annotations

import numpy as np
import pytest
from oracle import render_reference

from viewer.model import Camera, TetMesh, TransferFunction

cl = pytest.importorskip("pyopencl")

BRUTE = r"""
#include "raytet.h"
#include "integrate.h"
// one work item a pixel; segments sorted by insertion (small meshes only)
__kernel void brute(__global const float4 *eyev, __global const float4 *worldv, __global const int4 *cells,
                    int ncells, float16 cam, __global const float8 *tf, int ntf, __global float4 *out) {
    int px = get_global_id(0), py = get_global_id(1);
    int w = get_global_size(0), h = get_global_size(1);
    float X = (2.0f * (px + 0.5f) / w - 1.0f) * cam.s0, Y = (1.0f - 2.0f * (py + 0.5f) / h) * cam.s1;
    int par = (int)cam.s2;
    float3 o = par ? (float3)(X, Y, 0.0f) : (float3)(0.0f);
    float3 d = par ? (float3)(0.0f, 0.0f, 1.0f) : (float3)(X, Y, 1.0f);
    float zf[64], zb[64], sf[64], sb[64]; int m = 0;
    for (int c = 0; c < ncells && m < 64; c++) {
        int4 id = cells[c];
        float3 v[4] = {eyev[id.x].xyz, eyev[id.y].xyz, eyev[id.z].xyz, eyev[id.w].xyz};
        float3 k[4] = {worldv[id.x].xyz, worldv[id.y].xyz, worldv[id.z].xyz, worldv[id.w].xyz};
        float s[4] = {eyev[id.x].w, eyev[id.y].w, eyev[id.z].w, eyev[id.w].w};
        ug_tet t;
        if (!ug_tet_setup(v, k, s, &t)) continue;
        float a, b, sa, sbb;
        if (ug_tet_ray(&t, o, d, 0.0f, &a, &b, &sa, &sbb)) {
            int j = m++;
            while (j > 0 && zf[j - 1] > a) { zf[j] = zf[j-1]; zb[j] = zb[j-1]; sf[j] = sf[j-1]; sb[j] = sb[j-1]; j--; }
            zf[j] = a; zb[j] = b; sf[j] = sa; sb[j] = sbb;
        }
    }
    ug_ray ray; ray.rgb = (float3)(0.0f); ray.T = 1.0f;
    float dl = length(d);
    for (int j = 0; j < m; j++) ug_segment(&ray, tf, ntf, sf[j], sb[j], (zb[j] - zf[j]) * dl);
    out[py * w + px] = (float4)(ray.rgb, 1.0f - ray.T);
}
"""


def cube_grid(n: int) -> TetMesh:
    """n^3 unit hexes, 5 tets each with the parity-alternating split (conforming)."""
    g = np.stack(np.meshgrid(*[np.arange(n + 1)] * 3, indexing="ij"), -1).reshape(-1, 3).astype(np.float32)
    idx = lambda i, j, k: (i * (n + 1) + j) * (n + 1) + k  # noqa: E731
    cells = []
    for i in range(n):
        for j in range(n):
            for k in range(n):
                c = [idx(i + a, j + b, k + e) for a, b, e in
                     [(0, 0, 0), (1, 0, 0), (1, 1, 0), (0, 1, 0), (0, 0, 1), (1, 0, 1), (1, 1, 1), (0, 1, 1)]]
                if (i + j + k) % 2 == 0:
                    t = [(0, 1, 3, 4), (1, 2, 3, 6), (1, 4, 5, 6), (3, 4, 6, 7), (1, 3, 4, 6)]
                else:
                    t = [(0, 1, 2, 5), (0, 2, 3, 7), (0, 4, 5, 7), (2, 5, 6, 7), (0, 2, 5, 7)]
                cells += [[c[a] for a in tt] for tt in t]
    cells = np.array(cells)
    m = TetMesh(g, cells, np.sin(g[:, 0]) + 0.3 * g[:, 1] * g[:, 2] / max(n, 1))
    vol = m.signed_volumes()
    m.cells[vol < 0] = m.cells[vol < 0][:, [0, 2, 1, 3]]
    return m


def brute_render(mesh, cam, tf, w, h):
    from viewer.render.cl import get_runtime, kernels_dir

    rt = get_runtime()
    prg = cl.Program(rt.context, BRUTE).build(options=[f"-I{kernels_dir()}"])
    eye = cam.to_eye(mesh.points).astype(np.float32)
    ev = np.concatenate([eye, mesh.scalar[:, None]], 1).astype(np.float32)
    wv = np.concatenate([mesh.points, np.zeros((mesh.n_points, 1), np.float32)], 1)
    sx, sy = cam.screen_scale(w, h)
    cam16 = np.zeros(16, np.float32)
    cam16[:3] = sx, sy, float(cam.parallel_projection)
    table = tf.table()
    mf = cl.mem_flags
    buf = lambda a: cl.Buffer(rt.context, mf.READ_ONLY | mf.COPY_HOST_PTR, hostbuf=np.ascontiguousarray(a))  # noqa: E731
    out = np.empty((h, w, 4), np.float32)
    ob = cl.Buffer(rt.context, mf.WRITE_ONLY, out.nbytes)
    prg.brute(rt.queue, (w, h), None, buf(ev), buf(wv), buf(mesh.cells.astype(np.int32)), np.int32(mesh.n_cells),
              cam16.view(cl.cltypes.float16)[0], buf(table), np.int32(len(table)), ob)
    cl.enqueue_copy(rt.queue, out, ob)
    return out


@pytest.mark.parametrize("parallel", [False, True])
def test_brute_kernel_matches_oracle_through_edges(parallel):
    mesh = cube_grid(3)
    if parallel:
        # axis-aligned, 0.5 world units a pixel, focal point offset by a quarter: every other
        # pixel ray runs exactly (bitwise) along grid lines, i.e. inside shared faces and edges
        cam = Camera(position=[0.25, 0.25, 20.0], focal_point=[0.25, 0.25, 1.5], view_up=[0, 1, 0],
                     parallel_projection=True, parallel_scale=4.0)
        size = 16
    else:
        cam = Camera.reset_to(mesh.bounds).azimuth(20).elevation(15)
        size = 24
    tf = TransferFunction.default(mesh.scalar_range, mesh.bounds)
    ref = render_reference(mesh, cam, tf, size, size)
    got = brute_render(mesh, cam, tf, size, size)
    assert ref[..., 3].max() > 0.3
    assert np.abs(got - ref).max() < 1 / 255


def test_constant_cube_closed_form():
    mesh = cube_grid(2)
    mesh.scalar[:] = 1.0
    cam = Camera.reset_to(mesh.bounds)
    cam.parallel_projection = True
    tf = TransferFunction(color=[[0, 1, 1, 1], [2, 1, 1, 1]], opacity=[[0, 0.7], [2, 0.7]], unit_distance=1.3)
    ref = render_reference(mesh, cam, tf, 16, 16)
    inside = ref[..., 3] > 0
    assert np.allclose(ref[inside, 3], 1 - np.exp(-0.7 / 1.3 * 2.0), atol=1e-12)
    assert np.allclose(ref[inside, 0], ref[inside, 3], atol=1e-12)  # white emission: colour == opacity
