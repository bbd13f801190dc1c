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

/* Supply, one variable at a time: v' = v | (rnd < p), v being hum or act with
 * its own stream.  supply_draw runs per cell (vectorises well on CPUs) and
 * writes a byte per cell; supply_apply ORs 32 of them into a word.  The host
 * launches both only over the bounding box of cells whose p > 0.
 *
 * The draw reads its threshold compactly, 2 bytes a cell: thr_hi =
 * min(thr >> 8, 0xffff).  The 16 high bits of the draw decide unless they
 * equal thr_hi (once in 65536 draws): then the byte says "tie" and
 * supply_apply draws that cell again against the full threshold, so the
 * outcome is exactly rnd < thr, the same draw as ever.
 */
#define SUPPLY_HIT 1u
#define SUPPLY_TIE 2u

__kernel void supply_draw(__global const ushort *thr_hi, __global uchar *hits, uint k1, uint k2)
{
    const int i = get_global_id(0), j = get_global_id(1), k = get_global_id(2);
    const uint c = CELL_INDEX(i, j, k);
    const uint dh = cell_draw(k1, k2, c) >> 8, hi = thr_hi[c];
    hits[c] = (uchar)((dh < hi ? SUPPLY_HIT : 0u) | (dh == hi ? SUPPLY_TIE : 0u));
}

__kernel void supply_apply(__global uint *plane, __global const uchar *hits, __global const uint *thr, uint k1, uint k2)
{
    const int w = get_global_id(0), j = get_global_id(1), k = get_global_id(2);
    const uint base = CELL_INDEX(32 * w, j, k);
    __global const uchar *h = hits + base;
    const int n = min(32, NX - 32 * w);
    uint bits = 0, ties = 0;
    for (int b = 0; b < n; ++b) {
        bits |= (h[b] & SUPPLY_HIT) << b;
        ties |= (uint)(h[b] >> 1) << b;
    }
    for (; ties; ties &= ties - 1) {
        const uint b = lowest_bit(ties);
        if (cell_draw(k1, k2, base + b) < thr[base + b])
            bits |= 1u << b;
    }
    plane[WORD_INDEX(w, j, k)] |= bits;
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
