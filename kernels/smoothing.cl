/* Continuous density from the cld bits: an integer-weighted space-time average
 * (separable: temporal, then x, y and z), quantised into the flat 3D
 * texture atlas.  NumPy twin: server/reference.py (smoothing_sums, quantise,
 * density_from_sums).
 *
 * Host defines, besides the grid (flatcloud.h):
 *   RADIUS, FRAMES        window: 2*RADIUS+1 cells per axis, FRAMES ticks
 *   WS_INIT, WT_INIT      integer weights, spatial and temporal (newest first)
 *   TOTAL_WEIGHT          product of the weight sums, < 2^32
 *   SUM_T                 ushort when TOTAL_WEIGHT fits 16 bits, else uint
 *   ATLAS_T, ATLAS_MAX    uchar/255 or ushort/65535
 *   COLS                  atlas tile columns: slice k at column k % COLS, row k / COLS
 */
#include "flatcloud.h"

#define CELL(i, j, k) (((size_t)(k) * NY + (j)) * NX + (i))
#define ATLAS_INDEX(i, j, k) ((((size_t)((k) / COLS) * NY + (j)) * (COLS * NX)) + ((k) % COLS) * NX + (i))

#ifdef RADIUS
__constant uint WS[2 * RADIUS + 1] = WS_INIT;
__constant uint WT[FRAMES] = WT_INIT;

/* Temporal pass: weighted count of cld over the ring of the last FRAMES
 * bit-planes.  `newest` is the ring slot of the current tick; older ticks sit
 * at decreasing slots (mod FRAMES). */
__kernel void smooth_t(__global const uint *ring, __global SUM_T *st, uint newest)
{
    const int i = get_global_id(0), j = get_global_id(1), k = get_global_id(2);
    const size_t word = WORD_INDEX(i >> 5, j, k);
    const uint bit = i & 31u;
    uint sum = 0;
#pragma unroll
    for (int tau = 0; tau < FRAMES; ++tau) {
        const uint slot = newest >= (uint)tau ? newest - tau : newest + FRAMES - tau;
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

/* z pass, quantised straight into the atlas: round(sum / TOTAL * MAX) in integers. */
__kernel void smooth_z_atlas(__global const SUM_T *sy, __global ATLAS_T *atlas)
{
    const int i = get_global_id(0), j = get_global_id(1), k = get_global_id(2);
    const ulong s = z_sum(sy, i, j, k);
    atlas[ATLAS_INDEX(i, j, k)] = (ATLAS_T)((s * ATLAS_MAX + TOTAL_WEIGHT / 2) / TOTAL_WEIGHT);
}

/* z pass as float density in [0, 1]; only run when someone asks for the density. */
__kernel void smooth_z_density(__global const SUM_T *sy, __global float *density, float inv_total)
{
    const int i = get_global_id(0), j = get_global_id(1), k = get_global_id(2);
    density[CELL(i, j, k)] = (float)z_sum(sy, i, j, k) * inv_total;
}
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
