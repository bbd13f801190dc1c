// Flat 3D texture (Harris 2003): slice k of an NX x NY x NZ volume is the tile at
// column k % COLS, row k / COLS; texel (x, y) of the atlas is array [y][x]
// (proto/atlas.py).  Volume coordinates: voxel (i, j, k) centred at (i, j, k) + 0.5.
uniform ivec3 u_grid;   // nx, ny, nz
#if defined ATLAS_COLS
// the layout's column count compiled in (client/renderer.py): a division by a constant is a multiply
// and a shift, where one by a uniform is a scalar divide per lane on a SIMD rasteriser (llvmpipe)
#define u_cols ATLAS_COLS
#else
uniform int u_cols;
#endif

ivec2 atlas_texel(ivec3 v)
{
    return ivec2((v.z % u_cols) * u_grid.x + v.x, (v.z / u_cols) * u_grid.y + v.y);
}

// Two hardware-bilinear fetches inside neighbouring tiles and a lerp; the
// half-texel clamp keeps every fetch inside its tile (no bleeding).
// Clamp-to-edge in all three axes.
vec4 sample_flat3d(sampler2D atlas, vec3 p)
{
    vec2 size = vec2(textureSize(atlas, 0));
    vec2 xy = clamp(p.xy, vec2(0.5), vec2(u_grid.xy) - 0.5);
    float z = clamp(p.z - 0.5, 0.0, float(u_grid.z - 1));
    int k0 = int(floor(z));
    int k1 = min(k0 + 1, u_grid.z - 1);
    vec2 t0 = vec2(float((k0 % u_cols) * u_grid.x), float((k0 / u_cols) * u_grid.y));
    vec2 t1 = vec2(float((k1 % u_cols) * u_grid.x), float((k1 / u_cols) * u_grid.y));
    vec4 a = texture(atlas, (t0 + xy) / size);
    vec4 b = texture(atlas, (t1 + xy) / size);
    return mix(a, b, z - float(k0));
}
