/* Continuous density from the cld bits: an integer-weighted space-time average
 * (separable: temporal, then x, y and z), quantised into the flat 3D
 * texture atlas.  NumPy twin: proto/smoothing.py (smoothing_sums, quantise,
 * density_from_sums, SmoothingHistory), shared with the viewers.
 *
 * Host defines, besides the grid (flatcloud.h):
 *   RADIUS, FRAMES        window: 2*RADIUS+1 cells per axis, FRAMES ticks
 *   RING                  cld planes kept, FRAMES + SPREAD - 1
 *   SPREAD                ticks one snapshot's smoothing is spread over (1: not spread)
 *   WS_INIT, WT_INIT      integer weights, spatial and temporal (newest first)
 *   TOTAL_WEIGHT          product of the weight sums, < 2^32
 *   SUM_T                 the narrowest of uchar (unspread only), ushort, uint that holds TOTAL_WEIGHT
 *   QUANT_T               uint when TOTAL_WEIGHT * ATLAS_MAX fits 32 bits, else ulong
 *   SNAP_T                the same for TOTAL_WEIGHT * SPREAD: a finished snapshot
 *   ATLAS_T, ATLAS_MAX    uchar/255 or ushort/65535
 *   COLS                  atlas tile columns: slice k at column k % COLS, row k / COLS
 *   LANES                 sums per 32-bit word in smooth_t_swar (2 or 4; 1: not built); NX is a multiple of LANES
 *   QUANT_MUL, QUANT_ADD, QUANT_SHIFT   optional: the quantisation as (s·MUL + ADD) >> SHIFT in
 *                         32 bits, which the host checked equals the division for every s in [0, TOTAL_WEIGHT]
 */
#include "flatcloud.h"

#define CELL(i, j, k) (((size_t)(k) * NY + (j)) * NX + (i))
#define ATLAS_INDEX(i, j, k) ((((size_t)((k) / COLS) * NY + (j)) * (COLS * NX)) + ((k) % COLS) * NX + (i))

#ifdef RADIUS
__constant uint WS[2 * RADIUS + 1] = WS_INIT;
__constant uint WT[FRAMES] = WT_INIT;

/* Temporal pass: weighted count of cld over FRAMES bit-planes of the ring.
 * `newest` is the ring slot of the snapshot's tick; older ticks sit at
 * decreasing slots (mod RING).  Every pass is layer-local except z, so a
 * launch may cover a slab of layers (global offset in z). */
__kernel void smooth_t(__global const uint *ring, __global SUM_T *st, uint newest)
{
    const int i = get_global_id(0), j = get_global_id(1), k = get_global_id(2);
    const size_t word = WORD_INDEX(i >> 5, j, k);
    const uint bit = i & 31u;
    uint sum = 0;
#pragma unroll
    for (int tau = 0; tau < FRAMES; ++tau) {
        const uint slot = newest >= (uint)tau ? newest - tau : newest + RING - tau;
        sum += WT[tau] * ((ring[slot * PLANE_WORDS + word] >> bit) & 1u);
    }
    st[CELL(i, j, k)] = (SUM_T)sum;
}

__kernel void smooth_x(__global const SUM_T *st, __global SUM_T *sx)
{
    const int i = get_global_id(0), j = get_global_id(1), k = get_global_id(2);
    const size_t c = CELL(i, j, k);
    uint sum = 0;
#pragma unroll
    for (int o = -RADIUS; o <= RADIUS; ++o) {
        if ((uint)(i + o) < (uint)NX)
            sum += WS[o + RADIUS] * st[c + o];
    }
    sx[c] = (SUM_T)sum;
}

__kernel void smooth_y(__global const SUM_T *sx, __global SUM_T *sy)
{
    const int i = get_global_id(0), j = get_global_id(1), k = get_global_id(2);
    uint sum = 0;
    const size_t c = CELL(i, j, k);
#pragma unroll
    for (int o = -RADIUS; o <= RADIUS; ++o) {
        if ((uint)(j + o) < (uint)NY)
            sum += WS[o + RADIUS] * sx[c + o * NX];
    }
    sy[CELL(i, j, k)] = (SUM_T)sum;
}

inline uint z_sum(__global const SUM_T *sy, int i, int j, int k)
{
    uint sum = 0;
    const size_t c = CELL(i, j, k);
#pragma unroll
    for (int o = -RADIUS; o <= RADIUS; ++o) {
        if ((uint)(k + o) < (uint)NZ)
            sum += WS[o + RADIUS] * sy[c + (size_t)o * NX * NY];
    }
    return sum;
}

/* round(sum / TOTAL * MAX) in integers, (s·MAX + TOTAL/2) // TOTAL. */
inline ATLAS_T quantise(uint sum)
{
#ifdef QUANT_MUL
    return (ATLAS_T)((sum * QUANT_MUL + QUANT_ADD) >> QUANT_SHIFT);
#else
    const QUANT_T s = sum;
    return (ATLAS_T)((s * ATLAS_MAX + (QUANT_T)(TOTAL_WEIGHT / 2)) / (QUANT_T)TOTAL_WEIGHT);
#endif
}

/* z pass, quantised straight into the atlas. */
__kernel void smooth_z_atlas(__global const SUM_T *sy, __global ATLAS_T *atlas)
{
    const int i = get_global_id(0), j = get_global_id(1), k = get_global_id(2);
    atlas[ATLAS_INDEX(i, j, k)] = quantise(z_sum(sy, i, j, k));
}

/* z pass kept as integer sums: a finished snapshot when the smoothing is spread. */
__kernel void smooth_z_sums(__global const SUM_T *sy, __global SNAP_T *sums)
{
    const int i = get_global_id(0), j = get_global_id(1), k = get_global_id(2);
    sums[CELL(i, j, k)] = (SNAP_T)z_sum(sy, i, j, k);
}

/* Spread smoothing: the last two finished snapshots blended, `m + 1` parts of
 * SPREAD toward the newer one, as one integer sum out of TOTAL_WEIGHT * SPREAD. */
inline ulong blend(__global const SNAP_T *older, __global const SNAP_T *newer, size_t c, uint m)
{
    return (ulong)older[c] * (SPREAD - 1 - m) + (ulong)newer[c] * (m + 1);
}

__kernel void blend_atlas(__global const SNAP_T *older, __global const SNAP_T *newer, __global ATLAS_T *atlas, uint m)
{
    const int i = get_global_id(0), j = get_global_id(1), k = get_global_id(2);
    const ulong total = (ulong)TOTAL_WEIGHT * SPREAD;
    atlas[ATLAS_INDEX(i, j, k)] = (ATLAS_T)((blend(older, newer, CELL(i, j, k), m) * ATLAS_MAX + total / 2) / total);
}

__kernel void blend_density(__global const SNAP_T *older, __global const SNAP_T *newer, __global float *density, uint m, float inv_total)
{
    const int i = get_global_id(0), j = get_global_id(1), k = get_global_id(2);
    const size_t c = CELL(i, j, k);
    density[c] = (float)(uint)blend(older, newer, c, m) * inv_total;
}

/* z pass as float density in [0, 1]; only run when someone asks for the density. */
__kernel void smooth_z_density(__global const SUM_T *sy, __global float *density, float inv_total)
{
    const int i = get_global_id(0), j = get_global_id(1), k = get_global_id(2);
    density[CELL(i, j, k)] = (float)z_sum(sy, i, j, k) * inv_total;
}

#if defined LANES && LANES > 1
/* The temporal pass, LANES cells per work-item (SIMD within a register): the
 * sums of LANES neighbouring cells along x sit in one uint, lane l in bits
 * [l·LANE_BITS, (l+1)·LANE_BITS), which on a little-endian device is the
 * SUM_T array's own layout, so the x pass reads it as it reads smooth_t's.
 * Every sum is at most TOTAL_WEIGHT, which fits a lane, and the weights are
 * non-negative, so lanes never carry into each other.  A work-item spreads
 * LANES bits of its bit-plane word into lanes with a few shifts and stores 4
 * bytes (PoCL: half the time of smooth_t at 256³; the x, y and z passes in this
 * form measured slower than per cell, see docs/benchmarks.md "Simulation"). */
#define LANE_BITS (32 / LANES)
#define XW (NX / LANES)                                   /* sum words per row */
#define ROW_WORD(j, k) (((size_t)(k) * NY + (j)) * XW)

/* LANES consecutive bits, one per lane. */
inline uint spread_bits(uint b)
{
#if LANES == 4
    return (b & 1u) | ((b & 2u) << 7) | ((b & 4u) << 14) | ((b & 8u) << 21);
#else
    return (b & 1u) | ((b & 2u) << 15);
#endif
}

__kernel void smooth_t_swar(__global const uint *ring, __global uint *st, uint newest)
{
    const int w = get_global_id(0), j = get_global_id(1), k = get_global_id(2);
    const size_t word = WORD_INDEX(w / (32 / LANES), j, k);
    const uint shift = (w % (32 / LANES)) * LANES;
    uint sum = 0;
#pragma unroll
    for (int tau = 0; tau < FRAMES; ++tau) {
        const uint slot = newest >= (uint)tau ? newest - tau : newest + RING - tau;
        sum += WT[tau] * spread_bits((ring[slot * PLANE_WORDS + word] >> shift) & ((1u << LANES) - 1u));
    }
    st[ROW_WORD(j, k) + w] = sum;
}
#endif
#endif

/* Without smoothing the density is cld itself. */
inline uint cld_bit(__global const uint *cld, int i, int j, int k)
{
    return (cld[WORD_INDEX(i >> 5, j, k)] >> (i & 31)) & 1u;
}

__kernel void atlas_from_bits(__global const uint *cld, __global ATLAS_T *atlas)
{
    const int i = get_global_id(0), j = get_global_id(1), k = get_global_id(2);
    atlas[ATLAS_INDEX(i, j, k)] = cld_bit(cld, i, j, k) ? ATLAS_MAX : 0;
}

__kernel void density_from_bits(__global const uint *cld, __global float *density)
{
    const int i = get_global_id(0), j = get_global_id(1), k = get_global_id(2);
    density[CELL(i, j, k)] = (float)cld_bit(cld, i, j, k);
}
