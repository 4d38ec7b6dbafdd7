// MIR step 1 (docs/design.md section 4): project cells of the normalized file to pixel segments.
//
// One work item per cell. The cell's 4 vertices (x, y, z, s) go to eye space
// with the camera basis passed as floats, by the same instruction sequence for
// every vertex (FP_CONTRACT OFF: no fused multiply-add that could differ between
// code paths), so a vertex shared by several cells gets bitwise the same eye
// coordinates everywhere and ug_tet_setup's canonical face planes agree. Each
// pixel of the cell's screen bounding box whose ray hits the cell gives one
// record (pixel, z_front, z_back, s_front, s_back).
//
// Output counts are unknown up front. The ray tests run once per cell:
//   mir_area   -> area[c] = projected hull area of cell c (expected records, no ray test);
//                 the host packs consecutive cells into batches expected to fill most of `out`
//   mir_append -> every record of the batch takes a slot of `out` from an atomic counter;
//                 on overflow the host re-runs the batch in smaller pieces (nothing is dropped)
//   mir_count  -> counts[c] = records of cell c (only to sample the total for the disk check)
// The order of records within a batch is not deterministic; the host sorts them by their
// key and puts records of equal key in a fixed order, so the cache entry is.
#pragma OPENCL FP_CONTRACT OFF
#include "raytet.h"

// 20 bytes, the cache file's record: a little-endian u64 sort key (pixel << 32 |
// order-preserving bits of z_front) followed by z_back, s_front, s_back.
typedef struct {
    uint zkey, pixel;
    float zb, sf, sb;
} mir_record;

UG_INLINE uint mir_sortable(float z) {  // as viewer.preprocess.extsort.sortable_f32
    uint u = as_uint(z);
    return (u >> 31) ? ~u : (u | 0x80000000u);
}

// cam (the kernel's `camera` buffer, copied to a private array):
// 0-2 eye position, 3-5 right, 6-8 up, 9-11 forward, 12 sx, 13 sy, 14 parallel (0/1)
UG_INLINE float3 mir_to_eye(const float *cam, float4 p) {
    float dx = p.x - cam[0], dy = p.y - cam[1], dz = p.z - cam[2];
    return (float3)(dx * cam[3] + dy * cam[4] + dz * cam[5],
                    dx * cam[6] + dy * cam[7] + dz * cam[8],
                    dx * cam[9] + dy * cam[10] + dz * cam[11]);
}

// The cell's screen footprint: its vertices in continuous pixel coordinates (pixel i's
// centre at i + 0.5, rows downwards) and its pixel box [i0, i1] x [j0, j1], conservative by
// one pixel (empty when i0 > i1). A cell reaching to or behind the eye plane (perspective)
// gets the whole screen ("full"): the per-pixel ray test, clipped at depth 0, decides.
typedef struct {
    float2 p[4];
    int4 box;
    int full, wide;  // wide: a vertex far off screen, its coordinates too large to prune by row
} mir_footprint;

UG_INLINE void mir_footprint_of(const float3 v[4], const float *cam, int W, int H, mir_footprint *f) {
    f->full = 0;
    f->wide = 0;
    f->box = (int4)(1, 0, 1, 0);
    float big = 4.0f * (float)ug_max(W, H);
    float zmax = ug_fmax(ug_fmax(v[0].z, v[1].z), ug_fmax(v[2].z, v[3].z));
    if (zmax <= 0.0f) return;
    float lx = INFINITY, hx = -INFINITY, ly = INFINITY, hy = -INFINITY;
    int par = cam[14] != 0.0f;
    for (int k = 0; k < 4; k++) {
        float X = v[k].x, Y = v[k].y;
        if (!par) {
            if (!(v[k].z > 1e-6f * ug_fabs(X) + 1e-6f * ug_fabs(Y) + 1e-30f)) {
                f->full = 1;
                f->box = (int4)(0, W - 1, 0, H - 1);
                return;
            }
            X /= v[k].z;
            Y /= v[k].z;
        }
        float px = (X / cam[12] + 1.0f) * 0.5f * W, py = (1.0f - Y / cam[13]) * 0.5f * H;
        f->p[k] = (float2)(px, py);
        f->wide |= !(ug_fabs(px) <= big && ug_fabs(py) <= big);
        lx = ug_fmin(lx, px); hx = ug_fmax(hx, px); ly = ug_fmin(ly, py); hy = ug_fmax(hy, py);
    }
    lx = ug_clamp(ug_floor(lx - 0.5f) - 1.0f, 0.0f, (float)W);
    hx = ug_clamp(ug_ceil(hx - 0.5f) + 1.0f, -1.0f, (float)(W - 1));
    ly = ug_clamp(ug_floor(ly - 0.5f) - 1.0f, 0.0f, (float)H);
    hy = ug_clamp(ug_ceil(hy - 0.5f) + 1.0f, -1.0f, (float)(H - 1));
    f->box = (int4)((int)lx, (int)hx, (int)ly, (int)hy);
}

// Pixels of row j worth a ray test: the x extent of the projected cell (the hull of its
// 4 projected vertices) within the slab of rows [j - 0.5, j + 1.5], widened by one pixel.
// Only a speed-up: it skips pixels whose rays surely miss; the exact test decides the rest,
// and mir_count and mir_append compute the same spans.
UG_INLINE int2 mir_row_span(const mir_footprint *f, int j) {
    // far vertices: edge intersections lose their precision to cancellation; test the box row
    if (f->full || f->wide) return (int2)(f->box.x, f->box.y);
    float yc = j + 0.5f, lo = INFINITY, hi = -INFINITY;
    for (int k = 0; k < 4; k++)
        if (ug_fabs(f->p[k].y - yc) <= 1.0f) { lo = ug_fmin(lo, f->p[k].x); hi = ug_fmax(hi, f->p[k].x); }
    for (int e = 0; e < 6; e++) {
        int a = e < 3 ? 0 : (e < 5 ? 1 : 2);
        int b = e < 3 ? e + 1 : (e < 5 ? e - 1 : 3);
        float2 pa = f->p[a], pb = f->p[b];
        for (int side = -1; side <= 1; side += 2) {
            float y = yc + side;
            if ((pa.y - y) * (pb.y - y) < 0.0f) {
                float x = pa.x + (y - pa.y) * (pb.x - pa.x) / (pb.y - pa.y);
                lo = ug_fmin(lo, x); hi = ug_fmax(hi, x);
            }
        }
    }
    if (!(lo <= hi)) return (int2)(1, 0);
    int i0 = (int)ug_clamp(ug_floor(lo - 0.5f) - 1.0f, (float)f->box.x, (float)f->box.y + 1.0f);
    int i1 = (int)ug_clamp(ug_ceil(hi - 0.5f) + 1.0f, (float)f->box.x - 1.0f, (float)f->box.y);
    return (int2)(i0, i1);
}

UG_INLINE int mir_setup(__global const float4 *cells, int c, const float *cam, int W, int H, ug_tet *t,
                     mir_footprint *f) {
    float3 v[4], key[4];
    float s[4];
    for (int k = 0; k < 4; k++) {
        float4 p = cells[4 * c + k];
        key[k] = p.xyz;
        v[k] = mir_to_eye(cam, p);
        s[k] = p.w;
    }
    mir_footprint_of(v, cam, W, H, f);
    if (f->box.x > f->box.y || f->box.z > f->box.w) return 0;
    return ug_tet_setup(v, key, s, t);
}

// The ray through the centre of pixel (i, j), as in Camera.rays.
UG_INLINE void mir_ray(const float *cam, int i, int j, int W, int H, float3 *o, float3 *d) {
    float X = (2.0f * (i + 0.5f) / W - 1.0f) * cam[12];
    float Y = (1.0f - 2.0f * (j + 0.5f) / H) * cam[13];
    if (cam[14] != 0.0f) { *o = (float3)(X, Y, 0.0f); *d = (float3)(0.0f, 0.0f, 1.0f); }
    else { *o = (float3)(0.0f); *d = (float3)(X, Y, 1.0f); }
}

// The expected record count of each cell, without a ray test: the area in pixels of its
// projected hull (half the summed areas of the 4 triangles of its projected vertices),
// times the on-screen fraction of its pixel box. The host packs batches by it; a batch
// that still overflows is re-run in pieces, so it only has to be close on average over a
// batch. Cells reaching behind the eye or far off screen get their (clamped) pixel box,
// negated: the host packs by the magnitude but leaves them out of its records-per-area
// correction, which such loose upper bounds would skew.
UG_INLINE float mir_area_of(const mir_footprint *f) {
    float box = (float)ug_max(0, f->box.y - f->box.x + 1) * (float)ug_max(0, f->box.w - f->box.z + 1);
    float a = -box;
    if (!f->full && !f->wide && box > 0.0f) {
        float2 p0 = f->p[0], p1 = f->p[1], p2 = f->p[2], p3 = f->p[3];
        float2 a1 = p1 - p0, a2 = p2 - p0, a3 = p3 - p0, b2 = p2 - p1, b3 = p3 - p1;
        float hull = 0.25f * (ug_fabs(a1.x * a2.y - a1.y * a2.x) + ug_fabs(a1.x * a3.y - a1.y * a3.x) +
                              ug_fabs(a2.x * a3.y - a2.y * a3.x) + ug_fabs(b2.x * b3.y - b2.y * b3.x));
        float lx = ug_fmin(ug_fmin(p0.x, p1.x), ug_fmin(p2.x, p3.x)), hx = ug_fmax(ug_fmax(p0.x, p1.x), ug_fmax(p2.x, p3.x));
        float ly = ug_fmin(ug_fmin(p0.y, p1.y), ug_fmin(p2.y, p3.y)), hy = ug_fmax(ug_fmax(p0.y, p1.y), ug_fmax(p2.y, p3.y));
        float whole = (ug_ceil(hx - 0.5f) - ug_floor(lx - 0.5f) + 3.0f) * (ug_ceil(hy - 0.5f) - ug_floor(ly - 0.5f) + 3.0f);
        a = ug_fmin(hull * ug_fmin(1.0f, box / whole), box);
    }
    return a;
}

__kernel void mir_area(__global const float4 *cells, int first, int n, __constant float *camera, int W, int H,
                       __global float *area) {
    int c = first + get_global_id(0);
    if (c >= first + n) return;
    float cam[16];
    for (int k = 0; k < 16; k++) cam[k] = camera[k];
    float3 v[4];
    for (int k = 0; k < 4; k++) v[k] = mir_to_eye(cam, cells[4 * c + k]);
    mir_footprint f;
    mir_footprint_of(v, cam, W, H, &f);
    area[c - first] = mir_area_of(&f);
}

// mir_area and each cell's rows: rows[c] = (first row, last row) of its pixel box (empty: first > last),
// and depth[c] its nearest vertex's eye depth. The banded build (viewer/render/mir_band.py) lists the
// cells of a band of rows by their rows, nearest first: a pixel's records then come roughly front to
// back, which its insertion sort (px_order) finishes cheaply.
__kernel void mir_footprints(__global const float4 *cells, int n, __constant float *camera, int W, int H,
                             __global float *area, __global int2 *rows, __global float *depth) {
    int c = get_global_id(0);
    if (c >= n) return;
    float cam[16];
    for (int k = 0; k < 16; k++) cam[k] = camera[k];
    float3 v[4];
    for (int k = 0; k < 4; k++) v[k] = mir_to_eye(cam, cells[4 * c + k]);
    mir_footprint f;
    mir_footprint_of(v, cam, W, H, &f);
    area[c] = mir_area_of(&f);
    rows[c] = f.box.x > f.box.y ? (int2)(1, 0) : (int2)(f.box.z, f.box.w);
    depth[c] = ug_fmin(ug_fmin(v[0].z, v[1].z), ug_fmin(v[2].z, v[3].z));
}

__kernel void mir_count(__global const float4 *cells, int first, int n, __constant float *camera, int W, int H,
                        int row_lo, int row_hi, __global uint *counts) {
    int c = first + get_global_id(0);
    if (c >= first + n) return;
    float cam[16];
    for (int k = 0; k < 16; k++) cam[k] = camera[k];
    ug_tet t;
    mir_footprint f;
    uint m = 0;
    if (mir_setup(cells, c, cam, W, H, &t, &f)) {
        int j0 = ug_max(f.box.z, row_lo), j1 = ug_min(f.box.w, row_hi - 1);
        for (int j = j0; j <= j1; j++) {
            int2 span = mir_row_span(&f, j);
            for (int i = span.x; i <= span.y; i++) {
                float3 o, d;
                float zf, zb, sf, sb;
                mir_ray(cam, i, j, W, H, &o, &d);
                m += ug_tet_ray(&t, o, d, 0.0f, &zf, &zb, &sf, &sb);
            }
        }
    }
    counts[c] = m;
}

// Append cell c's records within rows [row_lo, row_hi); with `counting`, counts gets one more for
// each record's pixel - p0 (the banded build's per-pixel histogram) and ranks[slot] the record's
// place among its pixel's (the count before it); otherwise neither is touched.
// Returns 0 once the batch overflowed.
UG_INLINE int mir_append_cell(__global const float4 *cells, int c, const float *cam, int W, int H, int row_lo,
                              int row_hi, __global mir_record *out, uint cap, volatile __global uint *counter,
                              volatile __global uint *counts, __global uint *ranks, uint p0,
                              int counting) {
    ug_tet t;
    mir_footprint f;
    if (!mir_setup(cells, c, cam, W, H, &t, &f)) return 1;
    int j0 = ug_max(f.box.z, row_lo), j1 = ug_min(f.box.w, row_hi - 1);
    for (int j = j0; j <= j1; j++) {
        int2 span = mir_row_span(&f, j);
        for (int i = span.x; i <= span.y; i++) {
            float3 o, d;
            mir_record r;
            float zf;
            mir_ray(cam, i, j, W, H, &o, &d);
            if (ug_tet_ray(&t, o, d, 0.0f, &zf, &r.zb, &r.sf, &r.sb)) {
                r.zkey = mir_sortable(zf);
                r.pixel = (uint)j * (uint)W + (uint)i;  // up to 2^32 - 1 pixels
                uint at = atomic_inc(counter);
                if (at >= cap) return 0;
                out[at] = r;
                if (counting) ranks[at] = atomic_inc(&counts[r.pixel - p0]);
            }
        }
    }
    return 1;
}

// One pass: every hit takes the next slot of `out` from the batch's atomic counter. Once a
// work item draws a slot past `cap` the batch has overflowed (the host re-runs it in pieces
// and keeps nothing of it): it stops, so the wasted pass is short and the counter, raised at
// most once more per work item, cannot wrap.
__kernel void mir_append(__global const float4 *cells, int first, int n, __constant float *camera, int W,
                         int H, int row_lo, int row_hi, __global mir_record *out, uint cap,
                         volatile __global uint *counter) {
    int c = first + get_global_id(0);
    if (c >= first + n) return;
    float cam[16];
    for (int k = 0; k < 16; k++) cam[k] = camera[k];
    mir_append_cell(cells, c, cam, W, H, row_lo, row_hi, out, cap, counter, counter, (__global uint *)counter, 0u,
                    0);  // not counting: counts and ranks are not touched
}

// mir_append of the cells list[0 .. n) within rows [row_lo, row_hi) (a band of the banded build),
// counting every record's pixel (counts[pixel - row_lo * W]) and its place among them (ranks[slot])
// as it goes
__kernel void mir_append_list(__global const float4 *cells, __global const uint *list, int n,
                              __constant float *camera, int W, int H, int row_lo, int row_hi,
                              __global mir_record *out, uint cap, volatile __global uint *counter,
                              volatile __global uint *counts, __global uint *ranks) {
    int k = get_global_id(0);
    if (k >= n) return;
    float cam[16];
    for (int q = 0; q < 16; q++) cam[q] = camera[q];
    mir_append_cell(cells, (int)list[k], cam, W, H, row_lo, row_hi, out, cap, counter, counts, ranks,
                    (uint)row_lo * (uint)W, 1);
}

// ---- re-interpolation data (viewer/render/mir_fields.py): a mesh of several fields or steps.
// The record followed by the cell's 4 vertex ids and the normalized barycentric weights of the
// segment's front and back points, 3 each in u16 fixed point (the 4th is 65535 minus the others):
// 48 bytes, the host splits it into the entry's `records` and `interp` arrays.
typedef struct {
    uint zkey, pixel;
    float zb, sf, sb;
    uint v[4];
    ushort w[6];
} mir_wide_record;

// lambda_i at depth z as ug_scalar_on_ray computes them (same expressions: bitwise the same
// weights the record's sf and sb were made of), normalized and quantized
UG_INLINE void mir_weights(const ug_tet *t, float3 o, float3 d, float z, ushort *q) {
    float l[4], wsum = 0.0f;
    for (int i = 0; i < 4; i++) {
        float den = ug_dot(t->n[i], d), num = t->h[i] - ug_dot(t->n[i], o);
        l[i] = ug_clamp((num - z * den) * t->w[i], 0.0f, 1.0f);
        wsum += l[i];
    }
    if (!(wsum > 0.0f)) { l[0] = 1.0f; l[1] = l[2] = l[3] = 0.0f; wsum = 1.0f; }
    uint left = 65535u;
    for (int i = 0; i < 3; i++) {
        uint a = (uint)(l[i] / wsum * 65535.0f + 0.5f);
        if (a > left) a = left;
        q[i] = (ushort)a;
        left -= a;
    }
}

// mir_append, writing the wide record; ids[c]: the vertex ids of cell c (its corners in order)
__kernel void mir_append_interp(__global const float4 *cells, int first, int n, __constant float *camera,
                                int W, int H, int row_lo, int row_hi, __global mir_wide_record *out, uint cap,
                                volatile __global uint *counter, __global const uint4 *ids) {
    int c = first + get_global_id(0);
    if (c >= first + n) return;
    float cam[16];
    for (int k = 0; k < 16; k++) cam[k] = camera[k];
    ug_tet t;
    mir_footprint f;
    if (!mir_setup(cells, c, cam, W, H, &t, &f)) return;
    uint4 v = ids[c];
    int j0 = ug_max(f.box.z, row_lo), j1 = ug_min(f.box.w, row_hi - 1);
    for (int j = j0; j <= j1; j++) {
        int2 span = mir_row_span(&f, j);
        for (int i = span.x; i <= span.y; i++) {
            float3 o, d;
            mir_wide_record r;
            float zf;
            mir_ray(cam, i, j, W, H, &o, &d);
            if (ug_tet_ray(&t, o, d, 0.0f, &zf, &r.zb, &r.sf, &r.sb)) {
                r.zkey = mir_sortable(zf);
                r.pixel = (uint)j * (uint)W + (uint)i;
                r.v[0] = v.x; r.v[1] = v.y; r.v[2] = v.z; r.v[3] = v.w;
                mir_weights(&t, o, d, zf, r.w);
                mir_weights(&t, o, d, r.zb, r.w + 3);
                uint at = atomic_inc(counter);
                if (at >= cap) return;
                out[at] = r;
            }
        }
    }
}
