/* Shared by every flatcloud OpenCL program.
 *
 * The host defines the grid at build time:
 *   NX, NY, NZ   grid size in cells (x, y horizontal, z up)
 *   NXW          32-bit words per row of a bit-plane, ceil(NX / 32)
 *   LAST_MASK    valid bits of the last word of a row (padding bits stay 0)
 * Bit-plane layout: word (w, j, k) at ((k * NY + j) * NXW + w); bit b of that
 * word is cell i = 32 w + b.
 */
#ifndef FLATCLOUD_H
#define FLATCLOUD_H

#define WORD_INDEX(w, j, k) (((size_t)(k) * NY + (j)) * NXW + (w))
#define CELL_INDEX(i, j, k) ((uint)(((k) * NY + (j)) * NX + (i)))
#define PLANE_WORDS ((size_t)NXW * NY * NZ)

/* Random draws keep the top 24 bits; thresholds are round(p * 2^24) (server/sim/scene.py). */
#define DRAW_SHIFT 8

/* Chris Wellons' lowbias32; mirrored by server/sim/rng.py. */
inline uint lowbias32(uint x)
{
    x ^= x >> 16;
    x *= 0x7feb352dU;
    x ^= x >> 15;
    x *= 0x846ca68bU;
    x ^= x >> 16;
    return x;
}

/* Counter-based draw of one cell for the stream keyed (k1, k2) = f(seed, tick, purpose). */
inline uint cell_draw(uint k1, uint k2, uint cell)
{
    return lowbias32(lowbias32(cell ^ k1) ^ k2) >> DRAW_SHIFT;
}

/* Index of the lowest set bit (OpenCL 1.2 has clz but no ctz). */
inline uint lowest_bit(uint x)
{
    return 31u - clz(x & (0u - x));
}

#endif
