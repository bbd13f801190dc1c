/* Dobashi, Kaneda, Yamashita, Okita, Nishita 2000: the cloud cellular automaton
 * on bit-planes, 32 cells per work-item.  One tick enqueues, in this order and
 * only for the effects a scene asks for: growth, extinction, supply, wind.
 * Every kernel keeps the padding bits of a row (past NX) at 0.
 * NumPy twin: server/sim/twin.py (growth, extinction, supply, wind).
 */
#include "flatcloud.h"

/* Word of a row, 0 outside the grid. */
#define ROW_WORD(plane, row, w) (((w) >= 0 && (w) < NXW) ? (plane)[(row) + (w)] : 0u)

/* The growth rule's f_act for the 32 cells of word `idx` (row j, layer k): bit b is set when cell 32w+b has an act
 * neighbour, two cells either way along x and y, one above, two below.  lo and hi are the row's neighbouring words.
 * Bit b of (a << 1 | lo >> 31) is act at i-1, and so on. */
inline uint act_neighbours(__global const uint *act, uint a, uint lo, uint hi, size_t idx, int j, int k)
{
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
    return f;
}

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
    const uint f = act_neighbours(act, a, lo, hi, idx, j, k);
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
 * whose p > 0.  Tables: supply_tables in server/sim/twin.py.
 */
/* Two forms of the same draws (the host picks one at build time, server/sim/automaton.py):
 *   vector (the default): a word's 32 draws as two uint16 vectors, compared and
 *     reduced to bit masks at once;
 *   SCALAR_DRAWS: a cell at a time in loops the compiler must not vectorise
 *     (FLATCLOUD_DRAWS=scalar, or chosen when the vector build crashed its
 *     compiler: LLVM 14's x86 back end was reported to abort on the uint16
 *     compares and reductions on AVX-512, see docs/devices.md).
 * Same draws, same outcome, bit for bit. */
#ifdef SCALAR_DRAWS
#define NO_VECTORISE _Pragma("clang loop vectorize(disable) interleave(disable) unroll(disable)")

/* Supply of one word v in order: cells miss until the first one (of n) below
 * its first-hit threshold first[b], then each after it fires below its own thr[b]. */
inline uint supply_word(uint v, uint base, int n, __global const uint *first, __global const uint *thr, uint k1, uint k2)
{
    int b = 0;
    NO_VECTORISE
    for (; b < n; ++b)
        if (cell_draw(k1, k2, base + b) < first[b])
            break;
    if (b == n)
        return v;
    v |= 1u << b;
    NO_VECTORISE
    for (++b; b < n; ++b)
        if (cell_draw(k1, k2, base + b) < thr[b])
            v |= 1u << b;
    return v;
}
#else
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

#endif

__kernel void supply(__global uint *plane, __global const uint *thr_word, __global const uint *thr_first, __global const uint *thr,
                     uint k1, uint k2, uint wk1, uint wk2)
{
    const int w = get_global_id(0), j = get_global_id(1), k = get_global_id(2);
    const size_t idx = WORD_INDEX(w, j, k);
    if (cell_draw(wk1, wk2, (uint)idx) >= thr_word[idx])
        return;
    const uint base = CELL_INDEX(32 * w, j, k);
    const int n = min(32, NX - 32 * w);
#ifdef SCALAR_DRAWS
    const uint v = plane[idx], s = supply_word(v, base, n, thr_first + base, thr + base, k1, k2);
    if (s != v)
        plane[idx] = s;
#else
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
#endif
}

#ifndef SCALAR_DRAWS
/* The bit mask of the 16 draws d below t. */
inline uint maskbelow16(uint16 d, uint16 t)
{
    const uint16 lane = (uint16)(1u, 2u, 4u, 8u, 16u, 32u, 64u, 128u, 256u, 512u, 1024u, 2048u, 4096u, 8192u, 16384u, 32768u);
    const uint16 m = select((uint16)0u, lane, d < t);
    const uint8 m8 = m.lo | m.hi;
    const uint4 m4 = m8.lo | m8.hi;
    const uint2 m2 = m4.lo | m4.hi;
    return m2.lo | m2.hi;
}
#endif

/* The same supply with its thresholds as per-word profiles (SUPPLY_PROFILES,
 * FLATCLOUD_SUPPLY=profiles, the default): words[idx] = (q's threshold,
 * profile s); profile s holds the word's 32 first-hit thresholds then its 32
 * cell thresholds (0 past NX).  Background words share a profile, so a fired
 * word reads one 256-byte row, which the cache mostly holds, instead of two
 * full-grid tables; its four vector loads are cheaper than the per-candidate
 * loads and redrawn hashes of the per-cell layout.  Same draws, same outcome.
 * Tables: supply_profiles in server/sim/twin.py.
 */
inline uint supplied_profiles(uint v, size_t idx, uint base, __global const uint2 *words,
                              __global const uint *profiles, uint k1, uint k2, uint wk1, uint wk2)
{
    const uint2 ws = words[idx];
    if (ws.x == 0 || cell_draw(wk1, wk2, (uint)idx) >= ws.x)
        return v;
    __global const uint *prof = profiles + (size_t)ws.y * 64;
#ifdef SCALAR_DRAWS
    return supply_word(v, base, 32, prof, prof + 32, k1, k2);   /* cells past NX: threshold 0, never below */
#else
    const uint16 iota = (uint16)(0u, 1u, 2u, 3u, 4u, 5u, 6u, 7u, 8u, 9u, 10u, 11u, 12u, 13u, 14u, 15u);
    const uint16 d0 = draws16(iota + base, k1, k2), d1 = draws16(iota + (base + 16), k1, k2);
    const uint first = mask16(d0, prof) | mask16(d1, prof + 16) << 16;   /* cells past NX: threshold 0, never below */
    if (!first)
        return v;
    const uint later = mask16(d0, prof + 32) | mask16(d1, prof + 48) << 16;
    const uint f = lowest_bit(first);
    return v | (1u << f) | (later & (f == 31 ? 0u : ~0u << (f + 1)));   /* in order: the first hit, then each below its own */
#endif
}

/* Supply of one variable in place, its thresholds as profiles (the separate kernel of FLATCLOUD_SUPPLY=profiles). */
__kernel void supply_profiles(__global uint *plane, __global const uint2 *words, __global const uint *profiles,
                              uint k1, uint k2, uint wk1, uint wk2)
{
    const int w = get_global_id(0), j = get_global_id(1), k = get_global_id(2);
    const size_t idx = WORD_INDEX(w, j, k);
    const uint v = plane[idx];
    const uint s = supplied_profiles(v, idx, CELL_INDEX(32 * w, j, k), words, profiles, k1, k2, wk1, wk2);
    if (s != v)
        plane[idx] = s;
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

/* The whole transition of a row in one pass (FLATCLOUD_AUTOMATON=fused, the default):
 * growth, extinction, supply and wind as the separate kernels above compute
 * them, with the same draws, but each plane read once and written once per
 * tick.  One work-item per row (j, k): it walks the row's words in order,
 * computes the post-supply words of each source word once (growth reads act
 * of the neighbouring words and rows, which the cache holds) and shifts them
 * by the layer's wind as it writes the row to the spare planes.  Built with
 * the effects the scene asks for as defines (FUSE_GROWTH, FUSE_EXTINCTION,
 * FUSE_SUPPLY_HUM, FUSE_SUPPLY_ACT, FUSE_WIND), so an effect that is off costs
 * nothing, not even an argument.  With FUSED_WORD (FLATCLOUD_AUTOMATON=words)
 * the same kernel runs a work-item per word instead, without wind (the host
 * then runs the wind kernel after it).
 */
#ifdef FUSED

/* Cells of word idx below thr (32 cells from base; n valid), as a bit mask. */
inline uint below32(uint base, int n, __global const uint *thr, uint k1, uint k2)
{
#ifndef SCALAR_DRAWS
    if (n == 32) {
        const uint16 iota = (uint16)(0u, 1u, 2u, 3u, 4u, 5u, 6u, 7u, 8u, 9u, 10u, 11u, 12u, 13u, 14u, 15u);
        return mask16(draws16(iota + base, k1, k2), thr + base) | mask16(draws16(iota + (base + 16), k1, k2), thr + base + 16) << 16;
    }
#endif
    uint m = 0;
#ifdef SCALAR_DRAWS
    NO_VECTORISE
#endif
    for (int b = 0; b < n; ++b)
        m |= (uint)(cell_draw(k1, k2, base + b) < thr[base + b]) << b;
    return m;
}

/* Supply of one word v: the same draws and outcome as the supply kernel, fewer threshold loads.
 * The 32 cell draws are computed at once (no loads); the first hit is the
 * lowest cell below its first-hit threshold, found in order (loads until it);
 * after it, only cells whose draw is below the word's largest threshold
 * (thr_max, one per word) can fire, and only those load their own.  Where p
 * is small that is a handful of loads a fired word instead of 64.
 */
inline uint supplied(uint v, size_t idx, uint base, int n, __global const uint *thr_word, __global const uint *thr_max,
                     __global const uint *thr_first, __global const uint *thr, uint k1, uint k2, uint wk1, uint wk2)
{
    const uint tw = thr_word[idx];
    if (tw == 0 || cell_draw(wk1, wk2, (uint)idx) >= tw)
        return v;
#ifdef SCALAR_DRAWS
    return supply_word(v, base, n, thr_first + base, thr + base, k1, k2);
#else
    const uint16 iota = (uint16)(0u, 1u, 2u, 3u, 4u, 5u, 6u, 7u, 8u, 9u, 10u, 11u, 12u, 13u, 14u, 15u);
    const uint16 d0 = draws16(iota + base, k1, k2), d1 = draws16(iota + (base + 16), k1, k2);
    const uint valid = n == 32 ? ~0u : (1u << n) - 1u;
    uint first = 0;
    if (n == 32) {
        first = mask16(d0, thr_first + base) | mask16(d1, thr_first + base + 16) << 16;
    } else {                         /* a row's last word: no vector load past its cells */
        for (int b = 0; b < n; ++b)
            first |= (uint)(cell_draw(k1, k2, base + b) < thr_first[base + b]) << b;
    }
    if (!first)
        return v;
    const uint f = lowest_bit(first);
    const uint16 mx = (uint16)thr_max[idx];
    uint cand = (maskbelow16(d0, mx) | maskbelow16(d1, mx) << 16) & valid & (f == 31 ? 0u : ~0u << (f + 1));
    v |= 1u << f;
    for (; cand; cand &= cand - 1) {
        const uint c = lowest_bit(cand);
        if (cell_draw(k1, k2, base + c) < thr[base + c])
            v |= 1u << c;
    }
    return v;
#endif
}

#ifdef SUPPLY_PROFILES
#define SUPPLY_ARGS(p) __global const uint2 *p##w_thr, __global const uint *p##p_thr, uint p##k1, uint p##k2, uint p##wk1, uint p##wk2
#define SUPPLIED(v, p) supplied_profiles(v, idx, base, p##w_thr, p##p_thr, p##k1, p##k2, p##wk1, p##wk2)
#else
#define SUPPLY_ARGS(p) __global const uint *p##w_thr, __global const uint *p##m_thr, __global const uint *p##f_thr, __global const uint *p##_thr, uint p##k1, uint p##k2, uint p##wk1, uint p##wk2
#define SUPPLIED(v, p) supplied(v, idx, base, n, p##w_thr, p##m_thr, p##f_thr, p##_thr, p##k1, p##k2, p##wk1, p##wk2)
#endif

__kernel void fused(__global const uint *hum, __global const uint *act, __global const uint *cld,
                    __global uint *hum_out, __global uint *act_out, __global uint *cld_out
#ifdef FUSE_GROWTH
                    , __global int *act_any, int tag, int grow
#endif
#ifdef FUSE_EXTINCTION
                    , __global const uint *thr_ext, uint ek1, uint ek2
#endif
#ifdef FUSE_SUPPLY_HUM
                    , SUPPLY_ARGS(h)
#endif
#ifdef FUSE_SUPPLY_ACT
                    , SUPPLY_ARGS(a)
#endif
#ifdef FUSE_WIND
                    , __global const int *shifts
#endif
                    )
{
#ifdef FUSED_WORD                    /* a work-item per word (w, j, k), no wind: no loop for PoCL to keep scalar */
    const int w0 = get_global_id(0), j = get_global_id(1), k = get_global_id(2);
#else                                /* a work-item per row (j, k) */
    const int j = get_global_id(0), k = get_global_id(1);
#endif
    const size_t row = WORD_INDEX(0, j, k);
#ifdef FUSE_WIND
    const int s = shifts[k];
    const int q = s >> 5;            /* floor(s / 32) */
    const uint r = (uint)s & 31u;
#else
    const int q = 0;
    const uint r = 0;
#endif
#ifdef FUSE_GROWTH
    int any = 0;
#endif
    uint ph = 0, pa = 0, pc = 0;     /* post-supply words of source word w - q - 1 */
#ifdef FUSED_WORD
    for (int w = w0; w == w0; ++w) {
#else
    for (int w = -1; w < NXW; ++w) {
#endif
        const int src = w - q;       /* source word of output word w (w = -1: only primes ph, pa, pc) */
        uint h = 0, a = 0, c = 0;
        if (src >= 0 && src < NXW) {
            const size_t idx = row + src;
            const uint base = CELL_INDEX(32 * src, j, k);
            const int n = min(32, NX - 32 * src);
            h = hum[idx]; a = act[idx]; c = cld[idx];
#ifdef FUSE_GROWTH
            if (grow) {
                const uint lo = ROW_WORD(act, row, src - 1), hi = ROW_WORD(act, row, src + 1);
                const uint f = act_neighbours(act, a, lo, hi, idx, j, k);
                const uint a_next = ~a & h & f;
                h &= ~a;
                c |= a;
                a = a_next;
                any |= a_next != 0;
            }
#endif
#ifdef FUSE_EXTINCTION
            if (c) {
                if (popcount(c) > 6) {
                    c &= ~below32(base, n, thr_ext, ek1, ek2);
                } else {
                    for (uint todo = c; todo; todo &= todo - 1) {
                        const uint b = lowest_bit(todo);
                        if (cell_draw(ek1, ek2, base + b) < thr_ext[base + b])
                            c &= ~(1u << b);
                    }
                }
            }
#endif
#ifdef FUSE_SUPPLY_HUM
            h = SUPPLIED(h, h);
#endif
#ifdef FUSE_SUPPLY_ACT
            a = SUPPLIED(a, a);
#endif
        }
        if (w >= 0) {
            const uint keep = (w == NXW - 1) ? LAST_MASK : 0xffffffffu;
            const size_t out = row + w;
            if (r == 0) {
                hum_out[out] = h & keep; act_out[out] = a & keep; cld_out[out] = c & keep;
            } else {
                hum_out[out] = ((h << r) | (ph >> (32u - r))) & keep;
                act_out[out] = ((a << r) | (pa >> (32u - r))) & keep;
                cld_out[out] = ((c << r) | (pc >> (32u - r))) & keep;
            }
        }
        ph = h; pa = a; pc = c;
    }
#ifdef FUSE_GROWTH
    if (any)
        *act_any = tag;
#endif
}
#endif
