// Algorithm 1, lines 4-10, for one slice, as render-to-texture (WebGL2 has no compute
// shaders; the seed paper did the same on 2006 hardware): one point per voxel of the
// slice, drawn onto its own texel of the lit atlas.  The fragment does what
// kernels/light_gather.glsl (the moderngl renderer's compute pass) does per invocation:
// ProjectPixel, the (2r+1)^2 gather of the light buffer's transmittance, the scale,
// SetPixelColor.  Geometry: client/lighting.py (src/camera.js lightGeometry).
// Skipping what is empty (u_quads), the slice's texels to gather come as quads over the lit atlas
// instead (src/skip.js: runs of cells, clipped to their tiles), each fragment its own voxel:
// the same work per voxel, without a point primitive each.
#define PROJECT_BIAS (1.0 / 1024.0)     // client/lighting.py PROJECT_BIAS
#include "flat3d.glsl"

uniform int u_axis;                 // m
uniform ivec2 u_others;             // the other two axes, increasing
uniform int u_slice;                // index along m

#if defined VERTEX_SHADER
uniform vec2 u_atlas_size;
uniform bool u_quads;               // skipping (src/skip.js): quads over the lit atlas's texels to gather
in vec2 in_corner;                  // those quads' corners, clip space of the lit atlas (u_quads only)
flat out ivec2 v_a;                 // the voxel's coordinates along the two other axes
void main()
{
    if (u_quads) {                  // the fragment finds its voxel from its texel
        v_a = ivec2(0);
        gl_Position = vec4(in_corner, 0.0, 1.0);
        return;
    }
    int n0 = u_grid[u_others.x];
    ivec2 a = ivec2(gl_VertexID % n0, gl_VertexID / n0);
    ivec3 v;
    v[u_axis] = u_slice;
    v[u_others.x] = a.x;
    v[u_others.y] = a.y;
    v_a = a;
    gl_Position = vec4((vec2(atlas_texel(v)) + 0.5) / u_atlas_size * 2.0 - 1.0, 0.0, 1.0);
    gl_PointSize = 1.0;
}
#endif

#if defined FRAGMENT_SHADER
uniform sampler2D u_density;        // density atlas in [0, 1]
uniform sampler2D u_light_buffer;   // transmittance T, size u_buffer_size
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
uniform bool u_quads;
flat in ivec2 v_a;
out vec4 frag;

float transmittance(ivec2 b)
{
    if (any(lessThan(b, ivec2(0))) || any(greaterThanEqual(b, u_buffer_size)))
        return 1.0;                 // outside the buffer: nothing between there and the light
    return texelFetch(u_light_buffer, b, 0).r;
}

void main()
{
    ivec2 a = v_a;
    ivec3 v;
    if (u_quads) {                  // this texel's voxel (kernels/flat3d.glsl's atlas_texel, inverted)
        ivec2 t = ivec2(gl_FragCoord.xy);
        ivec2 tile = t / u_grid.xy;
        v = ivec3(t - tile * u_grid.xy, tile.y * u_cols + tile.x);
        a = ivec2(v[u_others.x], v[u_others.y]);
    }
    v[u_axis] = u_slice;
    v[u_others.x] = a.x;
    v[u_others.y] = a.y;
    ivec2 b = ivec2(floor((vec2(a) + 0.5 + u_step * u_shift - u_lo) * u_scale + PROJECT_BIAS));
    float tau = 0.0;
    if (u_shadows_only) {
        tau = transmittance(b);
    } else {
        for (int du = -u_radius; du <= u_radius; ++du)
            for (int dv = -u_radius; dv <= u_radius; ++dv)
                tau += transmittance(b + ivec2(du, dv));
    }
    float d = texelFetch(u_density, atlas_texel(v), 0).r;
    float alpha = 1.0 - exp(-u_extinction * d);
    frag = vec4(u_color * (tau * u_factor), alpha);
}
#endif
