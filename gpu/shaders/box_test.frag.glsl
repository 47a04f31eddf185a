#version 430
// Node tests, one fragment per entry of the node's list, all against one box.
// KIND 0 (disc-box): the disc belongs to the child whose octant holds its centre
//   (centre >= mid per axis gives the child's bits), output (1, radius).
// KIND 1 (ray-box): the segment (t_lo, t_end] meets the child's box grown by the
//   largest radius of the child's discs, output (1, 0).
// Output is written at the entry's own place in the list layout (width list_w).
uniform isampler2D list;      // global indices of the node's entries
uniform int list_w;
uniform int count;
uniform int data_w;           // width of the data textures (a power of two)
uniform int data_shift;       // log2(data_w)
uniform sampler2D data0;      // KIND 0: disc centre; KIND 1: ray origin + t_end
uniform sampler2D data1;      // KIND 0: disc normal + radius; KIND 1: ray direction + t_lo
uniform vec3 mid;             // KIND 0
uniform ivec3 bits;           // KIND 0
uniform vec3 box_lo;          // KIND 1 (already grown)
uniform vec3 box_hi;          // KIND 1

layout(location = 0) out vec2 flag;

void main() {
    ivec2 p = ivec2(gl_FragCoord.xy);
    int i = p.y * list_w + p.x;
    flag = vec2(0.0);
    if (i >= count) return;
    int g = texelFetch(list, p, 0).r;
    ivec2 q = ivec2(g & (data_w - 1), g >> data_shift);
#if KIND == 0
    vec3 c = texelFetch(data0, q, 0).xyz;
    ivec3 b = ivec3(greaterThanEqual(c, mid));
    if (all(equal(b, bits))) flag = vec2(1.0, texelFetch(data1, q, 0).w);
#else
    vec4 ow = texelFetch(data0, q, 0);
    vec4 dw = texelFetch(data1, q, 0);
    vec3 o = ow.xyz;
    vec3 d = dw.xyz;
    float t0 = dw.w;
    float t1 = ow.w;
    for (int a = 0; a < 3; ++a) {
        if (d[a] == 0.0) {
            if (o[a] < box_lo[a] || o[a] > box_hi[a]) return;
        } else {
            float ta = (box_lo[a] - o[a]) / d[a];
            float tb = (box_hi[a] - o[a]) / d[a];
            t0 = max(t0, min(ta, tb));
            t1 = min(t1, max(ta, tb));
        }
    }
    if (t0 <= t1) flag = vec2(1.0, 0.0);
#endif
}
