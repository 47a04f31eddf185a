#version 430
// One invocation per ray: 3D-DDA through a uniform grid over the discs,
// testing the discs listed in each visited cell. A disc is listed in every
// cell its (padded) box touches; a monotone walk meets that box in one
// contiguous run of cells, so the pair is tested only in the run's first
// cell (the previous cell of the walk lies outside the disc's box).
// Flux is accumulated per disc in 64-bit two's-complement fixed point made of
// two 32-bit atomics (low word, high word + carry): integer sums do not depend
// on the order of the additions, so the result is deterministic.
// Defines: CHANNELS (power channels), LOCAL (workgroup size).
layout(local_size_x = LOCAL) in;

layout(std430, binding = 0) readonly buffer RayO { vec4 ray_o[]; };     // entry point (xyz), t end (w)
layout(std430, binding = 1) readonly buffer RayD { vec4 ray_d[]; };     // direction (xyz), t start (w, <= 0)
layout(std430, binding = 2) readonly buffer RayQ { int ray_q[]; };      // fixed-point power, CHANNELS per ray
layout(std430, binding = 3) readonly buffer DiscC { vec4 disc_c[]; };   // centre (xyz), r^2 (w)
layout(std430, binding = 4) readonly buffer DiscN { vec4 disc_n[]; };   // normal (xyz)
layout(std430, binding = 5) readonly buffer DiscB { uvec2 disc_box[]; };// cell box lo, hi packed 3 x 10 bits
layout(std430, binding = 6) readonly buffer CellS { uint cell_start[]; };
layout(std430, binding = 7) readonly buffer CellD { uint cell_disc[]; };
layout(std430, binding = 8) buffer Acc { uint acc[]; };                  // per (disc, channel): lo, hi

uniform uint ray_end;     // one past the last ray of this dispatch
uniform uint ray_offset;
uniform vec3 grid_min;
uniform float inv_h;
uniform ivec3 res;

ivec3 unpack_cell(uint v) {
    return ivec3(int(v & 1023u), int((v >> 10) & 1023u), int((v >> 20) & 1023u));
}

void main() {
    uint i = gl_GlobalInvocationID.x + ray_offset;
    if (i >= ray_end) return;
    vec4 ow = ray_o[i];
    vec4 dw = ray_d[i];
    vec3 o = ow.xyz;
    vec3 d = dw.xyz;
    float t_end = ow.w;
    float t_lo = dw.w;

    // Walk in cell units: point p + s d, s = t * inv_h.
    vec3 p = (o - grid_min) * inv_h;
    float s_end = t_end * inv_h;
    ivec3 cell = clamp(ivec3(floor(p)), ivec3(0), res - 1);
    ivec3 stp = ivec3(sign(d));
    vec3 invd = vec3(d.x != 0.0 ? 1.0 / d.x : 0.0,
                     d.y != 0.0 ? 1.0 / d.y : 0.0,
                     d.z != 0.0 ? 1.0 / d.z : 0.0);
    ivec3 prev = ivec3(-2);
    int guard = res.x + res.y + res.z + 3;
    for (int it = 0; it < guard; ++it) {
        uint cid = uint((cell.x * res.y + cell.y) * res.z + cell.z);
        uint k1 = cell_start[cid + 1u];
        for (uint k = cell_start[cid]; k < k1; ++k) {
            uint j = cell_disc[k];
            uvec2 bx = disc_box[j];
            ivec3 lo = unpack_cell(bx.x);
            ivec3 hi = unpack_cell(bx.y);
            if (all(greaterThanEqual(prev, lo)) && all(lessThanEqual(prev, hi))) continue;
            vec4 cw = disc_c[j];
            vec3 n = disc_n[j].xyz;
            float dn = dot(d, n);
            if (!(dn < 0.0)) continue;
            vec3 w = cw.xyz - o;
            float t = dot(w, n) / dn;
            if (!(t > t_lo && t <= t_end)) continue;
            vec3 q = t * d - w;
            if (dot(q, q) <= cw.w) {
                for (int ch = 0; ch < CHANNELS; ++ch) {
                    int v = ray_q[i * uint(CHANNELS) + uint(ch)];
                    if (v == 0) continue;
                    uint a = (j * uint(CHANNELS) + uint(ch)) * 2u;
                    uint uv = uint(v);
                    uint old = atomicAdd(acc[a], uv);
                    uint carry = (old + uv < old) ? 1u : 0u;
                    uint high = carry + (v < 0 ? 0xFFFFFFFFu : 0u);
                    if (high != 0u) atomicAdd(acc[a + 1u], high);
                }
            }
        }
        // Next cell: smallest parameter at which the ray leaves this one.
        vec3 nb = vec3(cell + max(stp, ivec3(0)));
        vec3 tm = (nb - p) * invd;
        tm = mix(tm, vec3(1e30), equal(stp, ivec3(0)));
        int ax = (tm.x <= tm.y) ? ((tm.x <= tm.z) ? 0 : 2) : ((tm.y <= tm.z) ? 1 : 2);
        if (tm[ax] > s_end) break;
        prev = cell;
        cell[ax] += stp[ax];
        if (cell[ax] < 0 || cell[ax] >= res[ax]) break;
    }
}
