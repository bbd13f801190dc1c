/* Dobashi, Kaneda, Yamashita, Okita, Nishita 2000: the cloud cellular automaton
 * on bit-planes, 32 cells per work-item.  One tick enqueues, in this order and
 * only for the effects a scene asks for: growth, extinction, supply, wind.
 * Every kernel keeps the padding bits of a row (past NX) at 0.
 * NumPy twin: server/sim_twin.py (growth, extinction, supply, wind).
 */
#include "flatcloud.h"

/* Word of a row, 0 outside the grid. */
#define ROW_WORD(plane, row, w) (((w) >= 0 && (w) < NXW) ? (plane)[(row) + (w)] : 0u)

/* Growth, read at t and written to t+1 (double-buffered):
 *   hum' = hum & ~act,  cld' = cld | act,  act' = ~act & hum & f_act,
 * f_act = OR of act at i±1, j±1, k±1, i±2, j±2, k-2 (not k+2); outside is 0.
 * Writes `tag` to *act_any when any act' bit is set, so the host can tell
 * when the automaton has reached its fixed point.
 */
__kernel void growth(__global const uint *hum, __global const uint *act, __global const uint *cld,
                     __global uint *hum_out, __global uint *act_out, __global uint *cld_out,
                     __global int *act_any, int tag)
{
    const int w = get_global_id(0), j = get_global_id(1), k = get_global_id(2);
    const size_t idx = WORD_INDEX(w, j, k);
    const size_t row = idx - w;
    const uint a = act[idx];
    const uint lo = ROW_WORD(act, row, w - 1);   /* cells 32w-32 .. 32w-1 */
    const uint hi = ROW_WORD(act, row, w + 1);   /* cells 32w+32 .. 32w+63 */
    /* bit b of (a << 1 | lo >> 31) is act at i-1, and so on */
    uint f = (a << 1) | (lo >> 31);
    f |= (a >> 1) | (hi << 31);
    f |= (a << 2) | (lo >> 30);
    f |= (a >> 2) | (hi << 30);
    const size_t sy = NXW, sz = (size_t)NXW * NY;
    if (j >= 1) f |= act[idx - sy];
    if (j + 1 < NY) f |= act[idx + sy];
    if (j >= 2) f |= act[idx - 2 * sy];
    if (j + 2 < NY) f |= act[idx + 2 * sy];
    if (k >= 1) f |= act[idx - sz];
    if (k + 1 < NZ) f |= act[idx + sz];
    if (k >= 2) f |= act[idx - 2 * sz];
    const uint h = hum[idx];
    const uint a_next = ~a & h & f;
    hum_out[idx] = h & ~a;
    act_out[idx] = a_next;
    cld_out[idx] = cld[idx] | a;
    if (a_next)
        *act_any = tag;
}

/* Extinction: cld' = cld & (rnd >= p_ext), drawn only where cld is set (elsewhere
 * the outcome does not depend on the draw).  In place.
 */
__kernel void extinction(__global uint *cld, __global const uint *thr_ext, uint k1, uint k2)
{
    const int w = get_global_id(0), j = get_global_id(1), k = get_global_id(2);
    const size_t idx = WORD_INDEX(w, j, k);
    const uint base = CELL_INDEX(32 * w, j, k);
    uint c = cld[idx];
    for (uint todo = c; todo; todo &= todo - 1) {
        const uint b = lowest_bit(todo);
        if (cell_draw(k1, k2, base + b) < thr_ext[base + b])
            c &= ~(1u << b);
    }
    cld[idx] = c;
}

/* Supply, one variable at a time: v' = v | hit, each cell hit with its
 * probability p, v being hum or act with its own stream.  Skip-sampled a word
 * (32 cells) at a time: the word's own draw (keys wk1, wk2, counter = word
 * index) fires with q = 1 - prod(1 - p) over its cells (thr_word); only a
 * fired word draws its cells in order (keys k1, k2, counter = cell index),
 * each against thr_first (the chance given that some cell from it on fires)
 * until the first hit, then against thr: all 32 draws at once as vectors,
 * the order resolved on bit masks.  Where p is small almost every word
 * costs one draw.  The host launches it only over the bounding box of words
 * whose p > 0.  Tables: supply_tables in server/sim_twin.py.
 */
/* The 16 draws of cells c (one uint16 vector), and the bit mask of those below thr. */
inline uint16 draws16(uint16 c, uint k1, uint k2)
{
    uint16 x = c ^ k1;
    x ^= x >> 16; x *= 0x7feb352dU; x ^= x >> 15; x *= 0x846ca68bU; x ^= x >> 16;
    x ^= k2;
    x ^= x >> 16; x *= 0x7feb352dU; x ^= x >> 15; x *= 0x846ca68bU; x ^= x >> 16;
    return x >> DRAW_SHIFT;
}

inline uint mask16(uint16 d, __global const uint *thr)
{
    const uint16 lane = (uint16)(1u, 2u, 4u, 8u, 16u, 32u, 64u, 128u, 256u, 512u, 1024u, 2048u, 4096u, 8192u, 16384u, 32768u);
    const uint16 m = select((uint16)0u, lane, d < vload16(0, thr));
    const uint8 m8 = m.lo | m.hi;
    const uint4 m4 = m8.lo | m8.hi;
    const uint2 m2 = m4.lo | m4.hi;
    return m2.lo | m2.hi;
}

__kernel void supply(__global uint *plane, __global const uint *thr_word, __global const uint *thr_first, __global const uint *thr,
                     uint k1, uint k2, uint wk1, uint wk2)
{
    const int w = get_global_id(0), j = get_global_id(1), k = get_global_id(2);
    const size_t idx = WORD_INDEX(w, j, k);
    if (cell_draw(wk1, wk2, (uint)idx) >= thr_word[idx])
        return;
    const uint base = CELL_INDEX(32 * w, j, k);
    const int n = min(32, NX - 32 * w);
    uint first, later;                 /* cells below their first-hit and their plain threshold */
    if (n == 32) {
        const uint16 iota = (uint16)(0u, 1u, 2u, 3u, 4u, 5u, 6u, 7u, 8u, 9u, 10u, 11u, 12u, 13u, 14u, 15u);
        const uint16 d0 = draws16(iota + base, k1, k2), d1 = draws16(iota + (base + 16), k1, k2);
        first = mask16(d0, thr_first + base) | mask16(d1, thr_first + base + 16) << 16;
        later = mask16(d0, thr + base) | mask16(d1, thr + base + 16) << 16;
    } else {
        first = later = 0;
        for (int b = 0; b < n; ++b) {
            const uint d = cell_draw(k1, k2, base + b);
            first |= (uint)(d < thr_first[base + b]) << b;
            later |= (uint)(d < thr[base + b]) << b;
        }
    }
    /* in order: cells miss until the first one below its first-hit threshold, then each fires below its own */
    if (first) {
        const uint f = lowest_bit(first);
        const uint after = f == 31 ? 0u : ~0u << (f + 1);
        plane[idx] |= (1u << f) | (later & after);
    }
}

/* Bit-plane shifted by s cells toward +x (s may be negative); 0 enters from outside. */
inline uint shifted_word(__global const uint *plane, size_t row, int w, int q, uint r)
{
    const uint cur = ROW_WORD(plane, row, w - q);
    if (r == 0)
        return cur;
    return (cur << r) | (ROW_WORD(plane, row, w - q - 1) >> (32u - r));
}

/* Wind: every variable of layer k moves shifts[k] cells along +x. */
__kernel void wind(__global const uint *hum, __global const uint *act, __global const uint *cld,
                   __global uint *hum_out, __global uint *act_out, __global uint *cld_out,
                   __global const int *shifts)
{
    const int w = get_global_id(0), j = get_global_id(1), k = get_global_id(2);
    const size_t idx = WORD_INDEX(w, j, k);
    const size_t row = idx - w;
    const int s = shifts[k];
    const int q = s >> 5;            /* floor(s / 32), arithmetic shift */
    const uint r = (uint)s & 31u;    /* s - 32 q */
    const uint keep = (w == NXW - 1) ? LAST_MASK : 0xffffffffu;
    hum_out[idx] = shifted_word(hum, row, w, q, r) & keep;
    act_out[idx] = shifted_word(act, row, w, q, r) & keep;
    cld_out[idx] = shifted_word(cld, row, w, q, r) & keep;
}
