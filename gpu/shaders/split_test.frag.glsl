#version 330 core
// Node split, one fragment per entry of the node's list, against all eight
// children at once (flags for children 0-3 in f0, 4-7 in f1).
// KIND 0 (disc-child): the disc belongs to the child whose octant holds its
//   centre (centre >= mid per axis gives the child's bits x | y << 1 | z << 2);
//   its radius goes to that child's channel of m0/m1 (maxima, for the growth).
// KIND 1 (ray-child): for each child k with discs (bit k of `child_mask`), whether
//   the segment (t_lo, t_end + extra_end] meets the child's box grown by the
//   largest radius of its discs: the slab test of one box, in the same float32 operations for
//   every child.
// Output is written at the entry's own place in the list layout (width list_w).
uniform isampler2D list;      // global indices of the node's entries
uniform int list_w;
uniform int count;
uniform int data_w;           // width of the data textures (a power of two)
uniform int data_shift;       // log2(data_w)
uniform sampler2D data0;      // KIND 0: disc centre; KIND 1: ray origin + t_end
uniform sampler2D data1;      // KIND 0: disc normal + radius; KIND 1: ray direction + t_lo
uniform vec3 mid;             // KIND 0
uniform vec3 box_lo[8];       // KIND 1 (already grown)
uniform vec3 box_hi[8];
uniform int child_mask;           // KIND 1
uniform float extra_end;          // KIND 1: the largest reach carry-on past t_end (0 without reach)

layout(location = 0) out vec4 f0;
layout(location = 1) out vec4 f1;
#if KIND == 0
layout(location = 2) out vec4 m0;
layout(location = 3) out vec4 m1;
#endif

void main() {
    ivec2 p = ivec2(gl_FragCoord.xy);
    int i = p.y * list_w + p.x;
    f0 = vec4(0.0);
    f1 = vec4(0.0);
#if KIND == 0
    m0 = vec4(0.0);
    m1 = vec4(0.0);
#endif
    if (i >= count) return;
    int g = texelFetch(list, p, 0).r;
    ivec2 q = ivec2(g & (data_w - 1), g >> data_shift);
#if KIND == 0
    vec3 c = texelFetch(data0, q, 0).xyz;
    float r = texelFetch(data1, q, 0).w;
    ivec3 b = ivec3(greaterThanEqual(c, mid));
    int k = b.x | (b.y << 1) | (b.z << 2);
    f0 = vec4(equal(ivec4(k), ivec4(0, 1, 2, 3)));
    f1 = vec4(equal(ivec4(k), ivec4(4, 5, 6, 7)));
    m0 = f0 * r;
    m1 = f1 * r;
#else
    vec4 ow = texelFetch(data0, q, 0);
    vec4 dw = texelFetch(data1, q, 0);
    vec3 o = ow.xyz;
    vec3 d = dw.xyz;
    float hit[8];
    for (int k = 0; k < 8; ++k) {
        hit[k] = 0.0;
        if (((child_mask >> k) & 1) == 0) continue;
        float t0 = dw.w;
        float t1 = ow.w + extra_end;
        bool miss = false;
        for (int a = 0; a < 3; ++a) {
            if (d[a] == 0.0) {
                if (o[a] < box_lo[k][a] || o[a] > box_hi[k][a]) miss = true;
            } else {
                float ta = (box_lo[k][a] - o[a]) / d[a];
                float tb = (box_hi[k][a] - o[a]) / d[a];
                t0 = max(t0, min(ta, tb));
                t1 = min(t1, max(ta, tb));
            }
        }
        if (!miss && t0 <= t1) hit[k] = 1.0;
    }
    f0 = vec4(hit[0], hit[1], hit[2], hit[3]);
    f1 = vec4(hit[4], hit[5], hit[6], hit[7]);
#endif
}
