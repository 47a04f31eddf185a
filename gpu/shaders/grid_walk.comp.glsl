#version 430
// One invocation per ray *piece*: 3D-DDA through a uniform grid over the discs,
// testing the discs listed in each visited cell.
//
// Cells whose discs all face away from the ray (per-cell normal cone) are skipped.
//
// Dedupe: a disc is listed in every cell its (padded) box touches, and a crossing is counted only in the
// cell of the walk whose parameter window [s_in, s_out) holds it. The windows of consecutive cells share
// their float ends (s_out of one cell is s_in of the next; the first opens at -inf, the last closes at
// +inf), so each crossing falls in exactly one; that cell lists the disc, since the crossing point passed
// the disc test (it is within the disc's box, whose padding is far above float32 rounding of the point).
// The per-entry data is then only what the plane and disc tests need (32 bytes: 2 per cache line, where the
// walk is bound by memory latency on llvmpipe). The entries and the cells are texel tables (gpu/buffers.py),
// the rest storage buffers.
//
// Pieces: a long ray is cut into pieces of at most `piece_cells` cells, so the
// SIMD lanes of a workgroup do similar amounts of work. Piece k of a ray walks
// from o + ws_k d and counts only the crossings with t in (lo_k, hi_k]; the
// windows of one ray's pieces share their float32 ends and t is computed from
// the ray's own o and d in every piece, so each crossing falls in exactly one
// window. (The first window starts at the ray's t_lo, the last ends at t_end.)
//
// Flux is accumulated per disc in 64-bit two's-complement fixed point made of
// two 32-bit atomics (low word, then high word with the carry): integer sums
// do not depend on the order of the additions, so the result is deterministic.
// Defines: CHANNELS (power channels), LOCAL (workgroup size), HAS_REACH (0/1), CHORDS (clip chords a disc,
// 0 without clipping), TABLE_W, POWER_TEXELS, POWER_W (the tables' layout). The reach and chord tests are
// compiled in only where a bake has them: llvmpipe runs the code of an if under a mask whether or not any
// lane takes it, so the untaken tests cost their loads on every entry (0.2 s of the seed table's walk).
// DEFER_HITS (1 where no cell lists more than 32 discs): a cell's tests only mark their hits in a bit mask,
// and a loop over the marks does the rest of each hit (reach, chords, the atomics) after them, so that work
// runs about once a cell instead of once an entry (seed table walk 1.86 -> 1.55 s, the same bits).
layout(local_size_x = LOCAL) in;

// @include table.glsl
// Entry table: one (cell, disc) listing a item, the disc's plane and rim inline, two texels: centre (xyz),
// r^2 (w); normal (xyz), disc index (w). Cell table, two texels a cell: its normal cone n_c (xyz), s_c
// (w); its listings' first and end (xy). TABLE_W texels a row in both.
uniform usampler2D entry_table;
uniform usampler2D cell_table;
// Per disc, read only for a crossing inside the rim: its reach (Reach) and its clip chords (Clip, CHORDS
// per disc in disc order, none without clipping): counted only where dot(p - c, ch.xyz) <= ch.w for each.

layout(std430, binding = 0) readonly buffer RayO { vec4 ray_o[]; };     // entry point (xyz)
layout(std430, binding = 1) readonly buffer RayD { vec4 ray_d[]; };     // direction (xyz)
// Power table: the rays' fixed-point power, POWER_TEXELS texels a ray (4 channels a texel), POWER_W a row;
// read once a piece (not once a crossing: a storage-buffer load per lane and channel cost 0.3 s of the
// seed table's 2.4 s walk).
uniform usampler2D power_table;
layout(std430, binding = 3) readonly buffer Piece { vec4 piece[]; };    // ws, lo, hi, ray index (bits)
layout(std430, binding = 8) buffer Acc { uint acc[]; };                  // per (disc, channel): lo, hi
layout(std430, binding = 4) readonly buffer Reach { float reach[]; };      // per disc (1 float without reach)
layout(std430, binding = 10) readonly buffer Clip { vec4 clip[]; };        // chords per disc

uniform uint piece_end;    // one past the last piece of this dispatch
uniform uint piece_offset;
uniform vec3 grid_min;
uniform float inv_h;
uniform ivec3 res;
uniform float extra_end;      // largest reach / reach_min_cos: how far past t_end the last piece walks
uniform float reach_min_cos;

// A crossing that passed the plane, window and rim tests: its reach and chord tests, then its power added
// to disc j's accumulators.
void count_crossing(uint j, float t, float dn, vec3 q, float t_hi, int pw[CHANNELS]) {
#if HAS_REACH
    if (t > t_hi && !(t <= t_hi + reach[j] / max(-dn, reach_min_cos))) return;
#endif
#if CHORDS > 0
    for (uint e = 0u; e < uint(CHORDS); ++e) {
        vec4 ch = clip[j * uint(CHORDS) + e];
        if (dot(q, ch.xyz) > ch.w) return;
    }
#endif
    for (int ch = 0; ch < CHANNELS; ++ch) {
        int v = pw[ch];
        if (v == 0) continue;
        uint a = (j * uint(CHANNELS) + uint(ch)) * 2u;
        uint uv = uint(v);
        uint old = atomicAdd(acc[a], uv);
        uint carry = (old + uv < old) ? 1u : 0u;
        uint high = carry + (v < 0 ? 0xFFFFFFFFu : 0u);
        if (high != 0u) atomicAdd(acc[a + 1u], high);
    }
}

// Listing k's disc (normal and index nj, centre and r^2 cw) and the ray's crossing of its plane: d.n (dn),
// centre - o (w), and the crossing's t, the return value.
float plane_t(uint k, vec3 o, vec3 d, out vec4 nj, out vec4 cw, out float dn, out vec3 w) {
    ivec2 eat = table_at(uint(TABLE_W), 2u, k);
    nj = uintBitsToFloat(texelFetch(entry_table, eat + ivec2(1, 0), 0));
    cw = uintBitsToFloat(texelFetch(entry_table, eat, 0));
    dn = dot(d, nj.xyz);
    w = cw.xyz - o;
    return dot(w, nj.xyz) / dn;
}

void main() {
    uint pid = gl_GlobalInvocationID.x + piece_offset;
    if (pid >= piece_end) return;
    vec4 pc = piece[pid];
    uint iw = floatBitsToUint(pc.w);
    uint i = iw & 0x7FFFFFFFu;
    bool last = (iw >> 31) != 0u;   // the ray's last piece: the reach carry-on applies
    vec3 o = ray_o[i].xyz;
    vec3 d = ray_d[i].xyz;
    float ws = pc.x;
    float t_lo = pc.y;
    float t_hi = pc.z;
    int pw[CHANNELS];
    ivec2 pat = table_at(uint(POWER_W), uint(POWER_TEXELS), i);
    for (int c4 = 0; c4 < POWER_TEXELS; ++c4) {
        ivec4 p4 = ivec4(texelFetch(power_table, pat + ivec2(c4, 0), 0));
        for (int ch = 4 * c4; ch < min(CHANNELS, 4 * c4 + 4); ++ch) pw[ch] = p4[ch - 4 * c4];
    }

    // Walk in cell units: point p + s d, s = (t - ws) * inv_h.
    vec3 p = (o + ws * d - grid_min) * inv_h;
    float s_end = (t_hi + (last ? extra_end : 0.0) - ws) * inv_h;
    ivec3 cell = clamp(ivec3(floor(p)), ivec3(0), res - 1);
    ivec3 stp = ivec3(sign(d));
    vec3 invd = vec3(d.x != 0.0 ? 1.0 / d.x : 0.0,
                     d.y != 0.0 ? 1.0 / d.y : 0.0,
                     d.z != 0.0 ? 1.0 / d.z : 0.0);
    // A bound on every disc's t limit (the exact one, with the disc's reach, is read only past t_hi).
    float lim_max = t_hi + ((last && HAS_REACH != 0) ? extra_end * 1.0001 : 0.0);
    float s_in = -1e30;   // this cell's window [s_in, s_out) on the walk parameter
    int guard = res.x + res.y + res.z + 3;
    for (int it = 0; it < guard; ++it) {
        // Where the walk leaves this cell, and whether it is the last one.
        vec3 nb = vec3(cell + max(stp, ivec3(0)));
        vec3 tm = (nb - p) * invd;
        tm = mix(tm, vec3(1e30), equal(stp, ivec3(0)));
        int ax = (tm.x <= tm.y) ? ((tm.x <= tm.z) ? 0 : 2) : ((tm.y <= tm.z) ? 1 : 2);
        ivec3 next = cell;
        next[ax] += stp[ax];
        bool final = tm[ax] > s_end || next[ax] < 0 || next[ax] >= res[ax] || it + 1 == guard;
        float s_out = final ? 1e30 : tm[ax];

        uint cid = uint((cell.x * res.y + cell.y) * res.z + cell.z);
        ivec2 cat = table_at(uint(TABLE_W), 2u, cid);
        uvec2 range = texelFetch(cell_table, cat + ivec2(1, 0), 0).xy;
        uint k1 = range.y;
        // Normal cone: every disc listed here faces away from the ray (d.n > 0): none can be crossed from
        // the front, so the list is skipped (the start of a segment leaving a surface, typically).
        vec4 cone = uintBitsToFloat(texelFetch(cell_table, cat, 0));
        if (dot(d, cone.xyz) > cone.w) k1 = 0u;
#if DEFER_HITS
        // The tests mark their hits in a bit mask (a cell lists at most 32 discs here), and the rare work of
        // a hit (reach, chords, atomics) runs in a loop of its own over the marks: llvmpipe runs the code
        // of an if under a mask for every entry whether or not a lane takes it.
        uint marks = 0u;
        for (uint k = range.x; k < k1; ++k) {
            vec4 nj, cw;
            float dn;
            vec3 w;
            float t = plane_t(k, o, d, nj, cw, dn, w);
            float sh = (t - ws) * inv_h;
            vec3 q = t * d - w;
            if (dn < 0.0 && t > t_lo && t <= lim_max && sh >= s_in && sh < s_out && dot(q, q) <= cw.w)
                marks |= 1u << (k - range.x);
        }
        while (marks != 0u) {
            uint k = range.x + uint(findLSB(marks));
            marks &= marks - 1u;
            // The tests' values again (the same arithmetic, so the same bits).
            vec4 nj, cw;
            float dn;
            vec3 w;
            float t = plane_t(k, o, d, nj, cw, dn, w);
            count_crossing(floatBitsToUint(nj.w), t, dn, t * d - w, t_hi, pw);
        }
#else
        for (uint k = range.x; k < k1; ++k) {
            ivec2 eat = table_at(uint(TABLE_W), 2u, k);
            vec4 nj = uintBitsToFloat(texelFetch(entry_table, eat + ivec2(1, 0), 0));
            float dn = dot(d, nj.xyz);
            if (!(dn < 0.0)) continue;
            vec4 cw = uintBitsToFloat(texelFetch(entry_table, eat, 0));
            vec3 w = cw.xyz - o;
            float t = dot(w, nj.xyz) / dn;
            if (!(t > t_lo && t <= lim_max)) continue;
            float sh = (t - ws) * inv_h;
            if (!(sh >= s_in && sh < s_out)) continue;
            vec3 q = t * d - w;
            if (!(dot(q, q) <= cw.w)) continue;
            count_crossing(floatBitsToUint(nj.w), t, dn, q, t_hi, pw);
        }
#endif
        if (final) break;
        s_in = s_out;
        cell = next;
    }
}
