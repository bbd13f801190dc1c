// The baseline a user would pick instead of slicing: march each view ray through
// the volume (u_steps samples between entry and exit), and from every sample a
// shadow ray toward the light (u_shadow_steps samples).  Emission c.a.T,
// extinction e.d, front to back.  NumPy twin: client/reference/truth.py raymarch.
#if defined VERTEX_SHADER
in vec2 in_corner;
void main() { gl_Position = vec4(in_corner, 0.0, 1.0); }
#endif

#if defined FRAGMENT_SHADER
#include "flat3d.glsl"

uniform sampler2D u_density;
uniform vec3 u_eye;
uniform vec3 u_right;
uniform vec3 u_up;
uniform vec3 u_forward;
uniform vec2 u_tan_half;            // tan(fov/2) * aspect, tan(fov/2)
uniform vec2 u_size;
uniform float u_near;
uniform int u_steps;
uniform int u_shadow_steps;
uniform vec3 u_light_dir;
uniform vec3 u_color;               // c.a (c when unlit)
uniform float u_extinction;
uniform bool u_unlit;
uniform bool u_single;
out vec4 frag;

vec2 box(vec3 o, vec3 d)
{
    vec3 safe = mix(vec3(1e-12), d, greaterThan(abs(d), vec3(1e-12)));
    vec3 t0 = (vec3(0.0) - o) / safe;
    vec3 t1 = (vec3(u_grid) - o) / safe;
    vec3 lo = min(t0, t1), hi = max(t0, t1);
    return vec2(max(max(lo.x, lo.y), lo.z), min(min(hi.x, hi.y), hi.z));
}

float density(vec3 p) { return sample_flat3d(u_density, p).r; }

void main()
{
    vec2 ndc = 2.0 * gl_FragCoord.xy / u_size - 1.0;
    vec3 ray = normalize(u_forward + ndc.x * u_tan_half.x * u_right + ndc.y * u_tan_half.y * u_up);
    vec2 t = box(u_eye, ray);
    t.x = max(t.x, u_near / max(dot(ray, u_forward), 1e-12));
    float dt = max(t.y - t.x, 0.0) / float(u_steps);
    vec3 acc = vec3(0.0);
    float trans = 1.0;
    float phase = u_single ? 0.75 * (1.0 + dot(ray, u_light_dir) * dot(ray, u_light_dir)) : 1.0;
    if (dt > 0.0) {
        for (int i = 0; i < u_steps; ++i) {
            vec3 p = u_eye + (t.x + (float(i) + 0.5) * dt) * ray;
            float sigma = u_extinction * density(p);
            float light = 1.0;
            if (!u_unlit) {
                float ds = max(box(p, u_light_dir).y, 0.0) / float(u_shadow_steps);
                float tau = 0.0;
                for (int j = 0; j < u_shadow_steps; ++j)
                    tau += u_extinction * density(p + (float(j) + 0.5) * ds * u_light_dir) * ds;
                light = exp(-tau);
            }
            float a = 1.0 - exp(-sigma * dt);
            acc += trans * a * light * phase * u_color;
            trans *= 1.0 - a;
        }
    }
    frag = vec4(acc, 1.0 - trans);
}
#endif
