// View pass: object-aligned slices of one stack, back to front, blended
// (ONE, ONE_MINUS_SRC_ALPHA) with premultiplied colour.  Opacity is corrected for
// the slice spacing along each view ray: alpha' = 1 - (1 - alpha)^(spacing / |r_m|).
// The near plane clips slices, so the camera may sit inside the volume.
// NumPy twin: client/reference/render_twin.py view_pass.
#if defined VERTEX_SHADER
uniform mat4 u_view_projection;
in vec3 in_position;                // volume coordinates
out vec3 v_position;
void main()
{
    v_position = in_position;
    gl_Position = u_view_projection * vec4(in_position, 1.0);
}
#endif

#if defined FRAGMENT_SHADER
#include "flat3d.glsl"

uniform sampler2D u_volume;         // lit atlas (rgb, alpha), or the density atlas when UNLIT
uniform vec3 u_eye;
uniform int u_axis;                 // the stack's axis
uniform float u_spacing;            // between slices, voxels
uniform vec3 u_light_dir;
uniform float u_extinction;
#if defined MULTIPLE_SCATTERING
uniform sampler2D u_octaves;        // O_i of the ms mode's octaves (client/lighting.py)
uniform vec3 u_sun;                 // a * c
uniform vec4 u_ms_eccentricity;     // c_ms^i
uniform vec3 u_phase;               // g, g2, weight of the second lobe

float hg_4pi(float c, float g)
{
    float x = 1.0 + g * g - 2.0 * g * c;   // >= (1 - |g|)^2 > 0
    return (1.0 - g * g) / (x * sqrt(x));
}
#endif
in vec3 v_position;
out vec4 frag;

void main()
{
    vec3 ray = normalize(v_position - u_eye);
    vec4 s = sample_flat3d(u_volume, v_position);
#if defined UNLIT
    vec3 rgb = vec3(1.0);
    float alpha = 1.0 - exp(-u_extinction * s.r);
#else
    vec3 rgb = s.rgb;
    float alpha = s.a;
#endif
#if defined SINGLE_SCATTERING
    float c = dot(ray, u_light_dir);
    rgb *= 0.75 * (1.0 + c * c);    // Rayleigh-like phase toward the eye (Harris & Lastra 2001)
#endif
#if defined MULTIPLE_SCATTERING
    // rgb is the sky's light; each octave adds the sun's through its dual-lobe HG phase
    float cs = dot(ray, u_light_dir);
    vec4 o = sample_flat3d(u_octaves, v_position);
    float sun = 0.0;
    for (int i = 0; i < 4; ++i)
        sun += o[i] * mix(hg_4pi(cs, u_phase.x * u_ms_eccentricity[i]), hg_4pi(cs, u_phase.y * u_ms_eccentricity[i]), u_phase.z);
    rgb += u_sun * sun;
#endif
    float a = 1.0 - pow(max(1.0 - alpha, 0.0), u_spacing / abs(ray[u_axis]));
    frag = vec4(rgb * a, a);
}
#endif
