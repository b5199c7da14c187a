/* Shared by the translation units of scan.runtime._preprocess_c: the includes, the integer types,
 * the build's SIMD clones and the kernels of one grid (runtime/preprocess_grid.c), which
 * runtime/_preprocess_c.c calls from its two entries per grid. Every kernel is plain C on
 * buffers the caller sized; none allocates, except the radix sort's histograms. */
#ifndef SCAN_PREPROCESS_C_H
#define SCAN_PREPROCESS_C_H
#define PY_SSIZE_T_CLEAN
#include <Python.h>

#include <float.h>
#include <math.h>
#include <stdint.h>
#include <stdlib.h>
#include <string.h>

typedef int64_t i64;
typedef uint64_t u64;
typedef uint32_t u32;

/* The hot loops are built twice on x86-64 with glibc: for AVX2 (8 float lanes, vroundps; popcnt,
 * which the baseline build calls a library routine for) and for any x86-64; the loader picks one
 * on the running CPU. */
#if defined(__x86_64__) && defined(__GLIBC__) && defined(__GNUC__) && !defined(__clang__)
#define VECTOR_CLONES __attribute__((target_clones("avx2", "default")))
#define POPCNT_CLONES __attribute__((target_clones("popcnt", "default")))
#else
#define POPCNT_CLONES
#define VECTOR_CLONES
#endif

/* The bits needed for values below x (x >= 1): the smallest s with 2**s >= x. */
static inline int bits_for(i64 x) {
    int s = 0;
    while (s < 63 && ((u64)1 << s) < (u64)x) s++;
    return s;
}

/* Items a loop that writes four at a time may write past a table's end (the layout leaves them
 * after the pooling buckets' tables and the source rows): it writes before it tests, so that the
 * short rows of most destinations take no mispredicted branch. */
#define ROW_SLACK 3

/* Sources grouped by key (keys in [0, cells)), as voxel_hash.group_keys: uniq[:M] the sorted unique
 * keys, sources[S (+3 written)] the indices by key and by index within a key, runs[:M] sources per
 * key, and sizes[buckets] the groups per pooling bucket (1 to 62 buckets); the runs of equal
 * consecutive keys (run r: sources start[r] .. start[r + 1] - 1, *n_runs of them, S + 1 items)
 * and the group of each (run_group[S]); work: 2 * S items. Returns M, or -1 when out of memory. */
i64 group_sources(const i64 *keys, i64 n, i64 cells, i64 *uniq, i64 *sources, i64 *runs, i64 *start, i64 *run_group,
                  i64 *n_runs, i64 *work, i64 buckets, i64 *sizes);

/* The offsets of one kernel, grouped for the two neighbour lookups (preprocess_compiled._params). */
typedef struct {
    i64 k;                 /* offsets without the centre, K <= 32 for the column masks, < 256 */
    i64 nr;                /* neighbour columns (column masks) */
    const i64 *col_dx, *col_dy, *col_valid, *col_first, *run_of, *step_of;
    i64 n_runs;            /* runs of consecutive key deltas (merge) */
    const i64 *delta, *run_first, *run_len;
    const i64 *kernel_index; /* kernel index of each offset (the centre left out) */
} Offsets;

/* The column masks (3 <= GZ <= 64, GY >= 3, K <= 32, R <= 64, M < 2**31 - 1): see preprocess_grid.c. */
i64 grid_columns(const i64 *keys, i64 m, i64 gz, i64 gy, const Offsets *off, i64 *col_start, u64 *col_mask,
                 int32_t *near, u32 *bits_of, uint8_t *counts, int32_t *voxel_col, uint8_t *voxel_z, i64 *by_count,
                 i64 *line, int32_t *win);
void column_pairs(const i64 *col_start, const u64 *col_mask, const int32_t *near, const int32_t *voxel_col,
                  const uint8_t *voxel_z, const u32 *bits_of, const uint8_t *counts, const i64 *rank, i64 m,
                  const Offsets *off, const i64 *by_count, const i64 *hist, const i64 *base, const i64 *per_offset,
                  const i64 *chunk_ends, i64 *pairs, i64 *product);
/* The merge (any grid): see preprocess_grid.c. */
i64 neighbours_merge(const i64 *keys, i64 m, const Offsets *off, int32_t *rows, uint8_t *offsets, uint8_t *counts,
                     i64 *per_offset, i64 *sentinel_keys, i64 *pointers);
void pair_tables(const int32_t *rows, const uint8_t *offsets, const uint8_t *counts, const i64 *order,
                 const i64 *rank, i64 m, i64 kk, const i64 *base, const i64 *chunk_ends, i64 *pairs, i64 *product,
                 i64 *start, i64 *cursor);
void count_order(const uint8_t *counts, i64 m, i64 kk, i64 *order, i64 *rank, i64 *hist);
void pool_tables(const i64 *sources, const i64 *runs, i64 g_n, const i64 *order, const i64 *sizes, i64 buckets,
                 i64 *flat, i64 *rows, i64 *last_of, const i64 *keys, const i64 *dims, i64 *coords);
void source_rows_by_run(const i64 *start, const i64 *run_group, i64 n_runs, const i64 *rank, i64 *source_rows);
void coarse_keys(const i64 *coords, i64 m, i64 factor, const i64 *dims, int flatten, i64 *keys);

#endif
