// The integer smoothing on a viewer's GPU: cld bit-planes to the atlas, bit for
// bit as the server's kernels/cl/smoothing.cl computes it.  NumPy twin (the
// contract): proto/smoothing.py (smoothing_sums, quantise, SmoothingHistory).
// Host: client/gl_smoothing.py.  Integer arithmetic only; one compute program
// per pass, chosen by a PASS_* define:
//   PASS_T         ring of cld planes -> temporal sums          (smooth_t)
//   PASS_X/Y       sums -> sums, (2 RADIUS + 1) taps along x/y   (smooth_x/y)
//   PASS_Z_ATLAS   z taps, quantised into the atlas              (smooth_z_atlas)
//   PASS_Z_SUMS    z taps kept as sums: a finished spread snapshot (smooth_z_sums)
//   PASS_BLEND     two snapshots blended, quantised              (blend_atlas)
//   PASS_BITS      no smoothing: the atlas is cld · MAX          (atlas_from_bits)
//   PASS_QUANTISE  quantise() over (sum, total) pairs: the exactness tests
//
// Host defines: NX NY NZ NXW (words per row) COLS (atlas tile columns),
// ATLAS_MAX (255u or 65535u), ATLAS_FORMAT (r8ui or r16ui); with smoothing
// RADIUS FRAMES RING WS WT (uint[](...) initialisers, newest tick first) and
// TOTAL (uint, the sum of all weights, < 2^32; times SPREAD when blending).
//
// Sums are uint: every partial sum is at most TOTAL < 2^32 (the scene format
// refuses more), so only the quantisation (sum · MAX + TOTAL / 2) / TOTAL
// needs more than 32 bits; quantise() does it exactly in 32-bit pieces.
#if defined COMPUTE_SHADER
layout(local_size_x = 8, local_size_y = 8, local_size_z = 1) in;

#define CELL(i, j, k) ((uint(k) * uint(NY) + uint(j)) * uint(NX) + uint(i))

// Atlas texel of cell (i, j, k): slice k is the tile at column k % COLS, row k / COLS
ivec2 atlas_texel(ivec3 v)
{
    return ivec2((v.z % COLS) * NX + v.x, (v.z / COLS) * NY + v.y);
}

// a · b as the 64-bit (hi, lo), from 16-bit pieces in plain 32-bit arithmetic.
// Not umulExtended: Mesa's llvmpipe (LLVM 15) aborts with "Cannot emit physreg
// copy instruction" compiling umulExtended by the constant 1 (TOTAL = 1:
// radius 0, frames 1) on AVX-512 hosts; uaddCarry/usubBorrow are avoided too.
void mul_wide(uint a, uint b, out uint hi, out uint lo)
{
    uint a0 = a & 0xffffu, a1 = a >> 16, b0 = b & 0xffffu, b1 = b >> 16;
    uint p00 = a0 * b0, p01 = a0 * b1, p10 = a1 * b0;
    uint mid = (p00 >> 16) + (p01 & 0xffffu) + (p10 & 0xffffu);      // < 3 · 2^16
    lo = (mid << 16) | (p00 & 0xffffu);
    hi = a1 * b1 + (p01 >> 16) + (p10 >> 16) + (mid >> 16);
}

// (s · ATLAS_MAX + total / 2) / total, exactly, for s <= total < 2^32.
// The 48-bit numerator n is held as (hi, lo).  When it fits 32 bits the uint
// division is exact; otherwise a float estimate of the quotient (<= ATLAS_MAX
// < 2^16, so its error is far below 1 and it is off by at most one) is
// corrected by comparing q · total with n in exact 64-bit pieces.
uint quantise(uint s, uint total)
{
    uint hi, lo;
    mul_wide(s, ATLAS_MAX, hi, lo);
    uint n_lo = lo + (total >> 1);
    hi += uint(n_lo < lo);                          // the carry
    lo = n_lo;
    if (hi == 0u)
        return lo / total;
    uint q = uint(max((float(hi) * 4294967296.0 + float(lo)) / float(total), 0.0));
    for (int pass = 0; pass < 2; ++pass) {
        uint phi, plo;
        mul_wide(q, total, phi, plo);
        if (phi > hi || (phi == hi && plo > lo)) {
            q -= 1u;                                // q · total > n: one too many
        } else {
            uint rlo = lo - plo;
            uint rhi = hi - phi - uint(lo < plo);   // n - q · total, with the borrow
            if (rhi != 0u || rlo >= total)
                q += 1u;                            // remainder >= total: one too few
        }
    }
    return q;
}

#if defined PASS_QUANTISE
layout(std430, binding = 0) readonly buffer Pairs { uvec2 pairs[]; };   // (sum, total)
layout(std430, binding = 1) writeonly buffer Quotients { uint quotients[]; };
uniform uint u_count;
void main()
{
    uint n = gl_GlobalInvocationID.y * (gl_NumWorkGroups.x * gl_WorkGroupSize.x) + gl_GlobalInvocationID.x;
    if (n < u_count)
        quotients[n] = quantise(pairs[n].x, pairs[n].y);
}
#else

// every other pass covers the grid: one invocation per cell
#define CELL_OR_RETURN                                                   \
    const ivec3 v = ivec3(gl_GlobalInvocationID);                        \
    if (v.x >= NX || v.y >= NY || v.z >= NZ)                             \
        return;

#if defined PASS_T || defined PASS_BITS
layout(std430, binding = 0) readonly buffer Ring { uint ring[]; };       // RING planes of NZ·NY·NXW words
uint cld_bit(uint slot, ivec3 v)
{
    uint word = ring[slot * uint(NZ * NY * NXW) + (uint(v.z) * uint(NY) + uint(v.y)) * uint(NXW) + uint(v.x >> 5)];
    return (word >> uint(v.x & 31)) & 1u;
}
#endif

#if defined PASS_Z_ATLAS || defined PASS_BLEND || defined PASS_BITS
// The integer atlas (what the hash covers), the float density the renderer
// samples (LUT[q] = float32(q) / float32(MAX), exactly the renderer's upload),
// and one changed flag per slice.
layout(ATLAS_FORMAT, binding = 0) uniform uimage2D u_atlas;
layout(r32f, binding = 1) writeonly uniform image2D u_density;
layout(std430, binding = 2) buffer Changed { uint changed[]; };
layout(std430, binding = 3) readonly buffer Lut { float lut[]; };
uniform bool u_force;       // write every texel (after a restart: the density target's old contents are unknown)
void store(ivec3 v, uint q)
{
    ivec2 p = atlas_texel(v);
    if (u_force || imageLoad(u_atlas, p).r != q) {
        imageStore(u_atlas, p, uvec4(q));
        imageStore(u_density, p, vec4(lut[q]));
        changed[v.z] = 1u;
    }
}
#endif

#if defined PASS_BITS
void main()
{
    CELL_OR_RETURN
    store(v, cld_bit(0u, v) * ATLAS_MAX);
}
#endif

#if defined RADIUS
const uint WS_[2 * RADIUS + 1] = WS;
const uint WT_[FRAMES] = WT;
#endif

#if defined PASS_T
layout(std430, binding = 1) writeonly buffer Out { uint st[]; };
uniform uint u_newest;      // ring slot of the snapshot's tick; older ticks at lower slots (mod RING)
void main()
{
    CELL_OR_RETURN
    uint sum = 0u;
    for (int tau = 0; tau < FRAMES; ++tau) {
        uint slot = u_newest >= uint(tau) ? u_newest - uint(tau) : u_newest + uint(RING - tau);
        sum += WT_[tau] * cld_bit(slot, v);
    }
    st[CELL(v.x, v.y, v.z)] = sum;
}
#endif

#if defined PASS_X || defined PASS_Y || defined PASS_Z_ATLAS || defined PASS_Z_SUMS
layout(std430, binding = 4) readonly buffer In { uint src[]; };
#endif

#if defined PASS_X || defined PASS_Y || defined PASS_Z_SUMS
layout(std430, binding = 1) writeonly buffer Out { uint dst[]; };
#endif

#if defined PASS_X
void main()
{
    CELL_OR_RETURN
    uint c = CELL(v.x, v.y, v.z), sum = 0u;
    for (int o = -RADIUS; o <= RADIUS; ++o)
        if (uint(v.x + o) < uint(NX))
            sum += WS_[o + RADIUS] * src[uint(int(c) + o)];
    dst[c] = sum;
}
#endif

#if defined PASS_Y
void main()
{
    CELL_OR_RETURN
    uint c = CELL(v.x, v.y, v.z), sum = 0u;
    for (int o = -RADIUS; o <= RADIUS; ++o)
        if (uint(v.y + o) < uint(NY))
            sum += WS_[o + RADIUS] * src[uint(int(c) + o * NX)];
    dst[c] = sum;
}
#endif

#if defined PASS_Z_ATLAS || defined PASS_Z_SUMS
uint z_sum(ivec3 v)
{
    uint c = CELL(v.x, v.y, v.z), sum = 0u;
    for (int o = -RADIUS; o <= RADIUS; ++o)
        if (uint(v.z + o) < uint(NZ))
            sum += WS_[o + RADIUS] * src[uint(int(c) + o * NX * NY)];
    return sum;
}
#endif

#if defined PASS_Z_ATLAS
void main()
{
    CELL_OR_RETURN
    store(v, quantise(z_sum(v), TOTAL));
}
#endif

#if defined PASS_Z_SUMS
void main()
{
    CELL_OR_RETURN
    dst[CELL(v.x, v.y, v.z)] = z_sum(v);
}
#endif

#if defined PASS_BLEND
// m + 1 parts of SPREAD toward the newer snapshot, out of TOTAL (= weights · SPREAD)
layout(std430, binding = 4) readonly buffer Older { uint older[]; };
layout(std430, binding = 5) readonly buffer Newer { uint newer[]; };
uniform uint u_m;
void main()
{
    CELL_OR_RETURN
    uint c = CELL(v.x, v.y, v.z);
    store(v, quantise(older[c] * (uint(SPREAD) - 1u - u_m) + newer[c] * (u_m + 1u), TOTAL));
}
#endif

#endif  // grid passes
#endif  // COMPUTE_SHADER
