#version 430
// The end-point gather of flush discs and the plane gather's rows (gpu/gather.py): one invocation per
// work item, up to DISCS listings of one cell (a cell of the gather grid, or of a plane group's 2D grid)
// and the rows that fall in that cell (sorted by cell on the CPU: a range). It tests each row against its
// discs (read once a row for all of them), sums the flux in registers and adds it to each disc's
// accumulator once. Items come in cell order, so the invocations of one SIMD batch mostly read the same
// rows at the same time; a row has one cell and a disc is listed once per cell, so every pair is tested
// once. (DISCS > 1: fewer invocations and row reads; the talk's several discs per fragment.)
//
// The predicate is the main one with the segment's parameter measured from a reference point q on its
// line (its end point, or where it meets the plane): t' = t - t_q, counted for t' in (t_lo', t_hi' +
// reach / max(-d.n, reach_min_cos)], so the crossings (near t' = 0) keep float32 precision however long
// the segment. A clipped disc's chords must all pass.
//
// Sums: 64-bit two's-complement fixed point in two 32-bit words per channel, as the walk's.
// Defines: CHANNELS (power channels), LOCAL (workgroup size), DISCS (listings per item).
layout(local_size_x = LOCAL) in;

// @include table.glsl
// The rows, a table (gpu/buffers.py) of ROW_TEXELS texels a row, TABLE_W texels a texture row: the reference
// point (xyz) and t' low (w); the direction (xyz) and t' high (w); the fixed-point power, 4 channels a texel.
uniform usampler2D row_table;
layout(std430, binding = 3) readonly buffer Work { uvec4 work[]; };      // first listing, first row, rows, listings
layout(std430, binding = 4) readonly buffer Disc { vec4 disc[]; };       // per disc: centre, r^2; normal, reach
layout(std430, binding = 5) readonly buffer Listing { uint listing[]; }; // the items' discs, in item order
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
    uint js[DISCS];
    vec4 crs[DISCS];
    vec4 nrs[DISCS];
    uint c0s[DISCS];
    uint c1s[DISCS];
    bool hit[DISCS];
    uint sum_lo[DISCS * CHANNELS];
    uint sum_hi[DISCS * CHANNELS];
    for (int e = 0; e < DISCS; ++e) {
        hit[e] = false;
        for (int ch = 0; ch < CHANNELS; ++ch) { sum_lo[e * CHANNELS + ch] = 0u; sum_hi[e * CHANNELS + ch] = 0u; }
        if (uint(e) < wk.w) {
            uint j = listing[wk.x + uint(e)];
            js[e] = j;
            crs[e] = disc[2u * j];
            nrs[e] = disc[2u * j + 1u];
            uint co = chord_of[j];
            c0s[e] = co & 0x1FFFFFFFu;
            c1s[e] = c0s[e] + (co >> 29);
        } else {  // no disc: a normal of 0 fails d.n < 0
            js[e] = 0u;
            crs[e] = vec4(0.0);
            nrs[e] = vec4(0.0);
            c0s[e] = 0u;
            c1s[e] = 0u;
        }
    }
    for (uint i = wk.y; i < wk.y + wk.z; ++i) {
        ivec2 at = table_at(uint(TABLE_W), uint(ROW_TEXELS), i);
        vec4 qw = uintBitsToFloat(texelFetch(row_table, at, 0));
        vec4 dw = uintBitsToFloat(texelFetch(row_table, at + ivec2(1, 0), 0));
        vec3 d = dw.xyz;
        int pw[CHANNELS];  // the row's power, read once for all its discs (a texel per 4 channels)
        for (int c4 = 0; c4 < (CHANNELS + 3) / 4; ++c4) {
            ivec4 p4 = ivec4(texelFetch(row_table, at + ivec2(2 + c4, 0), 0));
            for (int ch = 4 * c4; ch < min(CHANNELS, 4 * c4 + 4); ++ch) pw[ch] = p4[ch - 4 * c4];
        }
        for (int e = 0; e < DISCS; ++e) {
            if (uint(e) >= wk.w) break;
            vec3 n = nrs[e].xyz;
            float dn = dot(d, n);
            if (!(dn < 0.0)) continue;
            vec3 w = crs[e].xyz - qw.xyz;
            float t = dot(w, n) / dn;
            float lim = dw.w + nrs[e].w / max(-dn, reach_min_cos);
            if (!(t > qw.w && t <= lim)) continue;
            vec3 p = t * d - w;
            if (dot(p, p) > crs[e].w) continue;
            bool cut = false;
            for (uint x = c0s[e]; x < c1s[e]; ++x) {
                vec4 chd = chord[x];
                if (dot(p, chd.xyz) > chd.w) { cut = true; break; }
            }
            if (cut) continue;
            hit[e] = true;
            for (int ch = 0; ch < CHANNELS; ++ch) {
                int v = pw[ch];
                uint uv = uint(v);
                uint old = sum_lo[e * CHANNELS + ch];
                sum_lo[e * CHANNELS + ch] = old + uv;
                sum_hi[e * CHANNELS + ch] += ((old + uv < old) ? 1u : 0u) + (v < 0 ? 0xFFFFFFFFu : 0u);
            }
        }
    }
    for (int e = 0; e < DISCS; ++e) {
        if (!hit[e]) continue;
        for (int ch = 0; ch < CHANNELS; ++ch) {
            uint a = (js[e] * uint(CHANNELS) + uint(ch)) * 2u;
            uint lo = sum_lo[e * CHANNELS + ch];
            uint old = atomicAdd(acc[a], lo);
            uint carry = (old + lo < old) ? 1u : 0u;
            uint high = sum_hi[e * CHANNELS + ch] + carry;
            if (high != 0u) atomicAdd(acc[a + 1u], high);
        }
    }
}
