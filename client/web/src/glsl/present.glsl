// The view target (linear, premultiplied, alpha = cloud coverage) over the sky colour,
// encoded sRGB for the canvas, as flatcloud render writes its PNG frames
// (client/images.py to_srgb8).
#if defined VERTEX_SHADER
in vec2 in_corner;
void main() { gl_Position = vec4(in_corner, 0.0, 1.0); }
#endif

#if defined FRAGMENT_SHADER
uniform sampler2D u_image;
uniform vec3 u_background;
out vec4 frag;
void main()
{
    vec4 s = texelFetch(u_image, ivec2(gl_FragCoord.xy), 0);
    vec3 c = clamp(s.rgb + (1.0 - s.a) * u_background, 0.0, 1.0);
    vec3 srgb = mix(12.92 * c, 1.055 * pow(c, vec3(1.0 / 2.4)) - 0.055, step(vec3(0.0031308), c));
    frag = vec4(srgb, 1.0);
}
#endif
