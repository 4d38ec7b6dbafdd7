// Scanline rasterization of a tetrahedron with exact per-pixel ray depths (the intersection
// part of kernels/zsweep.cl); raytet.h's per-pixel ray test is the fallback.
//
// Which pixels a cell covers is decided in 2D, from its projected vertices (continuous pixel
// coordinates, pixel i's centre at i + 0.5): row j (centre y = j + 0.5) is crossed by edge
// (a, b) iff (y_a <= y) != (y_b <= y), at x_c = x_a + (y - y_a) * (x_b - x_a) / (y_b - y_a),
// and a face's pixels on the row are those with x_lo <= X < x_hi between its two crossings.
// Every edge is taken from its lower to its higher global vertex id (the packed cells' vertex
// order), so every cell sharing an edge computes bitwise the same crossing and the same
// comparisons: a pixel centre on a shared edge or vertex belongs to exactly one side, with
// no crack and no double count, and no pixel outside the cell is ever tested.
//
// Per covered pixel the ray enters through the front face containing it and leaves through
// the back face containing it (front: the eye is outside the face's plane); the depth is one
// division per face, z = (P - Q X) / (A X + B), whose terms are exact negatives of the
// neighbour's for a shared face (ug_tet_setup's canonical planes), so the depth where a ray
// leaves a cell is bitwise the depth where it enters the next. A pixel whose faces do not
// come out as one front and one back (rounding within a few ulps of an edge, an edge-on face)
// or whose depths are out of order gets the 3D ray test instead.
#ifndef UGVIEW_RASTER_H
#define UGVIEW_RASTER_H

#include "raytet.h"

// the 6 edges (a < b): (0,1) (0,2) (0,3) (1,2) (1,3) (2,3)
#define UG_EA(e) ((e) < 3 ? 0 : ((e) < 5 ? 1 : 2))
#define UG_EB(e) ((e) < 3 ? (e) + 1 : ((e) < 5 ? (e) - 1 : 3))

// Per-face terms are float4 lanes (face f in lane f) and faces are picked by selects, never by
// a computed index: a computed index into a private array keeps the array in stack memory
// (PoCL: the row's terms stored and re-loaded per pixel, a store-forwarding stall per row).
typedef struct {
    float px[4], py[4];  // projected vertices
    float slope[6];      // dx / dy of each edge (0 for a horizontal one, never crossed)
    int4 isfront, isback;  // -1 in lane f: face f is a front face / a back face (neither: edge-on)
    float4 h, nx, ny, nz;  // the face planes (lane f: face f)
    float3 g;            // scalar s(p) = c - ug_dot(g, p) in eye space, clamped to [smin, smax]
    float c, smin, smax;
} ug_raster;

typedef struct {
    float4 lo, hi;       // span [lo, hi) of each face on the row (lo > hi: none)
    float4 P, Q, A, B;   // depth through face f: (P - Q X) / (A X + B), X the NDC x
    float GA, GB, GC, GD;  // ug_dot(g, p) = GA X + GB + z (GC X + GD)
    float xlo, xhi;      // union of the spans
} ug_row;

UG_INLINE void ug_raster_setup(const ug_tet *t, const float px[4], const float py[4], int parallel,
                            ug_raster *r) {
    for (int k = 0; k < 4; k++) { r->px[k] = px[k]; r->py[k] = py[k]; }
    for (int e = 0; e < 6; e++) {
        int a = UG_EA(e), b = UG_EB(e);
        float dy = py[b] - py[a];
        r->slope[e] = dy != 0.0f ? (px[b] - px[a]) / dy : 0.0f;
    }
    float3 g = (float3)(0.0f);
    float c = 0.0f;
    r->smin = INFINITY; r->smax = -INFINITY;
    float side[4];
    for (int f = 0; f < 4; f++) {
        side[f] = parallel ? t->n[f].z : t->h[f];
        float sw = t->s[f] * t->w[f];
        g += sw * t->n[f];
        c += sw * t->h[f];
        r->smin = ug_fmin(r->smin, t->s[f]);
        r->smax = ug_fmax(r->smax, t->s[f]);
    }
    float4 sd = (float4)(side[0], side[1], side[2], side[3]);
    r->isfront = sd < 0.0f;
    r->isback = sd > 0.0f;
    r->h = (float4)(t->h[0], t->h[1], t->h[2], t->h[3]);
    r->nx = (float4)(t->n[0].x, t->n[1].x, t->n[2].x, t->n[3].x);
    r->ny = (float4)(t->n[0].y, t->n[1].y, t->n[2].y, t->n[3].y);
    r->nz = (float4)(t->n[0].z, t->n[1].z, t->n[2].z, t->n[3].z);
    r->g = g;
    r->c = c;
}

// Crossing of edge e = (a, b) with the row centre y: its x, or +inf (lo) / -inf (hi) if none.
#define UG_CROSS(e, a, b) \
    int c##e = (r->py[a] <= y) != (r->py[b] <= y); \
    float x##e = r->px[a] + (y - r->py[a]) * r->slope[e]; \
    float l##e = c##e ? x##e : INFINITY, h##e = c##e ? x##e : -INFINITY;

// Row centre y (pixel coordinates) and Y (its NDC y, as zs_ray computes it).
UG_INLINE void ug_raster_row(const ug_raster *r, int parallel, float y, float Y, ug_row *w) {
    UG_CROSS(0, 0, 1) UG_CROSS(1, 0, 2) UG_CROSS(2, 0, 3) UG_CROSS(3, 1, 2) UG_CROSS(4, 1, 3) UG_CROSS(5, 2, 3)
    // face f is opposite vertex f: the edges not touching it
    w->lo = (float4)(ug_fmin(ug_fmin(l3, l4), l5), ug_fmin(ug_fmin(l1, l2), l5),
                     ug_fmin(ug_fmin(l0, l2), l4), ug_fmin(ug_fmin(l0, l1), l3));
    w->hi = (float4)(ug_fmax(ug_fmax(h3, h4), h5), ug_fmax(ug_fmax(h1, h2), h5),
                     ug_fmax(ug_fmax(h0, h2), h4), ug_fmax(ug_fmax(h0, h1), h3));
    w->xlo = ug_fmin(ug_fmin(l0, l1), ug_fmin(ug_fmin(l2, l3), ug_fmin(l4, l5)));
    w->xhi = ug_fmax(ug_fmax(h0, h1), ug_fmax(ug_fmax(h2, h3), ug_fmax(h4, h5)));
    if (parallel) { w->P = r->h - r->ny * Y; w->Q = r->nx; w->A = (float4)(0.0f); w->B = r->nz; }
    else { w->P = r->h; w->Q = (float4)(0.0f); w->A = r->nx; w->B = r->ny * Y + r->nz; }
    float3 g = r->g;
    if (parallel) { w->GA = g.x; w->GB = g.y * Y; w->GC = 0.0f; w->GD = g.z; }
    else { w->GA = 0.0f; w->GB = 0.0f; w->GC = g.x; w->GD = g.y * Y + g.z; }
}

// Pixel columns [i0, i1] of the row's spans (pixel centre X = i + 0.5 in [xlo, xhi)).
UG_INLINE int2 ug_raster_cols(const ug_row *w) {
    if (!(w->xlo < w->xhi)) return (int2)(1, 0);
    float a = ug_fmax(ug_ceil(w->xlo - 0.5f), -1.0f), b = ug_fmin(ug_ceil(w->xhi - 0.5f) - 1.0f, 1e9f);
    return (int2)((int)a, (int)b);
}

// Lane f of v where lane f of the mask m is set, for a mask with exactly one lane set (else lane 3).
UG_INLINE float ug_pick(int4 m, float4 v) { return m.x ? v.x : (m.y ? v.y : (m.z ? v.z : v.w)); }

// Pixel centre x (pixel coordinates) and X (NDC). Returns 1 with the segment, 0 for a miss,
// -1 when the caller must use the 3D ray test.
UG_INLINE int ug_raster_pixel(const ug_raster *r, const ug_row *w, float x, float X,
                           float *zf, float *zb, float *sf, float *sb) {
    int4 in = (w->lo <= x) & (x < w->hi);  // -1 in the lanes of the faces containing the pixel
    int4 fm = in & r->isfront, bm = in & r->isback;
    int nin = -(in.x + in.y + in.z + in.w);
    if (nin == 0) return 0;
    if (nin != 2 || fm.x + fm.y + fm.z + fm.w != -1 || bm.x + bm.y + bm.z + bm.w != -1) return -1;
    float4 z = (w->P - w->Q * X) / (w->A * X + w->B);
    float a = ug_pick(fm, z), b = ug_pick(bm, z);
    if (!(a >= 0.0f && a <= b && b < INFINITY)) return -1;
    float base = w->GA * X + w->GB, dz = w->GC * X + w->GD;
    *zf = a; *zb = b;
    *sf = ug_clamp(r->c - (base + a * dz), r->smin, r->smax);
    *sb = ug_clamp(r->c - (base + b * dz), r->smin, r->smax);
    return 1;
}

#endif
