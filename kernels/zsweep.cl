// ZSweep batched for data-parallel kernels (DESIGN.md section 4), one screen tile at a time.
//
// Cells come packed: float16 = 4 vertices x (x_eye, y_eye, z_eye, s), the 4 vertices in
// increasing global vertex id. The canonical face order of ug_tet_setup then only needs the
// local index as key: every cell sharing a face orders its vertices alike, so shared faces
// give bitwise the same plane (watertight), whichever batch, tile or metacell a cell came from.
//
// Per tile pixel: a pending list of at most K segments (z_front, z_back, s_front, s_back)
// and the accumulated ray (premultiplied rgb, T).
//   zs_intersect: one work item per batch cell (or rows of a big cell); appends a segment to every pixel it covers.
//                 A full list sets flags[0] (overflow); the host restores the counts and
//                 retries a smaller batch, so no segment is ever dropped.
//   zs_composite: one work item per pixel; sorts its list by z_front and composites the
//                 segments that start before the sweep depth Z (final: every cell not yet
//                 intersected has its front-most vertex at depth >= Z), keeps the rest.
//                 flags[1] counts pixels still not opaque (tile early termination), flags[2]
//                 is the most segments a pixel got from the batch and flags[3] the most a
//                 pixel keeps pending: the host sizes the next batch from them.
#include "raytet.h"
#include "raster.h"
#include "integrate.h"

#define UG_T_MIN (1.0f - UG_OPAQUE)

typedef struct {
    int x0, y0, tw, th;   // tile origin and size in image pixels
    int W, H;             // image size
    float sx, sy;         // Camera.screen_scale
    int parallel;
} zs_view;

UG_INLINE void zs_ray(const zs_view *v, int i, int j, float3 *o, float3 *d) {
    // exactly as tests/test_raytet.py and every other renderer: pixel centres in float32
    float X = (2.0f * ((float)i + 0.5f) / (float)v->W - 1.0f) * v->sx;
    float Y = (1.0f - 2.0f * ((float)j + 0.5f) / (float)v->H) * v->sy;
    *o = v->parallel ? (float3)(X, Y, 0.0f) : (float3)(0.0f);
    *d = v->parallel ? (float3)(0.0f, 0.0f, 1.0f) : (float3)(X, Y, 1.0f);
}

// Conservative pixel range [i0, i1] x [j0, j1] of a cell, clipped to the tile; the projected
// vertices (continuous pixel coordinates) in px, py. Returns 0 if empty, 2 if a vertex is at or
// behind the eye (then the range is the whole tile and px, py are not set).
UG_INLINE int zs_cover(const zs_view *v, const float4 p[4], float px[4], float py[4],
                    int *i0, int *i1, int *j0, int *j1) {
    float xlo = INFINITY, xhi = -INFINITY, ylo = INFINITY, yhi = -INFINITY;
    int behind = 0;
    for (int k = 0; k < 4; k++) {
        float nx, ny;
        if (v->parallel) { nx = p[k].x / v->sx; ny = p[k].y / v->sy; }
        else {
            if (!(p[k].z > 1e-6f)) { behind = 1; break; }
            nx = p[k].x / (p[k].z * v->sx); ny = p[k].y / (p[k].z * v->sy);
        }
        px[k] = (nx + 1.0f) * 0.5f * (float)v->W; py[k] = (1.0f - ny) * 0.5f * (float)v->H;
        xlo = ug_fmin(xlo, px[k]); xhi = ug_fmax(xhi, px[k]); ylo = ug_fmin(ylo, py[k]); yhi = ug_fmax(yhi, py[k]);
    }
    float tx0 = (float)v->x0, tx1 = (float)(v->x0 + v->tw - 1);
    float ty0 = (float)v->y0, ty1 = (float)(v->y0 + v->th - 1);
    if (behind) { xlo = tx0; xhi = tx1; ylo = ty0; yhi = ty1; }
    else {  // pixel i's centre i + 0.5 inside [lo, hi], widened by a pixel against rounding
        xlo = ug_fmax(ug_ceil(xlo - 0.5f) - 1.0f, tx0); xhi = ug_fmin(ug_floor(xhi - 0.5f) + 1.0f, tx1);
        ylo = ug_fmax(ug_ceil(ylo - 0.5f) - 1.0f, ty0); yhi = ug_fmin(ug_floor(yhi - 0.5f) + 1.0f, ty1);
    }
    if (!(xlo <= xhi && ylo <= yhi)) return 0;
    *i0 = (int)xlo; *i1 = (int)xhi; *j0 = (int)ylo; *j1 = (int)yhi;
    return behind ? 2 : 1;
}

// One work item per (cell, row range): a cell covering many pixels is split by rows on the
// host, so one big cell does not serialize a batch on one core.
__kernel void zs_intersect(__global const float16 *cells, __global const int4 *items, int first, int n,
                           zs_view v, __global const float4 *ray, __global int *count,
                           __global float4 *seg, int K, __global int *flags) {
    int w = get_global_id(0);
    if (w >= n) return;
    int4 it = items[first + w];  // (cell, first row, last row, 0)
    float16 q = cells[it.x];
    float4 p[4] = {q.s0123, q.s4567, q.s89ab, q.scdef};
    float3 e[4], key[4];
    float s[4];
    for (int k = 0; k < 4; k++) {
        e[k] = p[k].xyz; s[k] = p[k].w; key[k] = (float3)((float)k, 0.0f, 0.0f);
    }
    int i0, i1, j0, j1;
    float px_[4], py_[4];
    int cover = zs_cover(&v, p, px_, py_, &i0, &i1, &j0, &j1);
    if (!cover) return;
    j0 = ug_max(j0, it.y); j1 = ug_min(j1, it.z);
    if (j0 > j1) return;
    ug_tet t;
    if (!ug_tet_setup(e, key, s, &t)) return;  // flat cell: no volume, no light
    // a vertex far off screen: its crossings lose precision to cancellation; test the box
    float big = 131072.0f;
    int wide = cover == 2;
    for (int k = 0; k < 4 && !wide; k++) wide = !(ug_fabs(px_[k]) <= big && ug_fabs(py_[k]) <= big);
    ug_raster r;
    if (!wide) ug_raster_setup(&t, px_, py_, v.parallel, &r);
    for (int j = j0; j <= j1; j++) {
        int a0 = i0, a1 = i1;
        ug_row row;
        if (!wide) {
            float Y = (1.0f - 2.0f * ((float)j + 0.5f) / (float)v.H) * v.sy;  // as zs_ray
            ug_raster_row(&t, &r, v.parallel, (float)j + 0.5f, Y, &row);
            int2 c = ug_raster_cols(&row);
            a0 = ug_max(a0, c.x); a1 = ug_min(a1, c.y);
        }
        for (int i = a0; i <= a1; i++) {
            int px = (j - v.y0) * v.tw + (i - v.x0);
            if (ray[px].w < UG_T_MIN) continue;  // opaque: nothing behind counts
            float3 o, d;
            zs_ray(&v, i, j, &o, &d);
            float zf, zb, sf, sb;
            int hit = wide ? -1 : ug_raster_pixel(&r, &row, (float)i + 0.5f, v.parallel ? o.x : d.x,
                                                  &zf, &zb, &sf, &sb);
            if (hit < 0) hit = ug_tet_ray(&t, o, d, 0.0f, &zf, &zb, &sf, &sb);
            if (!hit) continue;
            int slot = atomic_inc(&count[px]);
            if (slot < K) seg[px * K + slot] = (float4)(zf, zb, sf, sb);
            else flags[0] = 1;
        }
    }
}

UG_INLINE int zs_less(float4 a, float4 b) {  // by z_front, then z_back
    return a.x < b.x || (a.x == b.x && a.y < b.y);
}

// list[0, a) is sorted (kept from the last batch), list[a, n) is this batch's, unsorted.
// The new run is insertion-sorted on its own (it is short), the two runs are composited in
// merged order up to Z, and what is left is merged through the free tail of the list:
// linear in the kept length. When the tail is too short for the new remains, an insertion
// sort of the remains does it instead.
__kernel void zs_composite(zs_view v, float Z, __global float4 *ray, __global int *count,
                           __global const int *before, __global float4 *seg, int K,
                           __global const float8 *tf, int ntf, __global int *flags) {
    int px = get_global_id(0);
    if (px >= v.tw * v.th) return;
    if (flags[0]) return;  // the batch overflowed: the host rolls it back
    int n = count[px];
    int a = ug_min(before[px], n);
    // for the host's next batch size: the most segments one pixel got from this batch
    if (n > a) atomic_max(&flags[2], n - a);
    float4 r = ray[px];
    if (r.w < UG_T_MIN) { count[px] = 0; return; }
    __global float4 *list = seg + (size_t)px * K;
    for (int c = a + 1; c < n; c++) {
        float4 x = list[c];
        int b = c - 1;
        while (b >= a && zs_less(x, list[b])) { list[b + 1] = list[b]; b--; }
        list[b + 1] = x;
    }
    float3 o, d;
    zs_ray(&v, v.x0 + px % v.tw, v.y0 + px / v.tw, &o, &d);
    float dl = length(d);
    ug_ray acc;
    acc.rgb = r.xyz; acc.T = r.w;
    int i = 0, j = a;  // heads of the kept and of the new run
    int hint = 0;       // TF table index, carried from segment to segment along the ray
    while (acc.T >= UG_T_MIN) {
        int from_new = i >= a || (j < n && zs_less(list[j], list[i]));
        if (from_new && j >= n) break;
        float4 g = from_new ? list[j] : list[i];
        if (!(g.x < Z)) break;
        if (from_new) j++; else i++;
        ug_segment_from(&acc, tf, ntf, g.z, g.w, (g.y - g.x) * dl, &hint);
    }
    int keep = 0;
    if (acc.T >= UG_T_MIN) {
        int na = a - i, nb = n - j;
        keep = na + nb;
        if (na == 0 || nb == 0 || !zs_less(list[j], list[a - 1])) {
            // already in order (the usual case: the new segments lie behind the kept ones)
            for (int c = 0; c < na; c++) list[c] = list[i + c];
            for (int c = 0; c < nb; c++) list[na + c] = list[j + c];
        } else if (nb <= K - n) {
            // the new remains to the free tail, the kept ones to the front, then merge backwards
            // into [0, keep): the write position never passes an unread kept segment
            for (int c = 0; c < nb; c++) list[K - nb + c] = list[j + c];
            for (int c = 0; c < na; c++) list[c] = list[i + c];
            int ia = na - 1, jb = K - 1, w = keep - 1;
            while (jb >= K - nb) {
                if (ia >= 0 && zs_less(list[jb], list[ia])) list[w--] = list[ia--];
                else list[w--] = list[jb--];
            }
        } else {
            for (int c = 0; c < na; c++) list[c] = list[i + c];
            for (int c = 0; c < nb; c++) list[na + c] = list[j + c];
            for (int c = na; c < keep; c++) {
                float4 x = list[c];
                int b = c - 1;
                while (b >= 0 && zs_less(x, list[b])) { list[b + 1] = list[b]; b--; }
                list[b + 1] = x;
            }
        }
    }
    count[px] = keep;
    if (keep > 0) atomic_max(&flags[3], keep);  // ... and the most kept pending
    ray[px] = (float4)(acc.rgb, acc.T);
    if (acc.T >= UG_T_MIN) atomic_inc(&flags[1]);
}

__kernel void zs_reset(__global float4 *ray, __global int *count, int npx) {
    int px = get_global_id(0);
    if (px >= npx) return;
    ray[px] = (float4)(0.0f, 0.0f, 0.0f, 1.0f);
    count[px] = 0;
}
