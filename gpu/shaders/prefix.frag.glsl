#version 430
// Second pass of the compaction: the output position of every valid entry, the
// number of valid entries before it in the list's row-major order, read off the
// pyramid: within its row from the x levels (a left sibling block at each level
// where the entry's block index is odd), then the rows above from the y levels.
uniform sampler2D lx[MAXL];   // lx[0] = flags (w x h), lx[l] = w >> l wide
uniform sampler2D ly[MAXL];   // ly[0] = row totals (1 x h), ly[l] = ceil(h / 2^l) tall
uniform int nx;               // number of x levels below the row totals (log2 w)
uniform int ny;               // number of y levels below the total
layout(location = 0) out int pos;

void main() {
    ivec2 p = ivec2(gl_FragCoord.xy);
    float s = 0.0;
    for (int l = 0; l < nx; ++l) {
        int b = p.x >> l;
        if ((b & 1) == 1) s += texelFetch(lx[l], ivec2(b - 1, p.y), 0).r;
    }
    for (int l = 0; l < ny; ++l) {
        int b = p.y >> l;
        if ((b & 1) == 1) s += texelFetch(ly[l], ivec2(0, b - 1), 0).r;
    }
    pos = (texelFetch(lx[0], p, 0).r > 0.5) ? int(s + 0.5) : -1;
}
