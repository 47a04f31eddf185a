#version 430
// One level of the counting pyramid: sums (R) and maxima (G) of `factor`
// consecutive texels along x (AXIS 0) or y (AXIS 1); texels past the source's
// edge count as 0.
uniform sampler2D src;
uniform int factor;
layout(location = 0) out vec2 outv;

void main() {
    ivec2 p = ivec2(gl_FragCoord.xy);
    ivec2 sz = textureSize(src, 0);
    vec2 acc = vec2(0.0);
    for (int k = 0; k < factor; ++k) {
#if AXIS == 0
        ivec2 q = ivec2(p.x * factor + k, p.y);
        if (q.x >= sz.x) break;
#else
        ivec2 q = ivec2(p.x, p.y * factor + k);
        if (q.y >= sz.y) break;
#endif
        vec2 v = texelFetch(src, q, 0).rg;
        acc = vec2(acc.r + v.r, max(acc.g, v.g));
    }
    outv = acc;
}
