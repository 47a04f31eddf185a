#version 430
// Second pass of the compaction: the output position of every valid entry, the
// number of valid entries before it in the list's row-major order, read off the
// pyramid. At level l an entry's block is b = x >> shift_l (stride 2^shift_l),
// its group of siblings starts at b & ~(factor_l - 1) (factors are powers of
// two: integer division is scalar code on a CPU rasteriser), and the blocks of
// the group before b are added; the same along y for the rows above.
uniform sampler2D lx[MAXL];   // lx[0] = flags (w x h), lx[l]: x levels
uniform sampler2D ly[MAXL];   // ly[0] = row totals (1 x h), ly[l]: y levels
uniform int sx[MAXL];         // log2 of the stride (entries per block) of x level l
uniform int fx[MAXL];         // factor from x level l to l + 1 (a power of two)
uniform int sy[MAXL];
uniform int fy[MAXL];
uniform int nx;
uniform int ny;
layout(location = 0) out int pos;

void main() {
    ivec2 p = ivec2(gl_FragCoord.xy);
    float s = 0.0;
    for (int l = 0; l < nx; ++l) {
        int b = p.x >> sx[l];
        for (int k = b & ~(fx[l] - 1); k < b; ++k) s += texelFetch(lx[l], ivec2(k, p.y), 0).r;
    }
    for (int l = 0; l < ny; ++l) {
        int b = p.y >> sy[l];
        for (int k = b & ~(fy[l] - 1); k < b; ++k) s += texelFetch(ly[l], ivec2(0, k), 0).r;
    }
    pos = (texelFetch(lx[0], p, 0).r > 0.5) ? int(s + 0.5) : -1;
}
