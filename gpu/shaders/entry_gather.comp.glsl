#version 430
// The end-point gather of flush discs (detp_addon/crossings.py, gpu/gather.py): one invocation per
// (cell, flush disc) listing of the gather grid whose cell has segment ends. It tests the segments that
// END in that cell (sorted by end cell on the CPU: a range) against its disc, sums the flux in registers
// and adds it to the disc's accumulator once. The listings come in cell order, so the invocations of one
// SIMD batch mostly read the same segments at the same time; a segment has one end cell and a disc is
// listed once per cell, so every pair is tested once.
//
// The predicate is the main one with the segment's parameter measured from its end point q: t' = t - L,
// counted for t' in (-L, L end_tolerance + reach / max(-d.n, reach_min_cos)], so the crossings (near
// t' = 0) keep float32 precision however long the segment. A clipped disc's chords must all pass.
//
// Sums: 64-bit two's-complement fixed point in two 32-bit words per channel, as the walk's.
// Defines: CHANNELS (power channels), LOCAL (workgroup size).
layout(local_size_x = LOCAL) in;

layout(std430, binding = 0) readonly buffer SegQ { vec4 seg_q[]; };      // end point (xyz), t' low (w)
layout(std430, binding = 1) readonly buffer SegD { vec4 seg_d[]; };      // direction (xyz), t' high (w)
layout(std430, binding = 2) readonly buffer SegP { int seg_p[]; };       // fixed-point power, CHANNELS each
layout(std430, binding = 3) readonly buffer Work { uvec4 work[]; };      // disc, first segment, count, -
layout(std430, binding = 4) readonly buffer Disc { vec4 disc[]; };       // per disc: centre, r^2; normal, reach
layout(std430, binding = 6) readonly buffer ChordOf { uint chord_of[]; };  // per disc: first chord | count << 29
layout(std430, binding = 7) readonly buffer Chord { vec4 chord[]; };     // u (xyz), D (w)
layout(std430, binding = 8) buffer Acc { uint acc[]; };                  // per (disc, channel): lo, hi

uniform uint n_work;
uniform uint work_offset;
uniform float reach_min_cos;

void main() {
    uint k = gl_GlobalInvocationID.x + work_offset;
    if (k >= n_work) return;
    uvec4 wk = work[k];
    uint j = wk.x;
    vec4 cr = disc[2u * j];
    vec4 nr = disc[2u * j + 1u];
    vec3 c = cr.xyz;
    vec3 n = nr.xyz;
    uint co = chord_of[j];
    uint c0 = co & 0x1FFFFFFFu;
    uint c1 = c0 + (co >> 29);
    uint sum_lo[CHANNELS];
    uint sum_hi[CHANNELS];
    for (int ch = 0; ch < CHANNELS; ++ch) { sum_lo[ch] = 0u; sum_hi[ch] = 0u; }
    bool any = false;
    for (uint i = wk.y; i < wk.y + wk.z; ++i) {
        vec4 dw = seg_d[i];
        vec3 d = dw.xyz;
        float dn = dot(d, n);
        if (!(dn < 0.0)) continue;
        vec4 qw = seg_q[i];
        vec3 w = c - qw.xyz;
        float t = dot(w, n) / dn;
        float lim = dw.w + nr.w / max(-dn, reach_min_cos);
        if (!(t > qw.w && t <= lim)) continue;
        vec3 p = t * d - w;
        if (dot(p, p) > cr.w) continue;
        bool cut = false;
        for (uint e = c0; e < c1; ++e) {
            vec4 chd = chord[e];
            if (dot(p, chd.xyz) > chd.w) { cut = true; break; }
        }
        if (cut) continue;
        any = true;
        for (int ch = 0; ch < CHANNELS; ++ch) {
            int v = seg_p[i * uint(CHANNELS) + uint(ch)];
            uint uv = uint(v);
            uint old = sum_lo[ch];
            sum_lo[ch] = old + uv;
            sum_hi[ch] += ((old + uv < old) ? 1u : 0u) + (v < 0 ? 0xFFFFFFFFu : 0u);
        }
    }
    if (!any) return;
    for (int ch = 0; ch < CHANNELS; ++ch) {
        uint a = (j * uint(CHANNELS) + uint(ch)) * 2u;
        uint old = atomicAdd(acc[a], sum_lo[ch]);
        uint carry = (old + sum_lo[ch] < old) ? 1u : 0u;
        uint high = sum_hi[ch] + carry;
        if (high != 0u) atomicAdd(acc[a + 1u], high);
    }
}
