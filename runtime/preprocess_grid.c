/* The kernels of one grid of scan.runtime._preprocess_c: grouping, the two neighbour lookups, the
 * count order, the pair tables and the pooling tables. Plain C on buffers the caller sized (the
 * layout of a grid's scratch and outputs is runtime/_preprocess_c.c's); every input is trusted
 * (sorted unique keys, padded cells, the offsets' invariants), the caller checked them. */
#include "preprocess_c.h"

/* An LSD radix sort of the n packed items a[i] = key << shift | payload (keys in [0, cells)),
 * digits of at most 12 bits, histograms from one read; returns the sorted array (one of a, tmp) or
 * NULL when out of memory. */
static i64 *radix_sort(i64 n, i64 cells, int shift, i64 *a, i64 *tmp) {
    const int bits = cells > 1 ? bits_for(cells) : 1;
    const int passes = (bits + 11) / 12, width = (bits + passes - 1) / passes;
    const i64 mask = ((i64)1 << width) - 1, size = ((i64)1 << width) + 1;
    i64 *count = calloc((size_t)(passes * size), sizeof(i64));
    if (!count) return NULL;
    for (i64 i = 0; i < n; i++) {
        const i64 key = a[i] >> shift;
        for (int q = 0; q < passes; q++) count[q * size + ((key >> (q * width)) & mask) + 1]++;
    }
    for (int q = 0; q < passes; q++) {
        i64 *cq = count + q * size;
        for (i64 d = 0; d < size - 1; d++) cq[d + 1] += cq[d];
        const int digit_shift = shift + q * width;
        for (i64 i = 0; i < n; i++) tmp[cq[(a[i] >> digit_shift) & mask]++] = a[i];
        i64 *swap = a;
        a = tmp;
        tmp = swap;
    }
    free(count);
    return a;
}

/* The same sort for keys too wide to pack with their run index: the run indices a[:n], sorted by
 * the key of their first source (keys[start[r]]), read through the index in every pass. */
static i64 *radix_sort_wide(i64 n, i64 cells, const i64 *keys, const i64 *start, i64 *a, i64 *tmp) {
    const int bits = bits_for(cells), passes = (bits + 11) / 12, width = (bits + passes - 1) / passes;
    const i64 mask = ((i64)1 << width) - 1, size = ((i64)1 << width) + 1;
    i64 *count = malloc((size_t)size * sizeof(i64));
    if (!count) return NULL;
    for (int q = 0; q < passes; q++) {
        const int sh = q * width;
        memset(count, 0, (size_t)size * sizeof(i64));
        for (i64 i = 0; i < n; i++) count[((keys[start[a[i]]] >> sh) & mask) + 1]++;
        for (i64 d = 0; d < size - 1; d++) count[d + 1] += count[d];
        for (i64 i = 0; i < n; i++) tmp[count[(keys[start[a[i]]] >> sh) & mask]++] = a[i];
        i64 *swap = a;
        a = tmp;
        tmp = swap;
    }
    free(count);
    return a;
}

/* The pooling bucket of a destination with c >= 1 sources: ceil(log2 c) (the bit length of
 * c - 1), capped at buckets - 1. */
static inline i64 bucket_of(i64 c, i64 buckets) {
    const i64 bk = c > 1 ? 64 - __builtin_clzll((u64)(c - 1)) : 0;
    return bk < buckets - 1 ? bk : buckets - 1;
}

/* Runs of equal consecutive keys are sorted as one item (a stable sort keeps their index order):
 * consecutive points of a scan often share a voxel (60 % of the real sample's). */
i64 group_sources(const i64 *keys, i64 n, i64 cells, i64 *uniq, i64 *sources, i64 *runs, i64 *start, i64 *run_group,
                  i64 *n_runs_out, i64 *work, i64 buckets, i64 *sizes) {
    /* The runs: run r is sources start[r] .. start[r + 1] - 1. The loops write before they test
     * (no branch on the data: it would mispredict). */
    i64 *a = work, n_runs = 0, m = 0;
    for (i64 i = 0; i < n; i++) {
        start[n_runs] = i;
        n_runs += !i || keys[i] != keys[i - 1];
    }
    start[n_runs] = n;
    const int shift = bits_for(n_runs), wide = bits_for(cells > 1 ? cells : 2) + shift > 62;
    const i64 index_mask = wide ? -1 : ((i64)1 << shift) - 1;
    for (i64 r = 0; r < n_runs; r++) a[r] = wide ? r : (keys[start[r]] << shift) | r;
    i64 *sorted = wide ? radix_sort_wide(n_runs, cells, keys, start, a, a + n) : radix_sort(n_runs, cells, shift, a, a + n);
    if (!sorted) return -1;
    i64 previous = -1, w = 0, run = 0;
    memset(sizes, 0, (size_t)buckets * sizeof(i64));
    for (i64 t = 0; t < n_runs; t++) {
        const i64 r = sorted[t] & index_mask, first = start[r], k = wide ? keys[first] : sorted[t] >> shift;
        const i64 len = start[r + 1] - first, fresh = k != previous;
        if (fresh && m) {
            runs[m - 1] = run;
            sizes[bucket_of(run, buckets)]++;
        }
        run = fresh ? len : run + len;
        m += fresh;
        previous = k;
        uniq[m - 1] = k;
        run_group[r] = m - 1;
        /* Four sources at once (a run's sources are consecutive); a longer run writes on.
         * Writes past the run are overwritten by the next runs (sources has 3 more items). */
        for (int j = 0; j < 4; j++) sources[w + j] = first + j;
        for (i64 j = 4; j < len; j++) sources[w + j] = first + j;
        w += len;
    }
    if (m) {
        runs[m - 1] = run;
        sizes[bucket_of(run, buckets)]++;
    }
    *n_runs_out = n_runs;
    return m;
}

/* The count-bits loop of grid_columns, a column at a time: the masks of a column's neighbour
 * columns are read once for all its voxels. */
VECTOR_CLONES
static void column_counts_loop(const u64 *col_mask, i64 nc, const int32_t *near, const Offsets *off, u32 *bits_of,
                               uint8_t *counts, int32_t *voxel_col, uint8_t *voxel_z, i64 *by_count) {
    const i64 nr = off->nr, kk = off->k;
    /* The cells z - 1, z, z + 1 of a column, packed onto a run's offsets: entry [valid][cells]. */
    u32 packed[8][8];
    for (int valid = 0; valid < 8; valid++)
        for (int cells = 0; cells < 8; cells++) {
            u32 o = 0, bits = 0;
            for (int d = 0; d < 3; d++)
                if ((valid >> d) & 1) bits |= (u32)((cells >> d) & 1) << o++;
            packed[valid][cells] = bits;
        }
    /* acc[c][o]: the pairs of offset o of voxels with c neighbours, one lane per offset (a fixed
     * 32-lane loop that runs as SIMD, where a loop over the set bits mispredicts). */
    static const u32 lane_bit[32] = {
        1u << 0,  1u << 1,  1u << 2,  1u << 3,  1u << 4,  1u << 5,  1u << 6,  1u << 7,
        1u << 8,  1u << 9,  1u << 10, 1u << 11, 1u << 12, 1u << 13, 1u << 14, 1u << 15,
        1u << 16, 1u << 17, 1u << 18, 1u << 19, 1u << 20, 1u << 21, 1u << 22, 1u << 23,
        1u << 24, 1u << 25, 1u << 26, 1u << 27, 1u << 28, 1u << 29, 1u << 30, 1u << 31};
    u32 acc[33][32]; /* M < 2**31 */
    memset(acc, 0, sizeof(acc));
    const u32 *pk[64];
    u64 nm[64];
    i64 v = 0;
    for (i64 j = 0; j < nc; j++) {
        for (i64 r = 0; r < nr; r++) {
            nm[r] = col_mask[near[j * nr + r]];
            pk[r] = packed[off->col_valid[r]];
        }
        for (u64 mask = col_mask[j]; mask; mask &= mask - 1, v++) {
            const int z = __builtin_ctzll(mask), below = z - 1; /* a voxel's z is >= 1 (padding) */
            u32 nb = 0;
            for (i64 r = 0; r < nr; r++) nb |= pk[r][(nm[r] >> below) & 7u] << off->col_first[r];
            const int n = __builtin_popcount(nb);
            bits_of[v] = nb;
            counts[v] = (uint8_t)n;
            voxel_col[v] = (int32_t)j;
            voxel_z[v] = (uint8_t)z;
            u32 *a = acc[n];
            for (int o = 0; o < 32; o++) a[o] += (nb & lane_bit[o]) ? 1u : 0u;
        }
    }
    for (i64 o = 0; o < kk; o++)
        for (i64 n = 0; n <= kk; n++) by_count[o * (kk + 1) + n] = acc[n][o];
}

/* The neighbour columns of the sorted lines line[:C] of a grid with GY lines per x step: for run r
 * the line col_dx[r] x steps and col_dy[r] lines away (each in -1..1), as near[j * R + r] (C for
 * none). The lines are swept an x step (a "row") at a time through a window of three rows, each
 * line's column or C (win: 3 * (GY + 2) items of scratch, a row's lines at 1 .. GY): every lookup
 * is in the window (in L1), where a merge of the sorted lines mispredicts its pointer steps. */
static void neighbour_columns(const i64 *line, i64 nc, i64 gy, const Offsets *off, int32_t *win, int32_t *near) {
    const i64 w = gy + 2, nr = off->nr;
    /* slot_row[s]: the row whose lines the window's slot s ((row + 3) % 3) holds, from its columns
     * slot_first[s] .. slot_end[s] - 1. */
    i64 slot_row[3] = {-2, -2, -2}, slot_first[3] = {0, 0, 0}, slot_end[3] = {0, 0, 0}, base[64];
    for (i64 i = 0; i < 3 * w; i++) win[i] = (int32_t)nc;
    i64 first = 0, row = nc ? line[0] / gy : 0;
    while (first < nc) {
        /* This row's columns first .. end - 1; the next row's (if it is row + 1) end .. after - 1. */
        i64 end = first, after;
        while (end < nc && line[end] / gy == row) end++;
        const i64 next = end < nc ? line[end] / gy : -1;
        for (after = end; next == row + 1 && after < nc && line[after] / gy == next;) after++;
        for (i64 x = row - 1; x <= row + 1; x++) {
            const i64 sl = (x + 3) % 3;
            if (slot_row[sl] == x) continue;
            for (i64 c = slot_first[sl]; c < slot_end[sl]; c++) win[sl * w + 1 + line[c] - slot_row[sl] * gy] = (int32_t)nc;
            /* Row - 1 not held yet has no columns (it would have been this row or the next before). */
            slot_row[sl] = x;
            slot_first[sl] = x == row ? first : end;
            slot_end[sl] = x == row ? end : x == row + 1 ? after : end;
            for (i64 c = slot_first[sl]; c < slot_end[sl]; c++) win[sl * w + 1 + line[c] - x * gy] = (int32_t)c;
        }
        for (i64 r = 0; r < nr; r++) base[r] = ((row + off->col_dx[r] + 3) % 3) * w + 1 + off->col_dy[r] - row * gy;
        for (i64 j = first; j < end; j++)
            for (i64 r = 0; r < nr; r++) near[j * nr + r] = win[base[r] + line[j]];
        first = end;
        row = next;
    }
}

/* The z columns of sorted unique keys keys[:M] (a column is a (batch, x, y) line of GZ cells, one
 * bit each in col_mask; col_start its first voxel), their neighbour columns near[:C * R] (C for a
 * missing one; column C is empty), and then which offsets of each voxel have a neighbour (bit o
 * of bits_of for offset o), their count, the voxel's column and z, and by_count[o, c]: the pairs
 * of offset o whose output voxel has c neighbours. line[M + 1], win[3 * (GY + 2)]: scratch.
 * Returns C. */
i64 grid_columns(const i64 *keys, i64 m, i64 gz, i64 gy, const Offsets *off, i64 *col_start, u64 *col_mask,
                 int32_t *near, u32 *bits_of, uint8_t *counts, int32_t *voxel_col, uint8_t *voxel_z, i64 *by_count,
                 i64 *line, int32_t *win) {
    /* Without a branch on the data (a column holds 1 to 3 voxels, a branch would mispredict):
     * the current column's start and mask are rewritten with every voxel. */
    i64 previous = -1, start = 0, nc = 0;
    u64 mask = 0;
    for (i64 i = 0; i < m; i++) {
        const i64 ck = keys[i] / gz, fresh = ck != previous;
        nc += fresh;
        start = fresh ? i : start;
        mask = (fresh ? 0 : mask) | (u64)1 << (keys[i] - ck * gz);
        line[nc - 1] = previous = ck;
        col_start[nc - 1] = start;
        col_mask[nc - 1] = mask;
    }
    col_start[nc] = m;
    col_mask[nc] = 0;
    neighbour_columns(line, nc, gy, off, win, near);
    column_counts_loop(col_mask, nc, near, off, bits_of, counts, voxel_col, voxel_z, by_count);
    return nc;
}

/* The contract's order from neighbour counts in [0, K] (K < 256): a stable counting sort; rank is
 * its inverse, hist[K + 1] the voxels per count. */
void count_order(const uint8_t *counts, i64 m, i64 kk, i64 *order, i64 *rank, i64 *hist) {
    i64 start[257];
    memset(hist, 0, (size_t)(kk + 1) * sizeof(i64));
    for (i64 i = 0; i < m; i++) hist[counts[i]]++;
    start[0] = 0;
    for (i64 j = 0; j <= kk; j++) start[j + 1] = start[j] + hist[j];
    for (i64 i = 0; i < m; i++) {
        const i64 r = start[counts[i]]++;
        order[r] = i;
        rank[i] = r;
    }
}

POPCNT_CLONES
static void column_pairs_loop(const i64 *col_start, const u64 *col_mask, const int32_t *near, const int32_t *voxel_col,
                              const uint8_t *voxel_z, const u32 *bits_of, const uint8_t *counts, const i64 *rank,
                              i64 m, const Offsets *off, i64 *cursor, const i64 *product_start, const i64 *row_start,
                              i64 *pairs, i64 *product) {
    const i64 nr = off->nr, kk = off->k;
    for (i64 v = 0; v < m; v++) {
        const i64 n = counts[v], below = (i64)voxel_z[v] - 1;
        i64 w = product_start[n] + (rank[v] - row_start[n]) * n;
        const int32_t *nb_cols = near + (i64)voxel_col[v] * nr;
        for (u32 nb = bits_of[v]; nb; nb &= nb - 1) {
            const int o = __builtin_ctz(nb);
            const int32_t c = nb_cols[off->run_of[o]];
            const i64 row =
                col_start[c] + __builtin_popcountll(col_mask[c] & (((u64)1 << (below + off->step_of[o])) - 1));
            const i64 pos = cursor[o * (kk + 1) + n]++;
            pairs[pos] = rank[row];
            product[w++] = pos;
        }
    }
}

/* The pairs (offset-major, by output row) and product rows (voxel-major in the new order, each
 * voxel's pairs by offset) from grid_columns' output, visiting the voxels in key order (their data
 * is read in sequence: in the new order, with the caches cold after the graph, it costs more).
 * A pair's place is read off a cursor per (offset, count): the new order sorts by count with ties
 * in key order. Offset o's pairs fill pairs[base[o] .. base[o] + per_offset[o]), and its last
 * chunk, up to chunk_ends[o], is padded with its last pair. */
void column_pairs(const i64 *col_start, const u64 *col_mask, const int32_t *near, const int32_t *voxel_col,
                  const uint8_t *voxel_z, const u32 *bits_of, const uint8_t *counts, const i64 *rank, i64 m,
                  const Offsets *off, const i64 *by_count, const i64 *hist, const i64 *base, const i64 *per_offset,
                  const i64 *chunk_ends, i64 *pairs, i64 *product) {
    const i64 kk = off->k;
    /* cursor[o, c]: offset o's next flat pair row for output voxels with c neighbours; voxel v's
     * product rows start at product_start[c] + (rank[v] - row_start[c]) * c. */
    i64 cursor[32 * 33], product_start[34], row_start[34];
    row_start[0] = product_start[0] = 0;
    for (i64 n = 0; n <= kk; n++) {
        row_start[n + 1] = row_start[n] + hist[n];
        product_start[n + 1] = product_start[n] + hist[n] * n;
    }
    for (i64 o = 0; o < kk; o++) {
        i64 at = base[o];
        for (i64 n = 0; n <= kk; n++) {
            cursor[o * (kk + 1) + n] = at;
            at += by_count[o * (kk + 1) + n];
        }
    }
    column_pairs_loop(col_start, col_mask, near, voxel_col, voxel_z, bits_of, counts, rank, m, off, cursor,
                      product_start, row_start, pairs, product);
    for (i64 o = 0; o < kk; o++) {
        const i64 end = base[o] + per_offset[o];
        if (per_offset[o])
            for (i64 j = end; j < chunk_ends[o]; j++) pairs[j] = pairs[end - 1];
    }
}

/* The neighbours of sorted unique keys keys[:M], by a merge against themselves shifted by each
 * offset's key delta (ascending): rows / offsets the neighbour row and offset of each pair, voxel
 * by voxel; counts and per_offset the pairs per voxel and per offset. The offsets come in runs of
 * consecutive deltas, and each run's first key >= key + its first delta only moves forward.
 * sentinel_keys[M + 4], pointers[R]: scratch. Returns the pairs. */
i64 neighbours_merge(const i64 *keys, i64 m, const Offsets *off, int32_t *rows, uint8_t *offsets, uint8_t *counts,
                     i64 *per_offset, i64 *sentinel_keys, i64 *pointers) {
    /* A sentinel past the last key ends every search without a bounds test. */
    i64 *sk = sentinel_keys, *ptr = pointers, w = 0;
    const i64 nr = off->n_runs;
    memcpy(sk, keys, (size_t)m * sizeof(i64));
    for (int j = 0; j < 4; j++) sk[m + j] = INT64_MAX;
    memset(ptr, 0, (size_t)nr * sizeof(i64));
    memset(per_offset, 0, (size_t)off->k * sizeof(i64));
    for (i64 i = 0; i < m; i++) {
        const i64 key = sk[i], w0 = w;
        for (i64 r = 0; r < nr; r++) {
            const i64 o = off->run_first[r], t = key + off->delta[o];
            i64 p = ptr[r];
            /* Two branch-free steps cover most moves; the loop takes the long ones. */
            p += sk[p] < t;
            p += sk[p] < t;
            while (sk[p] < t) p++;
            ptr[r] = p;
            for (i64 j = 0; j < off->run_len[r]; j++) {
                const i64 h = sk[p] == t + j;
                rows[w] = (int32_t)p;
                offsets[w] = (uint8_t)(o + j);
                per_offset[o + j] += h;
                w += h;
                p += h;
            }
        }
        counts[i] = (uint8_t)(w - w0);
    }
    return w;
}

/* Pairs (offset-major, by output row, each offset's last chunk padded with its last pair) and
 * product rows (voxel-major in the new order) from neighbours_merge's output. start[M + 1],
 * cursor[K]: scratch. */
void pair_tables(const int32_t *rows, const uint8_t *offsets, const uint8_t *counts, const i64 *order,
                 const i64 *rank, i64 m, i64 kk, const i64 *base, const i64 *chunk_ends, i64 *pairs, i64 *product,
                 i64 *start, i64 *cursor) {
    start[0] = 0;
    for (i64 i = 0; i < m; i++) start[i + 1] = start[i] + counts[i];
    memcpy(cursor, base, (size_t)kk * sizeof(i64));
    i64 w = 0;
    for (i64 r = 0; r < m; r++) {
        const i64 v = order[r];
        for (i64 s = start[v]; s < start[v + 1]; s++) {
            const i64 o = offsets[s], pos = cursor[o]++;
            pairs[pos] = rank[rows[s]];
            product[w++] = pos;
        }
    }
    for (i64 o = 0; o < kk; o++)
        if (cursor[o] > base[o])
            for (i64 j = cursor[o]; j < chunk_ends[o]; j++) pairs[j] = pairs[cursor[o] - 1];
}

/* preprocess.pool_tables and the voxels' coordinates in one loop over the destinations (the
 * groups in the new order: order). flat holds the buckets' tables one after another (bucket b:
 * sizes[b] rows of 2**b sources, padded by repeating the last source), rows each destination's
 * row in the concatenation of the buckets, coords the (batch, x, y, z) of each destination from
 * its sorted key keys[order[d]] on the padded grid dims. Each bucket's table is followed by
 * ROW_SLACK items. last_of[G]: scratch. */
void pool_tables(const i64 *sources, const i64 *runs, i64 g_n, const i64 *order, const i64 *sizes, i64 buckets,
                 i64 *flat, i64 *rows, i64 *last_of, const i64 *keys, const i64 *dims, i64 *coords) {
    i64 first_row[62], first_flat[62], acc = 0;
    for (i64 k = 0; k < g_n; k++) {
        acc += runs[k];
        last_of[k] = acc - 1;
    }
    first_row[0] = first_flat[0] = 0;
    for (i64 k = 1; k < buckets; k++) {
        first_row[k] = first_row[k - 1] + sizes[k - 1];
        first_flat[k] = first_flat[k - 1] + (sizes[k - 1] << (k - 1)) + ROW_SLACK;
    }
    const i64 gx = dims[0], gy = dims[1], gz = dims[2];
    for (i64 d = 0; d < g_n; d++) {
        const i64 gr = order[d], n = runs[gr], bk = bucket_of(n, buckets), last = last_of[gr], w = first_flat[bk];
        rows[d] = first_row[bk]++;
        const i64 before = last - n, width = (i64)1 << bk;
        for (i64 t = 1; t <= 4; t++) flat[w + t - 1] = sources[before + t < last ? before + t : last];
        for (i64 t = 5; t <= width; t++) flat[w + t - 1] = sources[before + t < last ? before + t : last];
        first_flat[bk] = w + ((i64)1 << bk);
        const i64 key = keys[gr], column = key / gz, line = column / gy, scan = line / gx;
        i64 *c = coords + d * 4;
        c[3] = key - column * gz - 1;
        c[2] = column - line * gy - 1;
        c[1] = line - scan * gx - 1;
        c[0] = scan;
    }
}

/* The voxel row of every source, source_rows[S], by the runs of equal consecutive keys in source
 * order (run r: sources start[r] .. start[r + 1] - 1, in group run_group[r], whose row is
 * rank[run_group[r]]): the writes are sequential, where a loop over the groups writes each run
 * wherever its sources lie. source_rows has ROW_SLACK items more. */
void source_rows_by_run(const i64 *start, const i64 *run_group, i64 n_runs, const i64 *rank, i64 *source_rows) {
    for (i64 r = 0; r < n_runs; r++) {
        const i64 row = rank[run_group[r]], first = start[r];
        for (int j = 0; j < 4; j++) source_rows[first + j] = row;
        for (i64 i = first + 4; i < start[r + 1]; i++) source_rows[i] = row;
    }
}

/* Floor division of a by a positive b (Python's //). */
static inline i64 floordiv(i64 a, i64 b) {
    const i64 q = a / b;
    return q - ((a % b != 0) & (a < 0));
}

/* Keys on the padded grid dims of the coarse cells of (batch, x, y, z) coordinates coords[M, 4]
 * floored by factor >= 1 (z set to 0 with flatten), as preprocess.sparse_align. */
void coarse_keys(const i64 *coords, i64 m, i64 factor, const i64 *dims, int flatten, i64 *keys) {
    const i64 gx = dims[0], gy = dims[1], gz = dims[2];
    if ((factor & (factor - 1)) == 0) { /* a power of two: floor division is an arithmetic shift */
        const int sh = __builtin_ctzll((u64)factor);
        for (i64 i = 0; i < m; i++) {
            const i64 *c = coords + i * 4;
            const i64 zc = flatten ? 0 : c[3] >> sh;
            keys[i] = ((c[0] * gx + (c[1] >> sh) + 1) * gy + (c[2] >> sh) + 1) * gz + zc + 1;
        }
    } else {
        for (i64 i = 0; i < m; i++) {
            const i64 *c = coords + i * 4;
            const i64 zc = flatten ? 0 : floordiv(c[3], factor);
            keys[i] = ((c[0] * gx + floordiv(c[1], factor) + 1) * gy + floordiv(c[2], factor) + 1) * gz + zc + 1;
        }
    }
}
