#version 430
// The end-point gather of flush discs (detp_addon/crossings.py, gpu/gather.py), from the discs' side: one
// invocation per flush disc, testing the segments that END in the cells its grown box touches (the
// segments are sorted by end cell on the CPU; CellSeg gives each cell's range). Each segment has one end
// cell and a disc visits each of its cells once, so every pair is tested once. The flux is summed in the
// invocation and written once: no atomics, so neighbouring discs that share their segments do not
// contend (at 512^2 about 170 texel discs take each crossing).
//
// The predicate is the main one with the segment's parameter measured from its end point q: t' = t - L,
// counted for t' in (-L, L end_tolerance + reach / max(-d.n, reach_min_cos)], so the crossings (near
// t' = 0) keep float32 precision however long the segment. A clipped disc's chords must all pass.
//
// Sums: 64-bit two's-complement fixed point in two 32-bit words per channel, as the walk's atomics.
// Defines: CHANNELS (power channels), LOCAL (workgroup size).
layout(local_size_x = LOCAL) in;

layout(std430, binding = 0) readonly buffer SegQ { vec4 seg_q[]; };      // end point (xyz), t' low (w)
layout(std430, binding = 1) readonly buffer SegD { vec4 seg_d[]; };      // direction (xyz), t' high (w)
layout(std430, binding = 2) readonly buffer SegP { int seg_p[]; };       // fixed-point power, CHANNELS each
layout(std430, binding = 3) readonly buffer CellSeg { uint cell_seg[]; }; // per cell: first segment (+1: end)
layout(std430, binding = 4) readonly buffer Disc { vec4 disc[]; };       // per disc: centre, r^2; normal, reach
layout(std430, binding = 5) readonly buffer Box { uvec2 disc_box[]; };   // per disc: cell box lo, hi (3 x 10 bits)
layout(std430, binding = 6) readonly buffer ChordOf { uint chord_of[]; };  // per disc: first chord | count << 29
layout(std430, binding = 7) readonly buffer Chord { vec4 chord[]; };     // u (xyz), D (w)
layout(std430, binding = 8) buffer Out { uint acc[]; };                  // per (disc, channel): lo, hi

uniform uint n_disc;
uniform uint disc_offset;
uniform ivec3 res;
uniform float reach_min_cos;

ivec3 unpack_cell(uint v) {
    return ivec3(int(v & 1023u), int((v >> 10) & 1023u), int((v >> 20) & 1023u));
}

void main() {
    uint j = gl_GlobalInvocationID.x + disc_offset;
    if (j >= n_disc) return;
    vec4 cr = disc[2u * j];
    vec4 nr = disc[2u * j + 1u];
    vec3 c = cr.xyz;
    vec3 n = nr.xyz;
    uint co = chord_of[j];
    uint c0 = co & 0x1FFFFFFFu;
    uint c1 = c0 + (co >> 29);
    ivec3 lo = unpack_cell(disc_box[j].x);
    ivec3 hi = unpack_cell(disc_box[j].y);
    uint sum_lo[CHANNELS];
    uint sum_hi[CHANNELS];
    for (int ch = 0; ch < CHANNELS; ++ch) { sum_lo[ch] = 0u; sum_hi[ch] = 0u; }
    for (int x = lo.x; x <= hi.x; ++x)
    for (int y = lo.y; y <= hi.y; ++y)
    for (int z = lo.z; z <= hi.z; ++z) {
        uint cid = uint((x * res.y + y) * res.z + z);
        uint k1 = cell_seg[cid + 1u];
        for (uint i = cell_seg[cid]; i < k1; ++i) {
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
            for (int ch = 0; ch < CHANNELS; ++ch) {
                int v = seg_p[i * uint(CHANNELS) + uint(ch)];
                uint uv = uint(v);
                uint old = sum_lo[ch];
                sum_lo[ch] = old + uv;
                sum_hi[ch] += ((old + uv < old) ? 1u : 0u) + (v < 0 ? 0xFFFFFFFFu : 0u);
            }
        }
    }
    for (int ch = 0; ch < CHANNELS; ++ch) {
        uint a = (j * uint(CHANNELS) + uint(ch)) * 2u;
        acc[a] = sum_lo[ch];
        acc[a + 1u] = sum_hi[ch];
    }
}
