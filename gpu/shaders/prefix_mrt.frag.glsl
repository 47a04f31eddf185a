#version 330 core
// Second pass of the compaction: for every entry and each of the eight
// children, the number of entries up to and including it (row-major order)
// that go to the child: the inclusive prefix, read off the pyramid. At level l
// an entry's block is b = x >> shift_l (stride 2^shift_l), its group of
// siblings starts at b & ~(factor_l - 1) (factors are powers of two: integer
// division is scalar code on a CPU rasteriser), and the blocks of the group
// before b are added; the same along y for the rows above. Children 0-3 are in
// p0, 4-7 in p1; counts are exact in float32 below 2^24.
// Defines: NL (pyramid levels per axis, base included).
uniform sampler2D lx[2 * NL];   // [s * NL + l]: set s, x level l (l = 0: the flags)
uniform sampler2D ly[2 * NL];   // [s * NL + l]: set s, y level l (l = 0: row totals)
// @include sampler_index.glsl
vec4 lx_at(int i, ivec2 q) { FETCH_ANY(lx, 2 * NL, i, q) return vec4(0.0); }
vec4 ly_at(int i, ivec2 q) { FETCH_ANY(ly, 2 * NL, i, q) return vec4(0.0); }
uniform int sx[NL];             // log2 of the stride (entries per block) of x level l
uniform int fx[NL];             // factor from x level l to l + 1 (a power of two)
uniform int sy[NL];
uniform int fy[NL];
uniform int nx;
uniform int ny;
layout(location = 0) out vec4 p0;
layout(location = 1) out vec4 p1;

void main() {
    ivec2 p = ivec2(gl_FragCoord.xy);
    vec4 s0 = texelFetch(lx[0], p, 0);
    vec4 s1 = texelFetch(lx[NL], p, 0);
    for (int l = 0; l < nx; ++l) {
        int b = p.x >> sx[l];
        for (int k = b & ~(fx[l] - 1); k < b; ++k) {
            s0 += lx_at(l, ivec2(k, p.y));
            s1 += lx_at(NL + l, ivec2(k, p.y));
        }
    }
    for (int l = 0; l < ny; ++l) {
        int b = p.y >> sy[l];
        for (int k = b & ~(fy[l] - 1); k < b; ++k) {
            s0 += ly_at(l, ivec2(0, k));
            s1 += ly_at(NL + l, ivec2(0, k));
        }
    }
    p0 = s0;
    p1 = s1;
}
