#version 330 core
// Ray-disc kernel of a leaf: one fragment per (group of DPF discs, ray slice).
// The target holds a chunk of the leaf's discs as groups: group x of the chunk
// tests discs disc0 + x + d * n_groups (d < DPF), so each ray read from the
// textures is tested against DPF discs held in registers (on a CPU rasteriser
// the two texelFetch gathers per ray cost more than the arithmetic). Groups sit
// in rows of tile_w, group_h rows per slice, slices stacked. The fragment loops
// over its slice's rays (at most rays_per_slice) and sums the power of those
// that cross a disc from its front (the predicate of estimate.py, in float32,
// t measured from the clipped ray's entry point). The rays are the leaf's local
// copies (ray_gather.frag.glsl, in ray-list order), their power too with
// LOCAL_ENERGY (else the list is read on a crossing, for the power: measured
// 1.7x slower on llvmpipe, the dependent fetch in the branch).
// With REACH, a disc's reach (disc_c.w) carries a segment on past its end by
// reach / max(-d.n, reach_min_cos); with CLIP, a crossing counts only on the
// disc's side of each of its CLIP clip chords, dot(p - c, u) <= D (disc_clip:
// the first chord (u, D), held in registers; disc_more: the other CLIP - 1 per
// disc in disc order, read only for a crossing inside the first).
// Defines: GROUPS (power channels in groups of 4), DPF (discs per fragment),
// LOCAL_ENERGY, REACH, CLIP.
uniform isampler2D disc_list;
uniform int dlist_w;          // the disc list texture's width (a power of two) and its log2
uniform int dlist_shift;
uniform int n_discs;          // discs of the whole leaf
uniform int disc0;            // first disc of this chunk
uniform int n_groups;         // groups in this chunk
uniform int tile_w;           // groups per row
uniform int group_h;          // rows per slice
uniform isampler2D ray_list;
uniform int ray_w;
uniform int ray_shift;        // log2(ray_w)
uniform int n_rays;
uniform int slice0;           // first slice drawn by this pass
uniform int rays_per_slice;
uniform int data_w;
uniform int data_shift;       // log2(data_w): widths are powers of two, and
                              // integer division is scalar code on a CPU rasteriser
uniform sampler2D disc_c;     // centre + reach
uniform sampler2D disc_clip;  // first clip chord (u, D), with CLIP
uniform sampler2D disc_more;  // the other chords, CLIP - 1 texels per disc, with CLIP > 1
uniform float reach_min_cos;
uniform sampler2D disc_n;     // normal + radius
uniform sampler2D ray_o;      // leaf-local: entry point + t_end
uniform sampler2D ray_d;      // leaf-local: direction + t_lo
uniform sampler2D energy[GROUPS];  // leaf-local with LOCAL_ENERGY, else global
// @include sampler_index.glsl
vec4 energy_at(int g, ivec2 q) { FETCH_ANY(energy, GROUPS, g, q) return vec4(0.0); }
layout(location = 0) out vec4 flux[GROUPS * DPF];

void main() {
    ivec2 p = ivec2(gl_FragCoord.xy);
    int slice = slice0 + p.y / group_h;
    int gi = (p.y % group_h) * tile_w + p.x;
    vec3 c[DPF];
    vec3 n[DPF];
    float r2[DPF];
#if REACH
    float reach[DPF];
#endif
#if CLIP
    vec4 cl[DPF];
#endif
#if CLIP > 1
    int jd[DPF];
#endif
    vec4 acc[GROUPS * DPF];
    for (int g = 0; g < GROUPS * DPF; ++g) acc[g] = vec4(0.0);
    bool any_disc = false;
    for (int d = 0; d < DPF; ++d) {
        int k = disc0 + gi + d * n_groups;
        // A missing disc (past the chunk's end) gets n = 0: dn = 0 then fails every comparison below.
        c[d] = vec3(0.0);
        n[d] = vec3(0.0);
        r2[d] = -1.0;
#if REACH
        reach[d] = 0.0;
#endif
#if CLIP
        cl[d] = vec4(0.0, 0.0, 0.0, 1e30);
#endif
#if CLIP > 1
        jd[d] = 0;
#endif
        if (gi < n_groups && k < n_discs) {
            int j = texelFetch(disc_list, ivec2(k & (dlist_w - 1), k >> dlist_shift), 0).r;
            ivec2 q = ivec2(j & (data_w - 1), j >> data_shift);
            vec4 cw = texelFetch(disc_c, q, 0);
            c[d] = cw.xyz;
#if REACH
            reach[d] = cw.w;
#endif
#if CLIP
            cl[d] = texelFetch(disc_clip, q, 0);
#endif
#if CLIP > 1
            jd[d] = j;
#endif
            vec4 nr = texelFetch(disc_n, q, 0);
            n[d] = nr.xyz;
            r2[d] = nr.w * nr.w;
            any_disc = true;
        }
    }
    if (any_disc) {
        int a0 = slice * rays_per_slice;
        int a1 = min(a0 + rays_per_slice, n_rays);
        for (int a = a0; a < a1; ++a) {
            ivec2 la = ivec2(a & (ray_w - 1), a >> ray_shift);
            // Branch-free up to the (rare) crossing: on a CPU rasteriser every lane runs both sides of a
            // branch anyway. (dn = 0 gives t = inf or NaN, and every comparison below fails.)
            vec4 dw = texelFetch(ray_d, la, 0);
            vec4 ow = texelFetch(ray_o, la, 0);
            for (int d = 0; d < DPF; ++d) {
                float dn = dot(dw.xyz, n[d]);
                vec3 w = c[d] - ow.xyz;
                float t = dot(w, n[d]) / dn;
                vec3 e = t * dw.xyz - w;
#if REACH
                float lim = ow.w + reach[d] / max(-dn, reach_min_cos);
#else
                float lim = ow.w;
#endif
#if CLIP
                bool side = dot(e, cl[d].xyz) <= cl[d].w;
#else
                bool side = true;
#endif
#if CLIP > 1
                if ((dn < 0.0) && (t > dw.w) && (t <= lim) && (dot(e, e) <= r2[d]) && side) {
                    for (int k = 0; k < CLIP - 1; ++k) {
                        int m = jd[d] * (CLIP - 1) + k;
                        vec4 ch = texelFetch(disc_more, ivec2(m & (data_w - 1), m >> data_shift), 0);
                        if (dot(e, ch.xyz) > ch.w) side = false;
                    }
                }
#endif
                if ((dn < 0.0) && (t > dw.w) && (t <= lim) && (dot(e, e) <= r2[d]) && side) {
#if LOCAL_ENERGY
                    for (int g = 0; g < GROUPS; ++g) acc[d * GROUPS + g] += energy_at(g, la);
#else
                    int i = texelFetch(ray_list, la, 0).r;
                    ivec2 ri = ivec2(i & (data_w - 1), i >> data_shift);
                    for (int g = 0; g < GROUPS; ++g) acc[d * GROUPS + g] += energy_at(g, ri);
#endif
                }
            }
        }
    }
    for (int g = 0; g < GROUPS * DPF; ++g) flux[g] = acc[g];
}
