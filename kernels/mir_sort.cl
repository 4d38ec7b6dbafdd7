// MIR step 2 on the device (the gpu variant, when the records fit the device's memory): a stable
// LSD radix sort of the records by their 64-bit key (pixel << 32 | sortable z_front), 8 bits a
// pass, then every run of equal keys put in the canonical order of
// viewer.render.mir_build.canonical_ties (by the bits of z_back, s_front, s_back), so the sorted
// records are bitwise those of the host's external sort.
//
// A pass: rs_count gives every work-group's histogram of its block of records; rs_scan turns the
// histograms (digit-major, group-minor) into every (digit, group)'s first output slot; rs_scatter
// moves each group's block, chunk after chunk of L records, keeping the input order among equal
// digits (stable). Passes whose digits are all equal are skipped by the host (rs_scan says so).
//
// What a work-group shares, and what orders it (no race is "benign"):
//   rs_count    lh[256]: zeroed (each item its bins), barrier, then only atomic_inc, barrier, then
//               each item reads its own bins;
//   rs_scan     (one work-group) rows[256]: each item writes the sums of its own digits, barrier,
//               item 0 alone turns them into row starts and writes skip[0], barrier, each item
//               reads the starts of its own digits and rewrites its own rows of hist;
//   rs_scatter  base[256]: written by each item for its own bins, barrier; per chunk dig[L]:
//               each item writes its slot, barrier, all read dig and base, barrier, the chunk's
//               last item of each digit alone advances base[d], barrier before the next chunk.
//   rs_runs / rs_ties: runs of equal keys are found by rs_runs (reads only) and sorted by
//               rs_ties, where only the run's first item touches the run's records.
// Every barrier is reached by every item: loop bounds depend only on kernel arguments and the
// group id.

typedef struct {  // as mir_project.cl: 20 bytes
    uint zkey, pixel;
    float zb, sf, sb;
} mir_record;

#define RS_BINS 256
#define RS_MAX_LOCAL 256
#define RS_NONE 0xFFFFFFFFu

inline uint rs_digit(mir_record r, int shift) {
    ulong k = ((ulong)r.pixel << 32) | (ulong)r.zkey;
    return (uint)(k >> shift) & 0xFFu;
}

__kernel void rs_count(__global const mir_record *in, uint n, int shift, uint block, __global uint *hist) {
    __local uint lh[RS_BINS];
    int lid = get_local_id(0), L = get_local_size(0);
    uint g = get_group_id(0), G = get_num_groups(0);
    for (int d = lid; d < RS_BINS; d += L) lh[d] = 0;
    barrier(CLK_LOCAL_MEM_FENCE);
    uint a = g * block, b = min(n, a + block);
    for (uint i = a + lid; i < b; i += L) atomic_inc(&lh[rs_digit(in[i], shift)]);
    barrier(CLK_LOCAL_MEM_FENCE);
    for (int d = lid; d < RS_BINS; d += L) hist[d * G + g] = lh[d];
}

// One work-group: hist[d * G + g] (counts) -> the exclusive prefix sum in that order.
// skip[0] = 1 when one digit holds all n records (the pass would not move anything).
__kernel void rs_scan(__global uint *hist, uint G, uint n, __global uint *skip) {
    __local uint rows[RS_BINS];
    int lid = get_local_id(0), L = get_local_size(0);
    for (int d = lid; d < RS_BINS; d += L) {
        uint s = 0;
        for (uint g = 0; g < G; g++) s += hist[d * G + g];
        rows[d] = s;
    }
    barrier(CLK_LOCAL_MEM_FENCE);
    if (lid == 0) {
        uint run = 0, whole = 0;
        for (int d = 0; d < RS_BINS; d++) {
            uint c = rows[d];
            whole |= c == n;
            rows[d] = run;
            run += c;
        }
        skip[0] = whole;
    }
    barrier(CLK_LOCAL_MEM_FENCE);
    for (int d = lid; d < RS_BINS; d += L) {
        uint run = rows[d];
        for (uint g = 0; g < G; g++) {
            uint c = hist[d * G + g];
            hist[d * G + g] = run;
            run += c;
        }
    }
}

__kernel void rs_scatter(__global const mir_record *in, __global mir_record *out, uint n, int shift, uint block,
                         __global const uint *offs) {
    __local uint base[RS_BINS];
    __local uint dig[RS_MAX_LOCAL];
    int lid = get_local_id(0), L = get_local_size(0);
    uint g = get_group_id(0), G = get_num_groups(0);
    for (int d = lid; d < RS_BINS; d += L) base[d] = offs[d * G + g];
    barrier(CLK_LOCAL_MEM_FENCE);
    uint a = g * block, b = min(n, a + block);
    for (uint c = a; c < b; c += L) {
        uint i = c + lid;
        uint d = i < b ? rs_digit(in[i], shift) : RS_NONE;  // only the digit crosses the barrier
        dig[lid] = d;
        barrier(CLK_LOCAL_MEM_FENCE);
        uint rank = 0;
        int last = 1;
        if (d != RS_NONE) {
            for (int j = 0; j < L; j++) {
                uint e = dig[j];
                if (j < lid) rank += e == d;
                else if (j > lid && e == d) last = 0;
            }
            out[base[d] + rank] = in[i];
        }
        barrier(CLK_LOCAL_MEM_FENCE);
        if (d != RS_NONE && last) base[d] += rank + 1;
        barrier(CLK_LOCAL_MEM_FENCE);
    }
}

inline int rs_same_key(mir_record a, mir_record b) { return a.pixel == b.pixel && a.zkey == b.zkey; }

// runs[i] = the length of the run of equal keys starting at i when i starts one of 2 or more, else 0
__kernel void rs_runs(__global const mir_record *recs, uint n, __global uint *runs) {
    uint i = get_global_id(0);
    if (i >= n) return;
    uint len = 0;
    if (i + 1 < n && rs_same_key(recs[i], recs[i + 1]) && (i == 0 || !rs_same_key(recs[i - 1], recs[i]))) {
        len = 2;
        while (i + len < n && rs_same_key(recs[i], recs[i + len])) len++;
    }
    runs[i] = len;
}

inline int rs_tie_less(mir_record a, mir_record b) {  // by the bits of z_back, then s_front, then s_back
    uint a0 = as_uint(a.zb), b0 = as_uint(b.zb), a1 = as_uint(a.sf), b1 = as_uint(b.sf);
    return a0 < b0 || (a0 == b0 && (a1 < b1 || (a1 == b1 && as_uint(a.sb) < as_uint(b.sb))));
}

__kernel void rs_ties(__global mir_record *recs, uint n, __global const uint *runs) {
    uint i = get_global_id(0);
    if (i >= n) return;
    uint len = runs[i];
    for (uint c = 1; c < len; c++) {  // insertion sort of the run (runs are short)
        mir_record x = recs[i + c];
        uint b = c;
        while (b > 0 && rs_tie_less(x, recs[i + b - 1])) { recs[i + b] = recs[i + b - 1]; b--; }
        recs[i + b] = x;
    }
}

// ---- the banded build (viewer/render/mir_band.py): a band of rows' records, appended in any
// order with every pixel's count (mir_append_list), are put in their pixel's slots by a counting
// scatter and every pixel's few records then sorted by (z_front, z_back, s_front, s_back) bits:
// the order of the host's sort and canonical_ties, so the entry is bitwise the same.
//   px_scatter  reads only: record i goes to first[q] + ranks[i], its pixel q's first slot and its
//               place among that pixel's records (mir_append_list drew it from the pixel's count),
//               every slot written by one record.
//   px_order    work item q alone touches the records first[q] .. first[q + 1].

__kernel void px_scatter(__global const mir_record *in, uint n, uint p0, __global const uint *first,
                         __global const uint *ranks, __global mir_record *out) {
    uint i = get_global_id(0);
    if (i >= n) return;
    mir_record r = in[i];
    out[first[r.pixel - p0] + ranks[i]] = r;
}

inline int px_less(mir_record a, mir_record b) {  // key (one pixel: z_front), then the tie order
    return a.zkey < b.zkey || (a.zkey == b.zkey && rs_tie_less(a, b));
}

__kernel void px_order(__global mir_record *recs, __global const uint *first, uint npix) {
    uint q = get_global_id(0);
    if (q >= npix) return;
    uint a = first[q], n = first[q + 1] - a;
    for (uint c = 1; c < n; c++) {  // insertion sort (a pixel holds tens of records)
        mir_record x = recs[a + c];
        uint b = c;
        while (b > 0 && px_less(x, recs[a + b - 1])) { recs[a + b] = recs[a + b - 1]; b--; }
        recs[a + b] = x;
    }
}
