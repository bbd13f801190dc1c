// Algorithm 1, lines 4-10, for one slice: ProjectPixel, the (2r+1)^2 gather of
// the light buffer's transmittance, the scale, SetPixelColor into the lit atlas.
// In the ms mode the same window's mean transmittance m gives each octave i
// b_ms^i m^(a_ms^i), into the octave atlas (the sky pass, light_sky.glsl, writes the lit atlas).
// NumPy twin: client/render_twin.py light_passes.  Geometry: client/lighting.py.
#if defined COMPUTE_SHADER
layout(local_size_x = 8, local_size_y = 8) in;
#define PROJECT_BIAS (1.0 / 1024.0)     // client/lighting.py PROJECT_BIAS

#include "flat3d.glsl"

uniform sampler2D u_density;        // density atlas in [0, 1], R32F
uniform sampler2D u_light_buffer;   // transmittance T, R32F, size u_buffer_size
layout(rgba32f) uniform writeonly image2D u_lit;
layout(rgba32f) uniform writeonly image2D u_octaves;

uniform int u_axis;                 // m
uniform ivec2 u_others;             // the other two axes, increasing
uniform int u_slice;                // index along m
// skipping empty bricks: the voxels are those of the cells (2^u_cell_shift voxels along each axis,
// at most 64 in all) listed in [u_block_offset, u_block_end), as many cells a work group as fill its
// 64 invocations (the others are empty: nothing to compute there); u_block_offset < 0: the whole
// plane.  Shifts, not divisions: llvmpipe divides by a uniform lane by lane.
layout(std430, binding = 0) readonly buffer Blocks { ivec2 blocks[]; };
uniform int u_block_offset;
uniform int u_block_end;
uniform ivec2 u_cell_shift;
uniform float u_step;               // s: slices between this one and the light
uniform vec2 u_shift;               // t_a
uniform vec2 u_lo;                  // buffer origin (voxels)
uniform float u_scale;              // buffer texels per voxel
uniform ivec2 u_buffer_size;
uniform int u_radius;               // r
uniform float u_factor;             // a/(2r+1)^2 (normalised), a.e/(4 pi^2 r^2) (paper), 1 (shadows)
uniform vec3 u_color;               // c
uniform float u_extinction;         // e
uniform bool u_shadows_only;
uniform bool u_ms;                  // the ms mode: octaves instead of the lit colour
uniform vec4 u_ms_extinction;       // a_ms^i per octave (0 past N)
uniform vec4 u_ms_scattering;       // b_ms^i per octave (0 past N)
uniform int u_octave_count;         // N

float transmittance(ivec2 b)
{
    if (any(lessThan(b, ivec2(0))) || any(greaterThanEqual(b, u_buffer_size)))
        return 1.0;                 // outside the buffer: nothing between there and the light
    return texelFetch(u_light_buffer, b, 0).r;
}

void main()
{
    ivec2 a = ivec2(gl_GlobalInvocationID.xy);
    if (u_block_offset >= 0) {
        int cell_bits = u_cell_shift.x + u_cell_shift.y;
        int local = int(gl_LocalInvocationIndex);
        int cell = u_block_offset + (int(gl_WorkGroupID.x) << (6 - cell_bits)) + (local >> cell_bits);
        if (cell >= u_block_end)
            return;
        local &= (1 << cell_bits) - 1;
        a = blocks[cell] + ivec2(local & ((1 << u_cell_shift.x) - 1), local >> u_cell_shift.x);
    }
    ivec2 n = ivec2(u_grid[u_others.x], u_grid[u_others.y]);
    if (a.x >= n.x || a.y >= n.y)
        return;
    ivec3 v;
    v[u_axis] = u_slice;
    v[u_others.x] = a.x;
    v[u_others.y] = a.y;
    // ProjectPixel: the voxel centre, seen along the light, in the buffer.  The
    // 1/1024-texel bias settles projections that land exactly on a texel edge
    // (common: shifts like 3/8 are exact) the same way in float32 and float64.
    ivec2 b = ivec2(floor((vec2(a) + 0.5 + u_step * u_shift - u_lo) * u_scale + PROJECT_BIAS));
    float tau = 0.0;
    if (u_ms) {
        for (int du = -u_radius; du <= u_radius; ++du)
            for (int dv = -u_radius; dv <= u_radius; ++dv)
                tau += transmittance(b + ivec2(du, dv));
        float mean = tau * u_factor;
        vec4 o = vec4(0.0);
        if (mean > 0.0) {
            float lm = log2(mean);
            for (int i = 0; i < u_octave_count; ++i)    // T^k = exp(-k tau): the octave's attenuated extinction
                o[i] = u_ms_scattering[i] * exp2(u_ms_extinction[i] * lm);
        }
        imageStore(u_octaves, atlas_texel(v), o);
        return;
    }
    if (u_shadows_only) {
        tau = transmittance(b);
    } else {
        for (int du = -u_radius; du <= u_radius; ++du)
            for (int dv = -u_radius; dv <= u_radius; ++dv)
                tau += transmittance(b + ivec2(du, dv));
    }
    float d = texelFetch(u_density, atlas_texel(v), 0).r;
    float alpha = 1.0 - exp(-u_extinction * d);
    imageStore(u_lit, atlas_texel(v), vec4(u_color * (tau * u_factor), alpha));
}
#endif
