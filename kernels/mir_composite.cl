// MIR step 3 (docs/design.md section 4): composite each pixel's sorted segments.
//
// One work item per pixel of a run of consecutive pixels [pix0, pix0 + npix).
// The records (sorted by pixel, then z_front) may be any contiguous piece of
// the sorted intersection file: the work item finds its pixel's first record
// by binary search and continues the ray state it is given (premultiplied rgb,
// transmittance T), so a pixel whose segments straddle two pieces is simply
// composited in two launches. Each segment is integrated exactly by
// mir_segment (ug_segment_from's split at every colour and opacity control
// point, with the ray's table interval kept from segment to segment); the gaps
// between segments (a non-convex mesh) contribute nothing; a ray stops once
// its opacity reaches UG_OPAQUE. Built with MIR_STREAMED_ONLY, the program holds only the kernels a
// view streamed from the file needs (mir_composite, mir_composite_piece): less to build at start-up.
#include "integrate.h"

typedef struct {
    uint zkey, pixel;
    float zb, sf, sb;
} mir_record;

UG_INLINE float mir_unsortable(uint k) {  // inverse of mir_sortable / sortable_f32
    return as_float((k >> 31) ? (k & 0x7fffffffu) : ~k);
}

// first index in [0, n) whose pixel is >= p
UG_INLINE ulong mir_lower_bound(__global const mir_record *rec, ulong n, uint p) {
    ulong lo = 0, hi = n;
    while (lo < hi) {
        ulong mid = (lo + hi) >> 1;
        if (rec[mid].pixel < p) lo = mid + 1; else hi = mid;
    }
    return lo;
}

// ---- the segment walk. ug_piece with its most common case (optical depth at most 0.01: the same
// second-order series) written in gf and gb directly; deeper pieces go to ug_piece itself.
UG_INLINE void mir_piece(ug_ray *ray, float4 cf, float4 cb, float len) {
    float gf = cf.w * len, gb = cb.w * len;
    if (!(gf <= 0.01f && gb <= 0.01f)) {
        ug_piece(ray, cf, cb, len);
        return;
    }
    // 1 - Psi = gf/3 + gb/6 - (gf^2/15 + 3 gf gb/40 + gb^2/40); 1 - zeta = x - x^2/2 + x^3/6, x = (gf + gb)/2
    float wf = gf * ((1.0f / 3.0f) - gf * (1.0f / 15.0f) - gb * (3.0f / 40.0f))
             + gb * ((1.0f / 6.0f) - gb * (1.0f / 40.0f));
    float x = 0.5f * (gf + gb);
    float omz = x * (1.0f - x * (0.5f - x * (1.0f / 6.0f)));
    ray->rgb += ray->T * (cf.xyz * wf + cb.xyz * (omz - wf));
    ray->T *= 1.0f - omz;
}

// The table interval a ray is in, kept from segment to segment: neighbouring segments of a ray
// share their scalar at the shared face and most lie between the same two table entries, so a
// segment whose both ends fall in the kept [lo, hi) takes its colours and extinctions from it
// (ug_mix's arithmetic: c0 + (c1 - c0) * (s - s0) * inv) without walking the table. Any other
// segment finds the interval of its front end; if it fits that one it is integrated the same way
// (so the result never depends on which interval was kept: a ray continued in another launch
// gives the same bits), else by ug_segment_from, and the interval of its back end is kept next.
// Below the first entry and above the last the transfer function is constant (d = 0), as
// ug_segment_from integrates it there (finite scalars only: infinities take ug_segment_from).
typedef struct {
    float lo, hi, s0, inv;
    float4 c0, d;
    int k;  // the table index of hi: ug_segment_from's hint
} mir_span;

UG_INLINE void mir_span_none(mir_span *sp) {
    sp->lo = INFINITY;  // no interval: the first segment walks the table
    sp->hi = -INFINITY;
    sp->s0 = sp->inv = 0.0f;
    sp->c0 = sp->d = (float4)(0.0f, 0.0f, 0.0f, 0.0f);
    sp->k = 0;
}

// the interval below table entry k (0 <= k <= n)
UG_INLINE void mir_span_at(mir_span *sp, __global const float8 *tf, int n, int k) {
    sp->k = k;
    if (k <= 0 || k >= n) {
        float8 t = tf[k <= 0 ? 0 : n - 1];
        sp->lo = k <= 0 ? -FLT_MAX : t.s0;
        sp->hi = k <= 0 ? t.s0 : FLT_MAX;
        sp->s0 = t.s0;
        sp->inv = 0.0f;
        sp->c0 = (float4)(t.s1, t.s2, t.s3, t.s4);
        sp->d = (float4)(0.0f, 0.0f, 0.0f, 0.0f);
        return;
    }
    float8 e0 = tf[k - 1], e1 = tf[k];
    sp->lo = sp->s0 = e0.s0;
    sp->hi = e1.s0;
    sp->inv = e1.s5;
    sp->c0 = (float4)(e0.s1, e0.s2, e0.s3, e0.s4);
    sp->d = (float4)(e1.s1, e1.s2, e1.s3, e1.s4) - sp->c0;
}

UG_INLINE int mir_span_holds(const mir_span *sp, float sf, float sb) {
    float smin = sf < sb ? sf : sb, smax = sf < sb ? sb : sf;
    return sp->lo <= smin && smax < sp->hi;
}

UG_INLINE void mir_span_piece(ug_ray *ray, const mir_span *sp, float sf, float sb, float len) {
    if (len > 0.0f)
        mir_piece(ray, sp->c0 + sp->d * ((sf - sp->s0) * sp->inv), sp->c0 + sp->d * ((sb - sp->s0) * sp->inv), len);
}

// ug_segment_from with the kept interval
UG_INLINE void mir_segment(ug_ray *ray, mir_span *sp, __global const float8 *tf, int n, float sf, float sb,
                           float len) {
    if (mir_span_holds(sp, sf, sb)) {
        mir_span_piece(ray, sp, sf, sb, len);
        return;
    }
    int k = ug_clamp(sp->k, 0, n);
    while (k < n && tf[k].s0 <= sf) k++;
    while (k > 0 && tf[k - 1].s0 > sf) k--;  // now tf[k-1].s <= sf < tf[k].s
    mir_span_at(sp, tf, n, k);
    if (mir_span_holds(sp, sf, sb)) {
        mir_span_piece(ray, sp, sf, sb, len);
        return;
    }
    ug_segment_from(ray, tf, n, sf, sb, len, &k);
    k = ug_clamp(k, 0, n);  // left near sb: now the entry just above it
    while (k < n && tf[k].s0 <= sb) k++;
    while (k > 0 && tf[k - 1].s0 > sb) k--;
    mir_span_at(sp, tf, n, k);
}

// |d| of pixel p's ray with d.z == 1 (the factor from a segment's z extent to its length).
// cam: s0 sx, s1 sy, s2 parallel (0/1)
UG_INLINE float mir_pixel_dl(uint p, int W, int H, float4 cam) {
    int i = (int)(p % (uint)W), j = (int)(p / (uint)W);
    float X = (2.0f * (i + 0.5f) / W - 1.0f) * cam.s0;
    float Y = (1.0f - 2.0f * (j + 0.5f) / H) * cam.s1;
    return cam.s2 != 0.0f ? 1.0f : sqrt(X * X + Y * Y + 1.0f);
}

// Composite pixel p's records [r, n) (stopping at the first record of another pixel, unless bounded:
// [r, n) are all p's) onto ray.
// cam: s0 sx, s1 sy, s2 parallel (0/1)
UG_INLINE ug_ray mir_ray_composite(__global const mir_record *rec, ulong r, ulong n, uint p, int W, int H,
                                   float4 cam, __global const float8 *tf, int ntf, ug_ray ray, int bounded) {
    if (ray.T < 1.0f - UG_OPAQUE || r >= n) return ray;  // (most pixels of a view have no segments)
    float dl = mir_pixel_dl(p, W, H, cam);
    mir_span sp;
    mir_span_none(&sp);
    for (; r < n && (bounded || rec[r].pixel == p); r++) {
        mir_record s = rec[r];
        mir_segment(&ray, &sp, tf, ntf, s.sf, s.sb, (s.zb - mir_unsortable(s.zkey)) * dl);
        if (ray.T < 1.0f - UG_OPAQUE) break;
    }
    return ray;
}

// cam: s0 sx, s1 sy, s2 parallel (0/1)
// state[sbase + k] is the ray state of pixel pix0 + k
__kernel void mir_composite(__global const mir_record *rec, ulong n, uint pix0, int npix, int W, int H,
                            float4 cam, __global const float8 *tf, int ntf, __global float4 *state,
                            int sbase) {
    int k = get_global_id(0);
    if (k >= npix) return;
    uint p = pix0 + (uint)k;
    ug_ray ray;
    float4 st = state[sbase + k];
    ray.rgb = st.xyz;
    ray.T = st.w;
    if (ray.T < 1.0f - UG_OPAQUE) return;
    ulong r = mir_lower_bound(rec, n, p);
    if (r >= n || rec[r].pixel != p) return;
    ray = mir_ray_composite(rec, r, n, p, W, H, cam, tf, ntf, ray, 0);
    state[sbase + k] = (float4)(ray.rgb, ray.T);
}

#ifndef MIR_STREAMED_ONLY  // MirView's streamed-only program (the composite command) leaves the rest out
// The records all resident, with first[p] the first record of pixel p (first[W * H] = n): pixel p
// composited from a clear ray, (rgb, 1 - T)
UG_INLINE float4 mir_clear_rgba(__global const mir_record *rec, __global const ulong *first, uint p, int W, int H,
                                float4 cam, __global const float8 *tf, int ntf) {
    ug_ray ray;
    ray.rgb = (float3)(0.0f, 0.0f, 0.0f);
    ray.T = 1.0f;
    ray = mir_ray_composite(rec, first[p], first[p + 1], p, W, H, cam, tf, ntf, ray, 1);
    return (float4)(ray.rgb, 1.0f - ray.T);
}

// A band of a composite from the resident records (MirView's resident path): every ray starts
// clear and rgba[k] = (rgb, 1 - T) of pixel pix0 + k, as the host turns the state into the image, so
// no state goes to the device and no pass over it follows on the host.
__kernel void mir_composite_resident_rgba(__global const mir_record *rec, __global const ulong *first, uint pix0,
                                          int npix, int W, int H, float4 cam, __global const float8 *tf, int ntf,
                                          __global float4 *rgba) {
    int k = get_global_id(0);
    if (k >= npix) return;
    rgba[k] = mir_clear_rgba(rec, first, pix0 + (uint)k, W, H, cam, tf, ntf);
}

// An edit's pixels (MirView's shortcut): pixel pix0 + list[k] composited from a clear ray into rgba[k]
__kernel void mir_composite_list(__global const mir_record *rec, __global const ulong *first, uint pix0,
                                 __global const uint *list, int nlist, int W, int H, float4 cam,
                                 __global const float8 *tf, int ntf, __global float4 *rgba) {
    int k = get_global_id(0);
    if (k >= nlist) return;
    rgba[k] = mir_clear_rgba(rec, first, pix0 + list[k], W, H, cam, tf, ntf);
}

// ---- another field or step (viewer/render/mir_fields.py): each segment's scalars are
// re-interpolated from vals (the vertex values of that field and step) with the entry's
// interp row of it: the cell's 4 vertex ids and the front and back weights, 3 each in u16
// fixed point (the 4th is 65535 minus the others).
typedef struct {
    uint v[4];
    ushort w[6];
} mir_interp;

UG_INLINE float mir_value_at(__global const float *vals, const mir_interp *a, int o) {
    uint q0 = a->w[o], q1 = a->w[o + 1], q2 = a->w[o + 2];
    uint q3 = 65535u - q0 - q1 - q2;
    const float u = 1.0f / 65535.0f;
    return ((float)q0 * u) * vals[a->v[0]] + ((float)q1 * u) * vals[a->v[1]] +
           ((float)q2 * u) * vals[a->v[2]] + ((float)q3 * u) * vals[a->v[3]];
}

UG_INLINE ug_ray mir_ray_composite_fields(__global const mir_record *rec, __global const mir_interp *aux,
                                          __global const float *vals, ulong r, ulong n, uint p, int W, int H,
                                          float4 cam, __global const float8 *tf, int ntf, ug_ray ray) {
    if (ray.T < 1.0f - UG_OPAQUE) return ray;
    int i = (int)(p % (uint)W), j = (int)(p / (uint)W);
    float X = (2.0f * (i + 0.5f) / W - 1.0f) * cam.s0;
    float Y = (1.0f - 2.0f * (j + 0.5f) / H) * cam.s1;
    float dl = cam.s2 != 0.0f ? 1.0f : sqrt(X * X + Y * Y + 1.0f);
    mir_span sp;
    mir_span_none(&sp);
    for (; r < n && rec[r].pixel == p; r++) {
        mir_record s = rec[r];
        mir_interp a = aux[r];
        mir_segment(&ray, &sp, tf, ntf, mir_value_at(vals, &a, 0), mir_value_at(vals, &a, 3),
                    (s.zb - mir_unsortable(s.zkey)) * dl);
        if (ray.T < 1.0f - UG_OPAQUE) break;
    }
    return ray;
}

// mir_composite with re-interpolated scalars; aux[k] belongs to rec[k]. The records and interp
// rows start rec_off and aux_off bytes into their buffers (whole file blocks read as they are)
__kernel void mir_composite_fields(__global const uchar *rec_raw, __global const uchar *aux_raw, ulong n,
                                   uint pix0, int npix, int W, int H, float4 cam, __global const float8 *tf,
                                   int ntf, __global float4 *state, int sbase, __global const float *vals,
                                   uint rec_off, uint aux_off) {
    int k = get_global_id(0);
    if (k >= npix) return;
    __global const mir_record *rec = (__global const mir_record *)(rec_raw + rec_off);
    __global const mir_interp *aux = (__global const mir_interp *)(aux_raw + aux_off);
    uint p = pix0 + (uint)k;
    ug_ray ray;
    float4 st = state[sbase + k];
    ray.rgb = st.xyz;
    ray.T = st.w;
    if (ray.T < 1.0f - UG_OPAQUE) return;
    ulong r = mir_lower_bound(rec, n, p);
    if (r >= n || rec[r].pixel != p) return;
    ray = mir_ray_composite_fields(rec, aux, vals, r, n, p, W, H, cam, tf, ntf, ray);
    state[sbase + k] = (float4)(ray.rgb, ray.T);
}

// mir_composite_resident_rgba's records with re-interpolated scalars, continuing a ray state
__kernel void mir_composite_fields_resident(__global const mir_record *rec, __global const mir_interp *aux,
                                            __global const ulong *first, uint pix0, int npix, int W, int H,
                                            float4 cam, __global const float8 *tf, int ntf,
                                            __global float4 *state, __global const float *vals) {
    int k = get_global_id(0);
    if (k >= npix) return;
    uint p = pix0 + (uint)k;
    ug_ray ray;
    float4 st = state[k];
    ray.rgb = st.xyz;
    ray.T = st.w;
    ray = mir_ray_composite_fields(rec, aux, vals, first[p], first[p + 1], p, W, H, cam, tf, ntf, ray);
    state[k] = (float4)(ray.rgb, ray.T);
}

// One band of the banded build (viewer/render/mir_band.py): the band's records sorted, first[k]
// the first record of pixel pix0 + k (first[npix]: their count); rgba[k] = (rgb, 1 - T) of a ray
// starting clear, as the host turns the state of mir_composite into the image.
__kernel void mir_composite_band(__global const mir_record *rec, __global const uint *first, uint pix0, int npix,
                                 int W, int H, float4 cam, __global const float8 *tf, int ntf,
                                 __global float4 *rgba) {
    int k = get_global_id(0);
    if (k >= npix) return;
    ug_ray ray;
    ray.rgb = (float3)(0.0f, 0.0f, 0.0f);
    ray.T = 1.0f;
    ray = mir_ray_composite(rec, first[k], first[k + 1], pix0 + (uint)k, W, H, cam, tf, ntf, ray, 1);
    rgba[k] = (float4)(ray.rgb, 1.0f - ray.T);
}

#endif  // MIR_STREAMED_ONLY

// A piece of whole rows streamed from the cache file (MirView's streamed composite): the records
// of pixels pix0 .. pix0 + npix, no pixel's segments in another piece, starting rec_off bytes into
// rec_raw (a window of the file mapped as it is: rec_off is the records' place in its first page);
// rgba[obase + k] = (rgb, 1 - T) of pixel pix0 + k's ray, starting clear. A work item composites
// `run` consecutive pixels: one binary search for the first one's records, the others' follow.
__kernel void mir_composite_piece(__global const uchar *rec_raw, uint rec_off, ulong n, uint pix0, int npix, int W,
                                  int H, float4 cam, __global const float8 *tf, int ntf, __global float4 *rgba,
                                  int obase, int run) {
    int k = get_global_id(0) * run;
    if (k >= npix) return;
    int k1 = npix - k < run ? npix : k + run;
    __global const mir_record *rec = (__global const mir_record *)(rec_raw + rec_off);
    uint p = pix0 + (uint)k;
    ulong r = mir_lower_bound(rec, n, p);  // from here on: the first record of a pixel >= p
    for (; k < k1; k++, p++) {
        ug_ray ray;
        ray.rgb = (float3)(0.0f, 0.0f, 0.0f);
        ray.T = 1.0f;
        if (r < n && rec[r].pixel == p) {  // mir_ray_composite's loop, keeping where it stopped
            float dl = mir_pixel_dl(p, W, H, cam);
            mir_span sp;
            mir_span_none(&sp);
            for (; r < n && rec[r].pixel == p; r++) {
                mir_record s = rec[r];
                mir_segment(&ray, &sp, tf, ntf, s.sf, s.sb, (s.zb - mir_unsortable(s.zkey)) * dl);
                if (ray.T < 1.0f - UG_OPAQUE) break;
            }
            while (r < n && rec[r].pixel == p) r++;  // what an opaque ray left
        }
        rgba[obase + k] = (float4)(ray.rgb, 1.0f - ray.T);
    }
}
