// ZSweep batched for data-parallel kernels (docs/design.md section 4), one work-group per screen tile.
//
// Cells come packed: float16 = 4 vertices x (x_eye, y_eye, z_eye, s), the 4 vertices in
// increasing global vertex id. The canonical face order of ug_tet_setup then only needs the
// local index as key: every cell sharing a face orders its vertices alike, so shared faces
// give bitwise the same plane (watertight), whichever batch, tile or metacell a cell came from.
//
// A job is a pixel rectangle (a tile, or a strip of one) and a range of packed cells sorted by
// front-most vertex depth. Per pixel its state slot holds a pending list of at most K segments
// (z_front, z_back, s_front, s_back; stored as zs_seg) and the accumulated ray (premultiplied rgb, T). One
// work-group sweeps a job's cells front to back in batches, without the host:
//   intersect: a work item per batch cell rasterizes it (raster.h) and appends a segment to
//              every pixel it covers; a full list sets the overflow flag, the counts are
//              restored from the copy taken before the batch and the batch is retried at half
//              the size, so no segment is ever dropped (one cell that overflows: the job
//              stops with status ZS_GROW and the host doubles K);
//   composite: a work item per pixel sorts its list by z_front and composites the segments
//              that start before the sweep depth Z (the front of the next cell, or the job's
//              limit after its last one: every cell not yet intersected has its front-most
//              vertex at depth >= Z), keeping the rest;
// and sizes the next batch from the most segments one pixel got and the most it keeps pending.
// A job whose pixels are all opaque stops early. Work-groups take jobs from a counter, so the
// cores stay busy and no two cores ever write the same pixel.
#include "raytet.h"
#include "raster.h"
#include "integrate.h"

// ZS_SERIAL (CPU drivers): the host launches work-groups of one work item, so a core sweeps its
// tile as a plain sequential loop: no atomics (a locked add per segment was 15 % of the kernel).
//
// What a work-group shares (the gpu variant: L = 64 work items), and what orders it. Every access
// to shared memory below is one of these; there is no "benign" race.
//   l_job     written by item 0 between two barriers, read by all after the second;
//   flags[4]  zeroed by items 0-3 after a barrier, then during a phase only changed by atomics
//             (ZS_SET, ZS_MAX: atomic_or / atomic_max, never a plain read or write), and read by
//             all only after the barrier that ends the phase; the next zeroing waits for a barrier
//             after that read;
//   count[px] (global, the job's slot) in the intersect phase taken by atomic_inc (ZS_INC: several
//             items append to one pixel), in the composite phase read and written by the one item
//             that owns px (px = lid + k L); the phases are separated by barriers;
//   seg       a pixel's list slot s is written by the item that took s from count[px] alone;
//             the composite phase touches only the lists of the item's own pixels;
//   ray, save per pixel, written by the item that owns px in the reset, save and composite loops,
//             read by every item in the intersect phase (ray[px].w) only after a barrier;
//   slots[s]  written by item 0 at reset (then a barrier) and at the job's end (after the last
//             barrier of the job; the next job's first barrier orders it before any read);
//   ctrl      the job counter by atomic_inc; a job's status words by item 0 alone.
// Barriers are reached by every item of the group: loop conditions depend only on values every
// item read after the same barrier (jb, st, flags, batch).
#ifdef ZS_SERIAL
#define ZS_INC(x) ((x)++)
#define ZS_MAX(x, v) ((x) = ug_max((x), (v)))
#define ZS_SET(x) ((x) = 1)
#else
#define ZS_INC(x) atomic_inc(&(x))
#define ZS_MAX(x, v) atomic_max(&(x), (v))
#define ZS_SET(x) atomic_or(&(x), 1)
#endif

#define UG_T_MIN (1.0f - UG_OPAQUE)

// Pending-list layout. Fixed (default): pixel px owns segments [px K, px K + K) of its slot.
// ZS_POOLED (CPU drivers out of core, where device memory is process memory): the slot's
// NPX x K segments are one pool; pixel px owns [base[px], base[px + 1]), laid out in pixel order,
// each region its pending segments plus the same headroom H. After a batch, when some region has
// run short, the regions are re-laid for what each pixel keeps (zs_relayout), so the pool follows
// the mean depth of the pending lists, not the deepest pixel's (Blunt Fin x64: mean 83, deepest 512).
#ifdef ZS_POOLED
#ifndef ZS_SERIAL
#error "ZS_POOLED re-lays the pool serially: it needs ZS_SERIAL"
#endif
#define ZS_LBASE(px) base[px]
#define ZS_LCAP(px) (base[(px) + 1] - base[px])
#else
#define ZS_LBASE(px) ((px) * K)
#define ZS_LCAP(px) K
#endif

typedef struct {
    int x0, y0, tw, th;   // tile origin and size in image pixels (th: the job's rows, see group)
    int W, H;             // image size
    float sx, sy;         // Camera.screen_scale
    int parallel;
    int group, gstride;   // 0: the rows y0 .. y0 + th - 1; else the job's rows come in groups of `group`
                          // rows, one group every `gstride` rows from y0 (the strips of a tile interleaved)
} zs_view;

// Image row of the job's row r (its pixels are stored row after row, r = px / tw).
UG_INLINE int zs_row(const zs_view *v, int r) {
    return v->y0 + (v->group ? (r / v->group) * v->gstride + r % v->group : r);
}
// The job's row of image row j >= y0, or -1 where j is another job's.
UG_INLINE int zs_rel(const zs_view *v, int j) {
    int d = j - v->y0;
    if (!v->group) return d;
    int q = d / v->gstride, m = d - q * v->gstride;
    return m < v->group ? q * v->group + m : -1;
}

UG_INLINE void zs_ray(const zs_view *v, int i, int j, float3 *o, float3 *d) {
    // exactly as tests/render/test_raytet.py and every other renderer: pixel centres in float32
    float X = (2.0f * ((float)i + 0.5f) / (float)v->W - 1.0f) * v->sx;
    float Y = (1.0f - 2.0f * ((float)j + 0.5f) / (float)v->H) * v->sy;
    *o = v->parallel ? (float3)(X, Y, 0.0f) : (float3)(0.0f);
    *d = v->parallel ? (float3)(0.0f, 0.0f, 1.0f) : (float3)(X, Y, 1.0f);
}

// A pending segment is float4 (z_back, z_front, s_front, s_back), both depths >= +0.0 (never -0.0:
// zs_seg adds +0.0), so the 64 bits of .xy as an unsigned integer order segments by z_front, then
// z_back, exactly as the float comparisons would: one integer comparison per step of the sort.
UG_INLINE float4 zs_seg(float zf, float zb, float sf, float sb) {
    return (float4)(zb + 0.0f, zf + 0.0f, sf, sb);
}
UG_INLINE ulong zs_key(float4 a) { return as_ulong(a.xy); }
UG_INLINE int zs_less(float4 a, float4 b) { return zs_key(a) < zs_key(b); }  // by z_front, then z_back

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
    float ty0 = (float)v->y0, ty1 = (float)zs_row(v, v->th - 1);
    if (behind) { xlo = tx0; xhi = tx1; ylo = ty0; yhi = ty1; }
    else {  // pixel i's centre i + 0.5 inside [lo, hi], widened by a pixel against rounding
        xlo = ug_fmax(ug_ceil(xlo - 0.5f) - 1.0f, tx0); xhi = ug_fmin(ug_floor(xhi - 0.5f) + 1.0f, tx1);
        ylo = ug_fmax(ug_ceil(ylo - 0.5f) - 1.0f, ty0); yhi = ug_fmin(ug_floor(yhi - 0.5f) + 1.0f, ty1);
    }
    if (!(xlo <= xhi && ylo <= yhi)) return 0;
    if (v->group) {  // interleaved rows: the first of the job's rows at or after ylo, within yhi?
        int d = (int)ylo - v->y0, q = d / v->gstride;
        if (d - q * v->gstride >= v->group && v->y0 + (q + 1) * v->gstride > (int)yhi) return 0;
    }
    *i0 = (int)xlo; *i1 = (int)xhi; *j0 = (int)ylo; *j1 = (int)yhi;
    return behind ? 2 : 1;
}

// Rasterize one packed cell into the job's pending lists.
UG_INLINE void zs_cell(const float4 p[4], const zs_view *vp, __global const float4 *ray, __global int *count,
                       __global float4 *seg, int K, __global const int *base, volatile __local int *flags) {
    const zs_view v = *vp;
    float3 e[4], key[4];
    float s[4];
    for (int k = 0; k < 4; k++) {
        e[k] = p[k].xyz; s[k] = p[k].w; key[k] = (float3)((float)k, 0.0f, 0.0f);
    }
    int i0, i1, j0, j1;
    float px_[4], py_[4];
    int cover = zs_cover(&v, p, px_, py_, &i0, &i1, &j0, &j1);
    if (!cover) return;
    ug_tet t;
    if (!ug_tet_setup(e, key, s, &t)) return;  // flat cell: no volume, no light
    // a vertex far off screen: its crossings lose precision to cancellation; test the box
    float big = 131072.0f;
    int wide = cover == 2;
    for (int k = 0; k < 4 && !wide; k++) wide = !(ug_fabs(px_[k]) <= big && ug_fabs(py_[k]) <= big);
    ug_raster r;
    if (!wide) ug_raster_setup(&t, px_, py_, v.parallel, &r);
    for (int j = j0; j <= j1; j++) {
        int rj = zs_rel(&v, j);  // the job's row of image row j
        if (rj < 0) continue;   // another strip's row (interleaved strips)
        int a0 = i0, a1 = i1;
        ug_row row;
        if (!wide) {
            float Y = (1.0f - 2.0f * ((float)j + 0.5f) / (float)v.H) * v.sy;  // as zs_ray
            ug_raster_row(&r, v.parallel, (float)j + 0.5f, Y, &row);
            int2 c = ug_raster_cols(&row);
            a0 = ug_max(a0, c.x); a1 = ug_min(a1, c.y);
        }
        for (int i = a0; i <= a1; i++) {
            int px = rj * v.tw + (i - v.x0);
            if (ray[px].w < UG_T_MIN) continue;  // opaque: nothing behind counts
            float zf, zb, sf, sb;
            int hit = -1;
            if (!wide) {
                float X = (2.0f * ((float)i + 0.5f) / (float)v.W - 1.0f) * v.sx;  // as zs_ray
                hit = ug_raster_pixel(&r, &row, (float)i + 0.5f, X, &zf, &zb, &sf, &sb);
            }
            if (hit < 0) {
                float3 o, d;
                zs_ray(&v, i, j, &o, &d);
                hit = ug_tet_ray(&t, o, d, 0.0f, &zf, &zb, &sf, &sb);
            }
            if (!hit) continue;
            int slot = ZS_INC(count[px]);
            if (slot < ZS_LCAP(px)) seg[ZS_LBASE(px) + slot] = zs_seg(zf, zb, sf, sb);
            else ZS_SET(flags[0]);
        }
    }
}

// list[0, a) is sorted (kept from the last batch), list[a, n) is this batch's, unsorted.
// The new run is insertion-sorted on its own (it is short), the two runs are composited in
// merged order up to Z, and what is left is merged through the free tail of the list:
// linear in the kept length. When the tail is too short for the new remains, an insertion
// sort of the remains does it instead.
UG_INLINE void zs_composite_px(const zs_view *vp, int px, float Z, __global float4 *ray, __global int *count,
                                int before, __global float4 *seg, int K, __global const int *base,
                                __global const float8 *tf, int ntf, volatile __local int *flags) {
    const zs_view v = *vp;
    int n = count[px];
    int a = ug_min(before, n);
    // for the host's next batch size: the most segments one pixel got from this batch
    if (n > a) ZS_MAX(flags[2], n - a);
    float4 r = ray[px];
    if (r.w < UG_T_MIN) { count[px] = 0; return; }
    if (n == 0) { ZS_SET(flags[1]); return; }  // nothing pending: the ray waits as it is
    __global float4 *list = seg + ZS_LBASE(px);
    const int cap = ZS_LCAP(px);
    for (int c = a + 1; c < n; c++) {
        float4 x = list[c];
        int b = c - 1;
        while (b >= a && zs_less(x, list[b])) { list[b + 1] = list[b]; b--; }
        list[b + 1] = x;
    }
    float3 o, d;
    zs_ray(&v, v.x0 + px % v.tw, zs_row(&v, px / v.tw), &o, &d);
    float dl = sqrt(d.x * d.x + d.y * d.y + d.z * d.z);
    ug_ray acc;
    acc.rgb = r.xyz; acc.T = r.w;
    int i = 0, j = a;  // heads of the kept and of the new run
    int hint = 0;       // TF table index, carried from segment to segment along the ray
    if (a == 0) {  // nothing kept from earlier batches (the usual case): one sorted run
        while (acc.T >= UG_T_MIN && j < n) {
            float4 g = list[j];
            if (!(g.y < Z)) break;
            j++;
            ug_segment_from(&acc, tf, ntf, g.z, g.w, (g.x - g.y) * dl, &hint);
        }
    } else {
        while (acc.T >= UG_T_MIN) {
            int from_new = i >= a || (j < n && zs_less(list[j], list[i]));
            if (from_new && j >= n) break;
            float4 g = from_new ? list[j] : list[i];
            if (!(g.y < Z)) break;
            if (from_new) j++; else i++;
            ug_segment_from(&acc, tf, ntf, g.z, g.w, (g.x - g.y) * dl, &hint);
        }
    }
    int keep = 0;
    if (acc.T >= UG_T_MIN) {
        int na = a - i, nb = n - j;
        keep = na + nb;
        if (na == 0 || nb == 0 || !zs_less(list[j], list[a - 1])) {
            // already in order (the usual case: the new segments lie behind the kept ones)
            for (int c = 0; c < na; c++) list[c] = list[i + c];
            for (int c = 0; c < nb; c++) list[na + c] = list[j + c];
        } else if (nb <= cap - n) {
            // the new remains to the free tail, the kept ones to the front, then merge backwards
            // into [0, keep): the write position never passes an unread kept segment
            for (int c = 0; c < nb; c++) list[cap - nb + c] = list[j + c];
            for (int c = 0; c < na; c++) list[c] = list[i + c];
            int ia = na - 1, jb = cap - 1, w = keep - 1;
            while (jb >= cap - nb) {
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
    if (keep > 0) ZS_MAX(flags[3], keep);  // ... and the most kept pending
    ray[px] = (float4)(acc.rgb, acc.T);
    if (acc.T >= UG_T_MIN) ZS_SET(flags[1]);
}

#ifdef ZS_POOLED
// Re-lay the pool (P segments) for the lists' present lengths, in place: region px becomes
// [b_px, b_px + count[px] + H) with b the prefix sums and H = (P - sum count) / npx (the
// headroom of every pixel for the next batch; returned). Where every region still has at least
// H / 2 free, nothing moves and the least free room is returned (unless ``force``: after a reset
// the regions are not laid yet). A region moves down or up. Regions keep
// pixel order and each list sits at its region's start, so the ones moving down can move in a
// forward pass (a destination ends before the next region's old start) and then the ones moving
// up in a backward pass (a destination ends before the next region's new start, already moved).
// nb: npx ints of scratch. Serial (ZS_SERIAL).
UG_INLINE int zs_relayout(__global float4 *seg, __global int *base, __global const int *count, __global int *nb,
                          int npx, int P, int force) {
    int total = 0, room = P;
    for (int px = 0; px < npx; px++) {
        int n = count[px];
        total += n;
        room = ug_min(room, base[px + 1] - base[px] - n);
    }
    int H = (P - total) / npx;
    if (!force && 2 * room >= H) return room;  // the regions still fit: nothing moves
    int b = 0;
    for (int px = 0; px < npx; px++) {
        int ob = base[px], n = count[px];
        nb[px] = b;
        if (b < ob) for (int c = 0; c < n; c++) seg[b + c] = seg[ob + c];
        b += n + H;
    }
    for (int px = npx - 1; px >= 0; px--) {
        int ob = base[px], n = count[px], d = nb[px];
        if (d > ob) for (int c = n - 1; c >= 0; c--) seg[d + c] = seg[ob + c];
    }
    for (int px = 0; px < npx; px++) base[px] = nb[px];
    base[npx] = b;
    return H;
}
#endif

typedef struct {
    int x0, y0, tw, th;   // pixel rectangle
    int start, end;       // packed cells [start, end), sorted by front
    int slot;             // state slot; -1: the work-group's own (the job runs from reset to final)
    int flags;            // ZS_RESET: start from transparent rays; ZS_FINAL: composite all, write out
    float limit;          // sweep depth after the last cell (no later cell starts before it)
    int out;              // output tile index for ZS_FINAL (premultiplied RGBA, alpha = 1 - T)
    int group, gstride;   // interleaved rows (zs_view): th rows in groups of `group`, one every `gstride`
} zs_job;

#define ZS_RESET 1
#define ZS_FINAL 2
#define ZS_UNPARK 4        // the job runs on a parked slot (the host's re-run after a growth)
#define ZS_GROW 1          // status: one cell overflows the lists; pos = its index
#define ZS_PARKED 2        // status: the job's slot is parked, nothing done (pos = start)
#define ZS_MAX_BATCH 65536

// ctrl: [0] the job counter (zero at launch), then per job 5 ints: code, pos = first cell not
// swept, done = all opaque, batches, overflow retries.
// Slot state: (batch size for the next batch, done: 1 opaque, 2 parked). A job of an explicit slot
// (out of core: the host may queue the next launch before this one's status is back) that stops
// with ZS_GROW parks its slot: later jobs of that slot do nothing (not even their reset) and report
// ZS_PARKED, until the host has grown the lists and re-run them in order, with ZS_UNPARK.
// Cells: ZS_INDEXED (in core): list[c] is a cell, cellv[list[c]] its 4 vertex ids (any order)
// into verts, front[list[c]] its front depth; else (out of core) cell c is packed as
// verts[4c .. 4c + 3] with front[c], and cellv, list are not read.
#ifdef ZS_INDEXED
#define ZS_FRONT(c) front[list[c]]
#else
#define ZS_FRONT(c) front[c]
#endif

UG_INLINE void zs_fetch(__global const float4 *verts, __global const int4 *cellv, __global const int *list,
                        int c, float4 p[4]) {
#ifdef ZS_INDEXED
    int4 id = cellv[list[c]];
    // the vertices in increasing global id (the canonical face order): a 5-comparator network
    int t;
#define ZS_CSWAP(a, b) if (id.b < id.a) { t = id.a; id.a = id.b; id.b = t; }
    ZS_CSWAP(x, y) ZS_CSWAP(z, w) ZS_CSWAP(x, z) ZS_CSWAP(y, w) ZS_CSWAP(y, z)
#undef ZS_CSWAP
    p[0] = verts[id.x]; p[1] = verts[id.y]; p[2] = verts[id.z]; p[3] = verts[id.w];
#else
    for (int k = 0; k < 4; k++) p[k] = verts[4 * c + k];
#endif
}

__kernel void zs_sweep(__global const float4 *verts, __global const int4 *cellv, __global const int *list,
                       __global const float *front,
                       __global const zs_job *jobs, int njobs, volatile __global int *ctrl,
                       zs_view view, int NPX, __global float4 *rays, __global int *counts,
                       __global int *saved, __global float4 *segs, int K, __global int *bases,
                       __global int2 *slots, __global float4 *out,
                       __global const float8 *tf, int ntf, int first_batch) {
    volatile __local int l_job;
    volatile __local int flags[4];  // overflow, any pixel not opaque, most added, most kept
    int lid = get_local_id(0), L = get_local_size(0);
    for (;;) {
        barrier(CLK_LOCAL_MEM_FENCE | CLK_GLOBAL_MEM_FENCE);
        if (lid == 0) l_job = atomic_inc(ctrl);
        barrier(CLK_LOCAL_MEM_FENCE);
        int jn = l_job;
        if (jn >= njobs) break;
        zs_job jb = jobs[jn];
        int slot = jb.slot >= 0 ? jb.slot : (int)get_group_id(0);
        // a parked slot: skip the job (every item read the same slot word after the same barrier;
        // the barrier below orders these reads before item 0's reset of the word)
        int parked = jb.slot >= 0 && !(jb.flags & ZS_UNPARK) && slots[slot].y == 2;
        barrier(CLK_GLOBAL_MEM_FENCE);
        if (parked) {
            if (lid == 0) {
                __global int *ps = (__global int *)ctrl + 4 + 5 * jn;
                ps[0] = ZS_PARKED; ps[1] = jb.start; ps[2] = 0; ps[3] = 0; ps[4] = 0;
            }
            continue;
        }
        zs_view v = view;
        v.x0 = jb.x0; v.y0 = jb.y0; v.tw = jb.tw; v.th = jb.th; v.group = jb.group; v.gstride = jb.gstride;
        int npx = jb.tw * jb.th;
        __global float4 *ray = rays + (size_t)slot * NPX;
        __global int *count = counts + (size_t)slot * NPX;
        __global int *save = saved + (size_t)slot * NPX;
        __global float4 *seg = segs + (size_t)slot * NPX * K;
        __global int *base = bases + (size_t)slot * (NPX + 1);
        if (jb.flags & ZS_RESET) {
            for (int px = lid; px < npx; px += L) { ray[px] = (float4)(0.0f, 0.0f, 0.0f, 1.0f); count[px] = 0; }
            if (lid == 0) slots[slot] = (int2)(first_batch > 0 ? first_batch : ug_max(slots[slot].x, 1), 0);
        }
#ifdef ZS_POOLED
        // every launch checks the regions: laid after a reset, re-laid after the host grew the pool
        // (K doubled: the overflowing pixel's region is full)
        int H = zs_relayout(seg, base, count, save, npx, NPX * K, jb.flags & ZS_RESET);
#endif
        barrier(CLK_LOCAL_MEM_FENCE | CLK_GLOBAL_MEM_FENCE);
        int2 st = slots[slot];
        int batch = st.x, done = st.y == 1, pos = jb.start, code = 0, nbatch = 0, nretry = 0;
        while (!done && pos < jb.end) {
            int b = ug_min(batch, jb.end - pos);
            float Z = pos + b < jb.end ? ZS_FRONT(pos + b) : jb.limit;
            barrier(CLK_LOCAL_MEM_FENCE);  // everyone has read the last batch's flags
            for (int k = lid; k < 4; k += L) flags[k] = 0;
            for (int px = lid; px < npx; px += L) save[px] = count[px];
            barrier(CLK_LOCAL_MEM_FENCE | CLK_GLOBAL_MEM_FENCE);
            // a contiguous run of cells per work item: where the items of a group run one after
            // another (CPU drivers) segments arrive nearly in depth order and sort in linear time
            int per = (b + L - 1) / L, c0 = pos + lid * per, c1 = ug_min(c0 + per, pos + b);
            for (int c = c0; c < c1; c++) {
                float4 p[4];
#ifdef ZS_PREFETCH
                // (ZS_INDEXED on PoCL's CPU driver) cells come in depth order, scattered in memory:
                // prefetch the vertex ids two cells ahead and the vertices one cell ahead (a cache
                // miss per cell was ~5 % of the kernel; Oclgrind has no prefetch)
                if (c + 2 < c1) __builtin_prefetch(cellv + list[c + 2], 0, 3);
                if (c + 1 < c1) {
                    int4 id = cellv[list[c + 1]];
                    __builtin_prefetch(verts + id.x, 0, 3); __builtin_prefetch(verts + id.y, 0, 3);
                    __builtin_prefetch(verts + id.z, 0, 3); __builtin_prefetch(verts + id.w, 0, 3);
                }
#endif
                zs_fetch(verts, cellv, list, c, p);
                zs_cell(p, &v, ray, count, seg, K, base, flags);
            }
            barrier(CLK_LOCAL_MEM_FENCE | CLK_GLOBAL_MEM_FENCE);
            nbatch++;
            if (flags[0]) {  // overflow: roll the batch back, retry smaller
                for (int px = lid; px < npx; px += L) count[px] = save[px];
                nretry++;
                if (b == 1) { code = ZS_GROW; break; }
                batch = ug_max(1, b / 2);
                continue;
            }
            for (int px = lid; px < npx; px += L)
                zs_composite_px(&v, px, Z, ray, count, save[px], seg, K, base, tf, ntf, flags);
            barrier(CLK_LOCAL_MEM_FENCE | CLK_GLOBAL_MEM_FENCE);
            pos += b;
            int added = flags[2];
            if (!flags[1]) done = 1;
#ifdef ZS_POOLED
            H = zs_relayout(seg, base, count, save, npx, NPX * K, 0);
            float room = (float)ug_max(H, 1);
#else
            float room = (float)ug_max(K - flags[3], 1);
#endif
            if (added == 0) batch = ug_min(4 * b, ZS_MAX_BATCH);
            else {
                batch = (int)ug_clamp(0.75f * room * (float)b / (float)added, 1.0f, (float)ug_min(4 * b, ZS_MAX_BATCH));
            }
        }
        if (code == 0 && !done && (jb.flags & ZS_FINAL)) {  // composite everything left (all lists sorted)
            barrier(CLK_LOCAL_MEM_FENCE);
            for (int k = lid; k < 4; k += L) flags[k] = 0;
            barrier(CLK_LOCAL_MEM_FENCE | CLK_GLOBAL_MEM_FENCE);
            for (int px = lid; px < npx; px += L)
                zs_composite_px(&v, px, jb.limit, ray, count, count[px], seg, K, base, tf, ntf, flags);
            barrier(CLK_LOCAL_MEM_FENCE | CLK_GLOBAL_MEM_FENCE);
        }
        if (code == 0 && (jb.flags & ZS_FINAL) && jb.out >= 0) {
            __global float4 *o = out + (size_t)jb.out * NPX;
            for (int px = lid; px < npx; px += L) { float4 r = ray[px]; o[px] = (float4)(r.xyz, 1.0f - r.w); }
        }
        if (lid == 0) {
            slots[slot] = (int2)(batch, code == ZS_GROW && jb.slot >= 0 ? 2 : done);
            __global int *st = (__global int *)ctrl + 4 + 5 * jn;
            st[0] = code; st[1] = pos; st[2] = done; st[3] = nbatch; st[4] = nretry;
        }
    }
}
