// Algorithm 1, line 11, DrawSlice(b, s): the slice, seen along the light, attenuates
// the light buffer by hardware blending (ZERO, ONE_MINUS_SRC_ALPHA): T *= 1 - alpha.
// NumPy twin: client/reference/render_twin.py light_pass.
#if defined VERTEX_SHADER
in vec2 in_corner;                  // full-buffer quad, -1..1
void main() { gl_Position = vec4(in_corner, 0.0, 1.0); }
#endif

#if defined FRAGMENT_SHADER
#include "flat3d.glsl"

uniform sampler2D u_density;
uniform int u_axis;
uniform ivec2 u_others;
uniform int u_slice;
uniform float u_step;
uniform vec2 u_shift;
uniform vec2 u_lo;
uniform float u_scale;
uniform float u_extinction;
uniform float u_path;               // L = 1/|l_m|
out vec4 frag;

float density_at(ivec2 a)
{
    ivec2 n = ivec2(u_grid[u_others.x], u_grid[u_others.y]);
    if (any(lessThan(a, ivec2(0))) || any(greaterThanEqual(a, n)))
        return 0.0;                 // outside the slice: clear air
    ivec3 v;
    v[u_axis] = u_slice;
    v[u_others.x] = a.x;
    v[u_others.y] = a.y;
    return texelFetch(u_density, atlas_texel(v), 0).r;
}

void main()
{
    // this buffer texel's centre, back in the slice's own coordinates
    vec2 u = u_lo + gl_FragCoord.xy / u_scale - u_step * u_shift;
    vec2 q = u - 0.5;               // voxel centres at +0.5
    ivec2 i0 = ivec2(floor(q));
    vec2 f = q - vec2(i0);
    float d = mix(mix(density_at(i0), density_at(i0 + ivec2(1, 0)), f.x),
                  mix(density_at(i0 + ivec2(0, 1)), density_at(i0 + ivec2(1, 1)), f.x), f.y);
    frag = vec4(0.0, 0.0, 0.0, 1.0 - exp(-u_extinction * d * u_path));
}
#endif
