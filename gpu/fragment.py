# SPDX-License-Identifier: GPL-3.0-or-later
"""``mode="fragment"``: the 2008 seed's design on moderngl.

- Rays in three RGBA32F textures (entry point + t_end, direction + t_lo,
  energy; energy is one texture per group of 4 power channels), discs in two
  (centre; normal + radius). Lists of the rays and discs of a node are R32I
  index textures.
- A depth-first octree built on demand: only the root-to-current-node path
  exists. A disc belongs to the child whose octant holds its centre (one
  fragment per disc: disc-box kernel); a ray goes to a child if its segment
  meets the child's box grown by the largest radius of the child's discs
  (one fragment per ray: ray-box kernel). Each (ray, disc) pair is therefore
  tested in exactly one leaf, the one holding the disc.
- Lists are compacted in three passes: a counting pyramid (sums, and maxima of
  the radius), the inclusive prefix of each entry read off the pyramid, and a
  gather (one fragment per output slot, a binary search over the prefixes). The
  only read-back inside the traversal is the pyramid's top texels (counts and
  largest radii of the eight children) that size the children's lists.
- A leaf's rays are copied into leaf-local textures in list order (origin,
  direction and, where the draw buffers allow, power), by the split's gather
  when the parent knows the child is a leaf.
- At a leaf, one fragment per (group of ``discs_per_fragment`` discs, slice of
  the leaf's rays) loops over the slice's rays, testing each against the
  group's discs held in registers: on a CPU rasteriser the ray fetches cost
  more than the arithmetic. The slices fill an even number of 64-row tile bands
  so the rasteriser's threads share the work; at most ``rows_per_pass`` rows
  per draw. A vertex shader then scatters each disc's sum over the pass's
  slices (one point per disc) to its texel of the global result texture with
  additive float blending.
"""
from __future__ import annotations

import math
import time
from collections import defaultdict

import numpy as np

from .context import GPUUnavailable
from .prep import Prepared



def _levels(n, f, clamp):
    """Reductions of the counting pyramid along an axis of n texels, ``f`` per step (x: min(f, w))."""
    k = 0
    while n > 1:
        n = (n + (min(f, n) if clamp else f) - 1) // (min(f, n) if clamp else f)
        k += 1
    return k


class _List:
    __slots__ = ("tex", "n", "w", "h", "rays")

    def __init__(self, tex, n, w, h, rays=None):
        self.tex, self.n, self.w, self.h = tex, n, w, h
        self.rays = rays  # a leaf's ray list: its rays' (origin, direction) copies in list order, or None

    def textures(self):
        return [self.tex] + list(self.rays or ())


def _pow2ceil(n):
    return 1 << max(0, int(n - 1).bit_length())


def _side(limits):
    """The largest power of two within the context's texture size and viewport."""
    side = min(int(limits.max_texture_size), int(limits.max_viewport))
    if side < 1:
        raise GPUUnavailable("the context reports no texture size")
    return 1 << (side.bit_length() - 1)


def _capacity(limits, data_width, list_width):
    """Rays (or discs) one engine run holds: a data or list texture's width times its rows."""
    side = _side(limits)
    return min(_pow2ceil(int(data_width)), _pow2ceil(int(list_width)), side) * side


def _chord_count(clip):
    """Clip chords per disc: 0 (no clip), or K of an (M, 4) or (M, K, 4) array."""
    if clip is None:
        return 0
    return 1 if np.ndim(clip) == 2 else int(np.shape(clip)[1])


def _subset(prep, rays, discs):
    """``prep`` with only the rays and discs of the slices given (same frame)."""
    import copy

    sub = copy.copy(prep)
    for name in ("o", "d", "t_lo", "t_end", "P", "keep"):
        setattr(sub, name, getattr(prep, name)[rays])
    for name in ("c", "n", "r", "reach", "clip"):
        a = getattr(prep, name)
        setattr(sub, name, None if a is None else a[discs])
    sub.N, sub.M = len(sub.o), len(sub.c)
    return sub


class _Engine:
    def __init__(self, gc, prep: Prepared, *, limits, data_width, list_width, rays_per_slice, rows_per_pass,
                 discs_per_fragment,
                 leaf_size, max_depth, profile, stats, reduce_factor, partial_splits=False):
        self.gc, self.ctx, self.mgl = gc, gc.ctx, gc.moderngl
        self.prep = prep
        # Every texture and viewport within the context's limits: widths and the row counts (checked by
        # run(), which pages rays and discs past them) at most the largest power of two they allow.
        side = _side(limits)
        self.DW = min(_pow2ceil(int(data_width)), side)
        self.LW = min(_pow2ceil(int(list_width)), side)
        self.rays_per_slice = int(rays_per_slice)
        self.min_rays_per_slice = max(1, min(16, self.rays_per_slice))
        self.TILE = min(64, side)  # llvmpipe's tile: the kernel's target is at most one tile wide
        self.rows_per_pass = min(_pow2ceil(max(int(rows_per_pass), 1)), side)
        self.limits = limits
        draw_buffers = int(limits.max_draw_buffers)
        self.leaf_size = int(leaf_size)
        self.partial_splits = bool(partial_splits)
        self.max_depth = int(max_depth)
        self.factor = _pow2ceil(max(2, int(reduce_factor)))
        # Pyramid levels per axis (base included) of the largest list, for the prefix pass's samplers.
        rows = math.ceil(max(prep.N, prep.M, 1) / self.LW)
        self.NL = max(_levels(self.LW, self.factor, True), _levels(rows, self.factor, False)) + 1
        units = int(limits.max_texture_units)
        if 4 * self.NL > units:
            raise GPUUnavailable(f"the prefix pass needs {4 * self.NL} texture units ({self.NL} pyramid levels "
                                 f"per axis), the context has {units}: raise reduce_factor or list_width")
        if 2 * self.NL > 16 and limits.gl_version < 400:
            raise GPUUnavailable(f"the prefix pass indexes {2 * self.NL} samplers per array; GLSL 3.30 shaders "
                                 "handle 16 (sampler_index.glsl): raise reduce_factor or list_width")
        self.profile = profile
        self.stats = stats
        # Per-disc reach (in the centre texture's w) and clip chord (a texture of its own), as in
        # estimate.py's predicate; the kernel is compiled without them when the bake has none.
        self.reach = prep.reach is not None
        self.nclip = _chord_count(prep.clip)
        self.clip = self.nclip > 0
        self.G = (prep.C + 3) // 4
        # Discs per fragment: each ray the kernel reads is tested against this many discs (outputs: one per
        # disc and power group, within the draw-buffer limit).
        self.dpf = max(1, min(int(discs_per_fragment), draw_buffers // self.G,
                              # the scatter reads G * dpf partial textures in its vertex shader
                              (int(limits.max_vertex_texture_units) - 1) // self.G))
        need = {"draw buffers (power groups of the scatter, the disc split's 4 outputs)": (max(self.G, 4),
                                                                                          draw_buffers),
                "vertex texture units (the scatter)": (1 + self.G * self.dpf, int(limits.max_vertex_texture_units)),
                "texture units (the ray-disc kernel)": (7 + self.G + (_chord_count(prep.clip) > 1), units)}
        for what, (n, have) in need.items():
            if n > have:
                raise GPUUnavailable(f"the fragment mode needs {n} {what} for {prep.C} power channels; the "
                                     f"context has {have}")
        # A leaf's local ray copies carry the rays' power too where the split's gather has outputs for it
        # (index, origin, direction + G powers <= 8 draw buffers): the kernel then reads the power of a
        # crossing ray at the ray's own texel, not through the ray list (1.7x faster on llvmpipe).
        self.local_energy = 3 + self.G <= draw_buffers
        self.n_local = 2 + (self.G if self.local_energy else 0)
        local = dict(GROUPS=self.G, LOCAL_ENERGY=int(self.local_energy))
        self._free = defaultdict(list)
        self._fbos = {}
        self._vaos = {}
        self._owned = []
        V = limits.glsl_version
        self.progs = {
            "disc_split": gc.program("quad.vert.glsl", "split_test.frag.glsl", version=V, KIND=0),
            "ray_split": gc.program("quad.vert.glsl", "split_test.frag.glsl", version=V, KIND=1),
            "reduce_x2": gc.program("quad.vert.glsl", "reduce_mrt.frag.glsl", version=V, AXIS=0, NT=2, NSUM=2),
            "reduce_y2": gc.program("quad.vert.glsl", "reduce_mrt.frag.glsl", version=V, AXIS=1, NT=2, NSUM=2),
            "reduce_x4": gc.program("quad.vert.glsl", "reduce_mrt.frag.glsl", version=V, AXIS=0, NT=4, NSUM=2),
            "reduce_y4": gc.program("quad.vert.glsl", "reduce_mrt.frag.glsl", version=V, AXIS=1, NT=4, NSUM=2),
            "prefix": gc.program("quad.vert.glsl", "prefix_mrt.frag.glsl", version=V, NL=self.NL),
            "gather": gc.program("quad.vert.glsl", "gather.frag.glsl", version=V),
            "gather_rays": gc.program("quad.vert.glsl", "gather.frag.glsl", version=V, WITH_RAYS=1, **local),
            "ray_gather": gc.program("quad.vert.glsl", "ray_gather.frag.glsl", version=V, **local),
            "ray_disc": gc.program("quad.vert.glsl", "ray_disc.frag.glsl", version=V, DPF=self.dpf,
                                   REACH=int(self.reach), CLIP=self.nclip, **local),
            "scatter": gc.program("scatter.vert.glsl", "scatter.frag.glsl", version=V, GROUPS=self.G, DPF=self.dpf),
        }

    # -- resources ---------------------------------------------------------
    def tex(self, w, h, comps, dtype, data=None):
        key = (w, h, comps, dtype)
        if data is None and self._free[key]:
            return self._free[key].pop()
        t = self.ctx.texture((w, h), comps, data, dtype=dtype)
        t.filter = (self.mgl.NEAREST, self.mgl.NEAREST)
        t.repeat_x = t.repeat_y = False
        self._owned.append(t)
        return t

    def put(self, *texs):
        for t in texs:
            if t is not None:
                self._free[(t.width, t.height, t.components, t.dtype)].append(t)

    def fbo(self, *texs):
        key = tuple(t.glo for t in texs)
        f = self._fbos.get(key)
        if f is None:
            f = self.ctx.framebuffer(color_attachments=list(texs))
            self._fbos[key] = f
        return f

    def vao(self, name):
        v = self._vaos.get(name)
        if v is None:
            v = self.ctx.vertex_array(self.progs[name], [])
            self._vaos[name] = v
        return v

    def release(self):
        for v in self._vaos.values():
            v.release()
        for f in self._fbos.values():
            f.release()
        for t in self._owned:
            t.release()

    def upload(self, rows, comps, width):
        """A (width x h) texture holding rows (n x comps float32) in row-major order."""
        n = len(rows)
        h = max(1, math.ceil(n / width))
        buf = np.zeros((h * width, comps), np.float32)
        buf[:n] = rows
        return self.tex(width, h, comps, "f4", buf.tobytes())

    def new_list(self, indices):
        n = len(indices)
        w = min(self.LW, _pow2ceil(max(n, 1)))
        h = max(1, math.ceil(n / w))
        buf = np.zeros(w * h, np.int32)
        buf[:n] = indices
        return _List(self.tex(w, h, 1, "i4", buf.tobytes()), n, w, h)

    @staticmethod
    def set(prog, name, value):
        try:
            prog[name].value = value
        except KeyError:
            pass

    def timed(self, phase, t0):
        if self.profile:
            self.ctx.finish()
        self.stats[phase] = self.stats.get(phase, 0.0) + time.perf_counter() - t0

    def bind_energy(self, prog, unit, texs=None):
        """Bind the power textures (the global ones unless given) from ``unit`` on, as prog's ``energy``."""
        texs = self.energy if texs is None else texs
        for g, t in enumerate(texs):
            t.use(unit + g)
        self.set(prog, "energy", list(range(unit, unit + len(texs))) if len(texs) > 1 else unit)

    # -- the three-pass compaction, eight children at once -------------------
    def pyramid(self, base, nsum):
        """Counting pyramids of the textures ``base`` (first ``nsum`` summed, the rest maxed), x then y.

        Returns (lx, ly, fx, fy, sx, sy): lx[t] and ly[t] the levels of texture t (lx[t][0] = base[t],
        ly[t][0] = lx[t][-1], the row totals), the factors and strides (entries per block) of each level.
        """
        lx, fx, sx = self._reduce_axis([[b] for b in base], "x")
        ly, fy, sy = self._reduce_axis([[x[-1]] for x in lx], "y")
        self.stats["draws"] += len(fx) + len(fy)
        return lx, ly, fx, fy, sx, sy

    def _reduce_axis(self, levels, axis):
        """Reduce the last level of each texture's list along ``axis`` until it is 1 texel wide (x) or high
        (y), `factor` texels per step; returns (levels, factors, strides)."""
        NT = len(levels)
        F = self.factor
        w, h = levels[0][-1].width, levels[0][-1].height
        prog = self.progs[f"reduce_{axis}{NT}"]
        fs, ss = [], [1]
        while (w if axis == "x" else h) > 1:
            if axis == "x":
                f = min(F, w)
                w = (w + f - 1) // f
            else:
                f = F  # a power of two even when h is not (texels past the edge count 0)
                h = (h + f - 1) // f
            dst = [self.tex(w, h, 4, "f4") for _ in range(NT)]
            self.fbo(*dst).use()
            for t in range(NT):
                levels[t][-1].use(t)
            self.set(prog, "src", list(range(NT)))
            self.set(prog, "factor", f)
            self.vao(f"reduce_{axis}{NT}").render(self.mgl.TRIANGLE_STRIP, vertices=4)
            fs.append(f)
            ss.append(ss[-1] * f)
            for t in range(NT):
                levels[t].append(dst[t])
        return levels, fs, ss

    def split(self, src: _List, kind: str, uniforms: dict, phase: str, leaf_mask: int = 0):
        """The entries of src that go to each of the eight children: ([list or None] * 8, counts, max radii).

        One test pass writes eight flags per entry (and, for discs, the radius in its child's channel);
        the pyramids count all children at once; one read-back of their tops sizes the children; one
        prefix pass gives every entry its inclusive prefix per child; one gather pass per non-empty
        child builds its list (and, for the rays of a child in ``leaf_mask``, their leaf-local copies).
        """
        t0 = time.perf_counter()
        test = "disc_split" if kind == "disc" else "ray_split"
        prog = self.progs[test]
        NT = 4 if kind == "disc" else 2
        flags = [self.tex(src.w, src.h, 4, "f4") for _ in range(NT)]
        self.fbo(*flags).use()
        src.tex.use(0)
        self.set(prog, "list", 0)
        if kind == "disc":
            self.disc_c.use(1)
            self.disc_n.use(2)
        else:
            self.ray_o.use(1)
            self.ray_d.use(2)
        self.set(prog, "data0", 1)
        self.set(prog, "data1", 2)
        self.set(prog, "list_w", src.w)
        self.set(prog, "count", src.n)
        self.set(prog, "data_w", self.DW)
        self.set(prog, "data_shift", self.DW.bit_length() - 1)
        for k, v in uniforms.items():
            self.set(prog, k, v)
        self.vao(test).render(self.mgl.TRIANGLE_STRIP, vertices=4)
        self.stats["draws"] += 1
        self.stats["in_" + kind] = self.stats.get("in_" + kind, 0) + src.n
        self.timed(phase, t0)

        # Pass 1: counting pyramids.
        t0 = time.perf_counter()
        lx, ly, fx, fy, sx, sy = self.pyramid(flags, 2)
        self.timed("reduce_count_s", t0)
        t1 = time.perf_counter()
        top = np.concatenate([np.frombuffer(ly[t][-1].read(), dtype=np.float32) for t in range(NT)])
        self.stats["readback_s"] += time.perf_counter() - t1
        self.stats["readbacks"] += 1
        counts = [int(round(float(x))) for x in top[:8]]
        rmax = [float(x) for x in top[8:16]] if kind == "disc" else [0.0] * 8
        self.stats["out_" + kind] = self.stats.get("out_" + kind, 0) + sum(counts)
        levels = [lv for t in range(NT) for lv in lx[t][1:] + ly[t][1:]]
        if sum(counts) == 0:
            self.put(*flags, *levels)
            self.timed("reduction_s", t0)
            return [None] * 8, counts, rmax
        nx, ny = len(fx), len(fy)
        NL = self.NL
        if nx >= NL or ny >= NL:
            raise GPUUnavailable("list texture too large for the prefix pass")

        # Pass 2: inclusive prefixes, two sets of four children.
        t2 = time.perf_counter()
        pre = [self.tex(src.w, src.h, 4, "f4") for _ in range(2)]
        self.fbo(*pre).use()
        pp = self.progs["prefix"]
        for st in range(2):
            for l in range(NL):
                lx[st][min(l, nx)].use(st * NL + l)
                ly[st][min(l, ny)].use(2 * NL + st * NL + l)
        pad = [1] * NL
        self.set(pp, "lx", list(range(2 * NL)))
        self.set(pp, "ly", list(range(2 * NL, 4 * NL)))
        lsx = [v.bit_length() - 1 for v in sx]
        lsy = [v.bit_length() - 1 for v in sy]
        self.set(pp, "sx", (lsx[:nx] + pad)[:NL])
        self.set(pp, "fx", (fx + pad)[:NL])
        self.set(pp, "sy", (lsy[:ny] + pad)[:NL])
        self.set(pp, "fy", (fy + pad)[:NL])
        self.set(pp, "nx", nx)
        self.set(pp, "ny", ny)
        self.vao("prefix").render(self.mgl.TRIANGLE_STRIP, vertices=4)
        self.stats["draws"] += 1
        self.put(*flags, *levels)
        self.timed("reduce_prefix_s", t2)

        # Pass 3: gather each non-empty child's list.
        t2 = time.perf_counter()
        out = [None] * 8
        for k in range(8):
            if counts[k] == 0:
                continue
            with_rays = kind == "ray" and (leaf_mask >> k) & 1
            gp = self.progs["gather_rays" if with_rays else "gather"]
            ow = min(self.LW, _pow2ceil(counts[k]))
            oh = math.ceil(counts[k] / ow)
            dst = self.tex(ow, oh, 1, "i4")
            rays = tuple(self.tex(ow, oh, 4, "f4") for _ in range(self.n_local)) if with_rays else None
            self.fbo(dst, *(rays or ())).use()
            src.tex.use(0)
            pre[k // 4].use(1)
            uni = {"list": 0, "pre": 1, "list_w": src.w, "list_shift": src.w.bit_length() - 1, "n_src": src.n,
                   "chan": k % 4, "out_w": ow, "count": counts[k]}
            if with_rays:
                self.ray_o.use(2)
                self.ray_d.use(3)
                uni.update(ray_o=2, ray_d=3, data_w=self.DW, data_shift=self.DW.bit_length() - 1)
                if self.local_energy:
                    self.bind_energy(gp, 4)
            for name, v in uni.items():
                self.set(gp, name, v)
            self.vao("gather_rays" if with_rays else "gather").render(self.mgl.TRIANGLE_STRIP, vertices=4)
            self.stats["draws"] += 1
            out[k] = _List(dst, counts[k], ow, oh, rays)
        self.put(*pre)
        self.timed("reduce_move_s", t2)
        self.timed("reduction_s", t0)
        return out, counts, rmax

    # -- leaves ---------------------------------------------------------------
    def slicing(self, n_rays, gh):
        """(slices, rays per slice, slices per pass) for a leaf chunk whose slices are ``gh`` rows high.

        A CPU rasteriser hands out 64 x 64 tiles to its threads; the chunk is one tile wide, so the rows
        are what spreads a leaf over the threads. The slice count is rounded to fill an even number of
        tile bands (two at least), so two threads get equal work, unless that would take slices shorter
        than ``min_rays_per_slice`` rays.
        """
        T = self.TILE
        s0 = math.ceil(n_rays / self.rays_per_slice)
        bands = max(2, math.ceil(gh * s0 / T))
        bands += bands % 2
        S = max(1, (bands * T) // gh)
        S = max(1, min(S, n_rays // self.min_rays_per_slice))
        rps = math.ceil(n_rays / S)
        S = math.ceil(n_rays / rps)
        return S, rps, max(1, self.rows_per_pass // gh)

    def leaf(self, rays: _List, discs: _List):
        ctx = self.ctx
        rd, sc = self.progs["ray_disc"], self.progs["scatter"]
        self.stats["leaves"] += 1
        self.stats["pair_tests"] += rays.n * discs.n
        # The leaf's rays in list order, so the kernel's inner loop reads them without indirection: made by
        # the split's gather when the parent knew this child would be a leaf, else here.
        own = rays.rays is None
        if own:
            t0 = time.perf_counter()
            local = [self.tex(rays.w, rays.h, 4, "f4") for _ in range(self.n_local)]
            self.fbo(*local).use()
            rg = self.progs["ray_gather"]
            rays.tex.use(0)
            self.ray_o.use(1)
            self.ray_d.use(2)
            if self.local_energy:
                self.bind_energy(rg, 3)
            for k, v in (("list", 0), ("ray_o", 1), ("ray_d", 2), ("list_w", rays.w), ("count", rays.n),
                         ("data_w", self.DW), ("data_shift", self.DW.bit_length() - 1)):
                self.set(rg, k, v)
            self.vao("ray_gather").render(self.mgl.TRIANGLE_STRIP, vertices=4)
            self.stats["draws"] += 1
            self.timed("ray_disc_s", t0)  # the leaf's ray copy counts as part of the ray-disc phase
        else:
            local = rays.rays
        lo_t, ld_t = local[:2]
        D, G = self.dpf, self.G
        TW, RM = self.TILE, self.rows_per_pass
        chunk = D * TW * RM  # discs per chunk: its groups fit one pass's rows at one slice each
        for c0 in range(0, discs.n, chunk):
            cn = min(chunk, discs.n - c0)
            ng = math.ceil(cn / D)
            gh = math.ceil(ng / TW)      # rows per slice
            tw = math.ceil(ng / gh)      # groups per row: at most one rasteriser tile wide
            S, rps, sp = self.slicing(rays.n, gh)
            for s0 in range(0, S, sp):
                np_ = min(sp, S - s0)
                t0 = time.perf_counter()
                parts = [self.tex(TW, RM, 4, "f4") for _ in range(G * D)]
                fbo = self.fbo(*parts)
                fbo.viewport = (0, 0, tw, gh * np_)
                fbo.use()
                discs.tex.use(0)
                rays.tex.use(1)
                self.disc_c.use(2)
                self.disc_n.use(3)
                if self.clip:
                    self.disc_u.use(6 + G)
                    self.set(rd, "disc_clip", 6 + G)
                if self.nclip > 1:
                    self.disc_more.use(7 + G)
                    self.set(rd, "disc_more", 7 + G)
                self.set(rd, "reach_min_cos", self.prep.reach_min_cos)
                lo_t.use(4)
                ld_t.use(5)
                self.bind_energy(rd, 6, local[2:] if self.local_energy else self.energy)
                for k, v in (("disc_list", 0), ("ray_list", 1), ("disc_c", 2), ("disc_n", 3), ("ray_o", 4),
                             ("ray_d", 5),
                             ("n_discs", discs.n), ("disc0", c0), ("n_groups", ng), ("tile_w", tw),
                             ("group_h", gh), ("dlist_w", discs.w), ("dlist_shift", discs.w.bit_length() - 1),
                             ("ray_w", rays.w), ("n_rays", rays.n), ("slice0", s0),
                             ("rays_per_slice", rps), ("data_w", self.DW),
                             ("ray_shift", rays.w.bit_length() - 1), ("data_shift", self.DW.bit_length() - 1)):
                    self.set(rd, k, v)
                self.vao("ray_disc").render(self.mgl.TRIANGLE_STRIP, vertices=4)
                self.stats["draws"] += 1
                self.stats["ray_disc_passes"] += 1
                self.timed("ray_disc_s", t0)

                t0 = time.perf_counter()
                self.result_fbo.use()
                ctx.enable(self.mgl.BLEND)
                discs.tex.use(0)
                for t, tex in enumerate(parts):
                    tex.use(1 + t)
                for k, v in (("disc_list", 0), ("partial", list(range(1, 1 + G * D)) if G * D > 1 else 1),
                             ("disc0", c0), ("n_groups", ng), ("tile_w", tw), ("group_h", gh),
                             ("n_slices", np_), ("dlist_w", discs.w), ("dlist_shift", discs.w.bit_length() - 1),
                             ("out_w", self.DW), ("out_h", self.result[0].height)):
                    self.set(sc, k, v)
                self.vao("scatter").render(self.mgl.POINTS, vertices=cn)
                ctx.disable(self.mgl.BLEND)
                self.stats["draws"] += 1
                self.put(*parts)
                self.timed("scatter_s", t0)
        if own:
            self.put(*local)

    # -- the depth-first octree -----------------------------------------------
    def node(self, lo, hi, rays: _List, discs: _List, depth):
        self.stats["nodes"] += 1
        self.stats["max_depth"] = max(self.stats["max_depth"], depth)
        if discs.n <= self.leaf_size or depth >= self.max_depth:
            self.leaf(rays, discs)
            return
        # Split along all three axes (an octree node), or, with partial_splits, when fewer splits bring the
        # node's discs down to the leaf size (the bottom of the tree), along only the longest one or two:
        # leaves then keep close to leaf_size instead of dropping 8x below it. Unsplit axes get mid = +inf
        # (every centre in the lower half: those children stay empty). Off by default: on llvmpipe at
        # 1e5 x 1e6 it cut the ray-disc tests by 30-40% (leaf sizes 100-150) but took 15-30% longer, the
        # extra leaves' small draws using the rasteriser's threads badly.
        axes = 3
        if self.partial_splits:
            axes = min(3, max(1, math.ceil(math.log2(discs.n / self.leaf_size))))
        split = np.zeros(3, bool)
        split[np.argsort(-(hi - lo), kind="stable")[:axes]] = True
        mid64 = np.where(split, (lo + hi) * 0.5, np.inf).astype(np.float32).astype(np.float64)
        mid = tuple(float(x) if np.isfinite(x) else 3.0e38 for x in mid64)
        dl, dn, rmax = self.split(discs, "disc", {"mid": mid}, "disc_node_s")
        boxes_lo, boxes_hi, child = [], [], []
        for k in range(8):
            bits = np.array([(k >> 0) & 1, (k >> 1) & 1, (k >> 2) & 1], bool)
            clo = np.where(split & bits, mid64, lo)
            chi = np.where(split & ~bits, mid64, hi)
            child.append((clo, chi))
            grow = rmax[k] * (1 + 1e-5) + 1e-6 * self.scale
            boxes_lo.append(tuple(float(x) for x in clo - grow))
            boxes_hi.append(tuple(float(x) for x in chi + grow))
        active = sum(1 << k for k in range(8) if dn[k] > 0)
        leaves = sum(1 << k for k in range(8)
                     if 0 < dn[k] and (dn[k] <= self.leaf_size or depth + 1 >= self.max_depth))
        rl, rn, _ = self.split(rays, "ray", {"box_lo": boxes_lo, "box_hi": boxes_hi, "child_mask": active,
                                             "extra_end": float(self.prep.extra_end)},
                               "ray_node_s", leaf_mask=leaves)
        for k in range(8):
            if dn[k] and rn[k]:
                self.node(child[k][0], child[k][1], rl[k], dl[k], depth + 1)
        self.put(*[t for x in dl + rl if x is not None for t in x.textures()])

    def run(self):
        p = self.prep
        G, DW = self.G, self.DW
        self.ray_o = self.upload(np.concatenate([p.o, p.t_end[:, None]], axis=1), 4, DW)
        self.ray_d = self.upload(np.concatenate([p.d, p.t_lo[:, None]], axis=1), 4, DW)
        P32 = np.zeros((p.N, 4 * G), np.float32)
        P32[:, :p.C] = p.P
        self.energy = [self.upload(P32[:, 4 * g:4 * g + 4], 4, DW) for g in range(G)]
        reach = np.zeros((p.M, 1), np.float32) if p.reach is None else p.reach.astype(np.float32)[:, None]
        self.disc_c = self.upload(np.concatenate([p.c, reach], axis=1), 4, DW)
        if self.clip:
            chords = np.asarray(p.clip, np.float32).reshape(p.M, self.nclip, 4)
            self.disc_u = self.upload(chords[:, 0], 4, DW)
            if self.nclip > 1:  # the other chords, nclip - 1 texels per disc in disc order
                self.disc_more = self.upload(chords[:, 1:].reshape(-1, 4), 4, DW)
        self.disc_n = self.upload(np.concatenate([p.n, p.r[:, None]], axis=1), 4, DW)
        hM = max(1, math.ceil(p.M / DW))
        self.result = [self.tex(DW, hM, 4, "f4", np.zeros(DW * hM * 4, np.float32).tobytes()) for _ in range(G)]
        self.result_fbo = self.fbo(*self.result)
        ctx = self.ctx
        ctx.disable(self.mgl.DEPTH_TEST | self.mgl.CULL_FACE)
        ctx.blend_func = (self.mgl.ONE, self.mgl.ONE)
        ctx.blend_equation = self.mgl.FUNC_ADD
        lo = p.c.astype(np.float64).min(axis=0)
        hi = p.c.astype(np.float64).max(axis=0)
        self.scale = float(max((hi - lo).max(), 1e-9))
        pad = 1e-6 * self.scale
        lo, hi = lo - pad, hi + pad
        rays = self.new_list(np.arange(p.N, dtype=np.int32))
        discs = self.new_list(np.arange(p.M, dtype=np.int32))
        # The root's rays are all the prepared ones: prep.py already dropped the rays that miss the discs'
        # box (in float64; a float32 box test here would only drop rays the leaves reject anyway).
        if p.N:
            self.node(lo, hi, rays, discs, 0)
        t0 = time.perf_counter()
        out = np.zeros((p.M, 4 * G))
        for g in range(G):
            a = np.frombuffer(self.result[g].read(), dtype=np.float32).reshape(-1, 4)
            out[:, 4 * g:4 * g + 4] = a[:p.M]
        self.stats["final_readback_s"] = time.perf_counter() - t0
        return out[:, :p.C]


def run(gc, prep: Prepared, *, limits=None, data_width=2048, list_width=1024, rays_per_slice=128, rows_per_pass=256,
        discs_per_fragment=4,
        leaf_size=512, max_depth=12, reduce_factor=8, partial_splits=False, profile=False, timings=None):
    """Fragment-mode flux; ``timings`` (a dict) receives per-phase seconds and counters.

    With ``profile=True`` every phase ends with ``ctx.finish()`` so the per-phase
    times are wall times of the GPU work; otherwise only read-backs synchronise.
    """
    M, C, N = prep.M, prep.C, prep.N
    if N == 0 or M == 0:
        return np.zeros((M, C))
    if max(N, M) >= 1 << 24:
        # The counting pyramid holds counts in float32 (exact below 2^24).
        raise GPUUnavailable(f"fragment mode handles fewer than 2^24 rays and discs (got {N} rays, {M} discs); "
                             "use mode='compute'")
    stats = timings if timings is not None else {}
    limits = limits or gc.limits
    cap = _capacity(limits, data_width, list_width)
    cap_discs = cap // max(1, _chord_count(prep.clip) - 1)  # the extra chords' texture holds K - 1 per disc
    if N > cap or M > cap_discs:
        # Past the textures' size: page the rays and the discs, each page one run of the engine.
        out = np.zeros((M, C))
        kw = dict(data_width=data_width, list_width=list_width, rays_per_slice=rays_per_slice,
                  rows_per_pass=rows_per_pass, discs_per_fragment=discs_per_fragment, leaf_size=leaf_size,
                  max_depth=max_depth, reduce_factor=reduce_factor, partial_splits=partial_splits,
                  profile=profile)
        for m0 in range(0, M, cap_discs):
            for n0 in range(0, N, cap):
                sub = _subset(prep, slice(n0, n0 + cap), slice(m0, m0 + cap_discs))
                out[m0:m0 + cap_discs] += run(gc, sub, limits=limits, timings=stats, **kw)
                stats["texture_pages"] = stats.get("texture_pages", 0) + 1
        return out
    for k in ("ray_node_s", "disc_node_s", "ray_disc_s", "reduction_s", "scatter_s", "readback_s",
              "reduce_count_s", "reduce_prefix_s", "reduce_move_s"):
        stats.setdefault(k, 0.0)
    for k in ("draws", "readbacks", "leaves", "nodes", "max_depth", "pair_tests", "ray_disc_passes"):
        stats.setdefault(k, 0)
    eng = _Engine(gc, prep, limits=limits, data_width=data_width, list_width=list_width, rays_per_slice=rays_per_slice,
                  rows_per_pass=rows_per_pass, discs_per_fragment=discs_per_fragment, leaf_size=leaf_size, max_depth=max_depth, profile=profile,
                  stats=stats, reduce_factor=reduce_factor, partial_splits=partial_splits)
    t0 = time.perf_counter()
    try:
        return eng.run()
    except GPUUnavailable:
        raise
    except Exception as e:
        raise GPUUnavailable(f"fragment mode failed on {gc.renderer}: {type(e).__name__}: {e}") from e
    finally:
        stats["total_gpu_s"] = time.perf_counter() - t0
        stats["textures_made"] = len(eng._owned)
        stats["framebuffers_made"] = len(eng._fbos)
        eng.release()
