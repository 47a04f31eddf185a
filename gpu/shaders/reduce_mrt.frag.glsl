#version 330 core
// One level of the counting pyramids of a split: NT textures reduced at once,
// `factor` consecutive texels along x (AXIS 0) or y (AXIS 1); the first NSUM
// are summed (counts), the others take the maximum (radii). Texels past the
// source's edge count as 0. Defines: AXIS, NT, NSUM.
uniform sampler2D src[NT];
// @include sampler_index.glsl
vec4 src_at(int t, ivec2 q) { FETCH_ANY(src, NT, t, q) return vec4(0.0); }
uniform int factor;
layout(location = 0) out vec4 outv[NT];

void main() {
    ivec2 p = ivec2(gl_FragCoord.xy);
    ivec2 sz = textureSize(src[0], 0);
    vec4 acc[NT];
    for (int t = 0; t < NT; ++t) acc[t] = vec4(0.0);
    for (int k = 0; k < factor; ++k) {
#if AXIS == 0
        ivec2 q = ivec2(p.x * factor + k, p.y);
        if (q.x >= sz.x) break;
#else
        ivec2 q = ivec2(p.x, p.y * factor + k);
        if (q.y >= sz.y) break;
#endif
        for (int t = 0; t < NT; ++t) {
            vec4 v = src_at(t, q);
            acc[t] = (t < NSUM) ? acc[t] + v : max(acc[t], v);
        }
    }
    for (int t = 0; t < NT; ++t) outv[t] = acc[t];
}
