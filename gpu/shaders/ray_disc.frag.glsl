#version 430
// Ray-disc kernel of a leaf: one fragment per (disc, ray slice). The target is
// the leaf's discs in rows of disc_w (disc_h rows) stacked once per slice; the
// fragment loops over the slice's rays (at most RAYS_PER_SLICE) and sums the
// power of those that cross the disc from its front (the predicate of
// estimate.py, in float32, t measured from the clipped ray's entry point).
// The rays are read from the leaf's local copies (ray_gather.frag.glsl, in
// ray-list order); the list itself is read only on a crossing, for the energy.
// Defines: GROUPS (power channels in groups of 4).
uniform isampler2D disc_list;
uniform int disc_w;
uniform int disc_h;
uniform int dlist_w;          // the disc list texture's width (a power of two) and its log2
uniform int dlist_shift;
uniform int n_discs;
uniform isampler2D ray_list;
uniform int ray_w;
uniform int ray_shift;        // log2(ray_w)
uniform int n_rays;
uniform int slice0;           // first slice drawn by this pass
uniform int rays_per_slice;
uniform int data_w;
uniform int data_shift;       // log2(data_w): widths are powers of two, and
                              // integer division is scalar code on a CPU rasteriser
uniform sampler2D disc_c;     // centre
uniform sampler2D disc_n;     // normal + radius
uniform sampler2D ray_o;      // leaf-local: entry point + t_end
uniform sampler2D ray_d;      // leaf-local: direction + t_lo
uniform sampler2D energy[GROUPS];
layout(location = 0) out vec4 flux[GROUPS];

void main() {
    ivec2 p = ivec2(gl_FragCoord.xy);
    int slice = slice0 + p.y / disc_h;
    ivec2 dp = ivec2(p.x, p.y % disc_h);
    int k = dp.y * disc_w + dp.x;
    vec4 acc[GROUPS];
    for (int g = 0; g < GROUPS; ++g) acc[g] = vec4(0.0);
    if (k < n_discs) {
        int j = texelFetch(disc_list, ivec2(k & (dlist_w - 1), k >> dlist_shift), 0).r;
        ivec2 q = ivec2(j & (data_w - 1), j >> data_shift);
        vec3 c = texelFetch(disc_c, q, 0).xyz;
        vec4 nr = texelFetch(disc_n, q, 0);
        vec3 n = nr.xyz;
        float r2 = nr.w * nr.w;
        int a0 = slice * rays_per_slice;
        int a1 = min(a0 + rays_per_slice, n_rays);
        // Rays in the leaf-local texture are in list order, row by row; the row is fixed along a run.
        for (int a = a0; a < a1; ++a) {
            ivec2 la = ivec2(a & (ray_w - 1), a >> ray_shift);
            // Branch-free up to the (rare) crossing: on a CPU rasteriser every lane runs both sides of a
            // branch anyway. (dn = 0 gives t = inf or NaN, and every comparison below fails.)
            vec4 dw = texelFetch(ray_d, la, 0);
            vec4 ow = texelFetch(ray_o, la, 0);
            float dn = dot(dw.xyz, n);
            vec3 w = c - ow.xyz;
            float t = dot(w, n) / dn;
            vec3 e = t * dw.xyz - w;
            if ((dn < 0.0) && (t > dw.w) && (t <= ow.w) && (dot(e, e) <= r2)) {
                int i = texelFetch(ray_list, la, 0).r;
                ivec2 ri = ivec2(i & (data_w - 1), i >> data_shift);
                for (int g = 0; g < GROUPS; ++g) acc[g] += texelFetch(energy[g], ri, 0);
            }
        }
    }
    for (int g = 0; g < GROUPS; ++g) flux[g] = acc[g];
}
