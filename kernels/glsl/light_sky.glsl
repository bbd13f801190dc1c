// The ms mode's sky light: a column march along one axis per dispatch (u_axis 0, 1, 2
// in turn), one invocation per line of voxels.  For each voxel, the optical depth to
// the box edge toward -axis and +axis, tau = e (d/2 + the densities beyond), and
//   S += sum_i b_ms^i (w_minus exp(-a_ms^i tau_minus) + w_plus exp(-a_ms^i tau_plus)),
// accumulated in the lit atlas's red channel; the last axis (z) writes the lit texel
// (a sky S, alpha), and with an isotropic phase adds the sun's octaves a c sum_i O_i
// (the view pass then has nothing to add: it is the forward mode's).  NumPy twin: client/reference/render_twin.py sky_light.
#if defined COMPUTE_SHADER
layout(local_size_x = 8, local_size_y = 8) in;

#include "flat3d.glsl"

uniform sampler2D u_density;
layout(rgba32f) uniform image2D u_lit;
uniform int u_axis;                 // this dispatch's axis
uniform ivec2 u_others;             // the other two, increasing
// skipping empty bricks: the work groups are the 8x8 blocks of columns listed from u_block_offset
// (the others are empty: nothing to compute there); u_block_offset < 0: the whole plane
layout(std430, binding = 0) readonly buffer Blocks { ivec2 blocks[]; };
uniform int u_block_offset;
uniform vec2 u_weights;             // w for the -axis and +axis directions
uniform vec4 u_ms_extinction;       // a_ms^i (0 past N)
uniform vec4 u_ms_scattering;       // b_ms^i (0 past N)
uniform int u_octave_count;         // N
uniform float u_extinction;         // e
uniform vec3 u_sky;                 // a * sky radiance
uniform bool u_first;               // the first axis: start S at 0
uniform bool u_last;                // the last axis: write the lit texel
uniform bool u_fold_sun;            // isotropic phase: add a c sum_i O_i to it
uniform vec3 u_sun;                 // a c
uniform sampler2D u_octaves;        // O_i from the gather

ivec3 voxel(ivec2 a, int k)
{
    ivec3 v;
    v[u_axis] = k;
    v[u_others.x] = a.x;
    v[u_others.y] = a.y;
    return v;
}

float density(ivec3 v) { return texelFetch(u_density, atlas_texel(v), 0).r; }

float octaves(float tau)
{
    float s = 0.0;
    for (int i = 0; i < u_octave_count; ++i)
        s += u_ms_scattering[i] * exp(-u_ms_extinction[i] * tau);
    return s;
}

void main()
{
    ivec2 a = u_block_offset < 0 ? ivec2(gl_GlobalInvocationID.xy)
            : blocks[u_block_offset + int(gl_WorkGroupID.x)] + ivec2(gl_LocalInvocationID.xy);
    if (a.x >= u_grid[u_others.x] || a.y >= u_grid[u_others.y])
        return;
    int n = u_grid[u_axis];
    float total = 0.0;
    for (int k = 0; k < n; ++k)
        total += density(voxel(a, k));
    float inclusive = 0.0;
    for (int k = 0; k < n; ++k) {
        ivec3 v = voxel(a, k);
        float d = density(v);
        inclusive += d;
        float s = u_weights.x * octaves(u_extinction * (inclusive - 0.5 * d))
                + u_weights.y * octaves(u_extinction * (total - inclusive + 0.5 * d));
        ivec2 texel = atlas_texel(v);
        if (!u_first)
            s += imageLoad(u_lit, texel).r;
        if (u_last) {
            vec3 rgb = u_sky * s;
            if (u_fold_sun)
                rgb += u_sun * dot(texelFetch(u_octaves, texel, 0), vec4(1.0));
            imageStore(u_lit, texel, vec4(rgb, 1.0 - exp(-u_extinction * d)));
        } else {
            imageStore(u_lit, texel, vec4(s, 0.0, 0.0, 0.0));
        }
    }
}
#endif
