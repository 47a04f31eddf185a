#version 430
// One level of the counting pyramid: sums (R) and maxima (G) of pairs of texels,
// along x (AXIS 0: width halves, widths are powers of two) or along y
// (AXIS 1: height halves rounding up, the missing texel counts as 0).
uniform sampler2D src;
layout(location = 0) out vec2 outv;

void main() {
    ivec2 p = ivec2(gl_FragCoord.xy);
    ivec2 sz = textureSize(src, 0);
#if AXIS == 0
    vec2 a = texelFetch(src, ivec2(2 * p.x, p.y), 0).rg;
    vec2 b = texelFetch(src, ivec2(2 * p.x + 1, p.y), 0).rg;
#else
    vec2 a = texelFetch(src, ivec2(p.x, 2 * p.y), 0).rg;
    vec2 b = (2 * p.y + 1 < sz.y) ? texelFetch(src, ivec2(p.x, 2 * p.y + 1), 0).rg : vec2(0.0);
#endif
    outv = vec2(a.r + b.r, max(a.g, b.g));
}
