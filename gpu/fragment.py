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
  the radius), the output position of each valid entry (prefix read off the
  pyramid), and the move (one point per entry, drawn at its position). The
  only read-back inside the traversal is the pyramid's top texel (count and
  largest radius, 8 bytes) that sizes the child's lists.
- At a leaf, one fragment per (disc, slice of at most ``rays_per_slice`` rays)
  loops over the slice's rays; at most ``slices_per_pass`` slices per draw, so
  big leaves take several passes. A vertex shader then scatters each partial
  sum (one point per disc and slice) to the disc's texel of the global result
  texture with additive float blending.
"""
from __future__ import annotations

import math
import time
from collections import defaultdict

import numpy as np

from .context import GPUUnavailable
from .prep import Prepared

MAXL = 14  # pyramid levels per axis


class _List:
    __slots__ = ("tex", "n", "w", "h")

    def __init__(self, tex, n, w, h):
        self.tex, self.n, self.w, self.h = tex, n, w, h


def _pow2ceil(n):
    return 1 << max(0, int(n - 1).bit_length())


class _Engine:
    def __init__(self, gc, prep: Prepared, *, data_width, list_width, rays_per_slice, slices_per_pass,
                 leaf_size, max_depth, profile, stats, reduce_factor):
        self.gc, self.ctx, self.mgl = gc, gc.ctx, gc.moderngl
        self.prep = prep
        self.DW = _pow2ceil(int(data_width))
        self.LW = _pow2ceil(int(list_width))
        self.rays_per_slice = int(rays_per_slice)
        self.slices_per_pass = int(slices_per_pass)
        self.leaf_size = int(leaf_size)
        self.max_depth = int(max_depth)
        self.factor = _pow2ceil(max(2, int(reduce_factor)))
        self.profile = profile
        self.stats = stats
        self.G = (prep.C + 3) // 4
        self._free = defaultdict(list)
        self._fbos = {}
        self._vaos = {}
        self._owned = []
        self.progs = {
            "disc_test": gc.program("quad.vert.glsl", "box_test.frag.glsl", KIND=0),
            "ray_test": gc.program("quad.vert.glsl", "box_test.frag.glsl", KIND=1),
            "reduce_x": gc.program("quad.vert.glsl", "reduce.frag.glsl", AXIS=0),
            "reduce_y": gc.program("quad.vert.glsl", "reduce.frag.glsl", AXIS=1),
            "prefix": gc.program("quad.vert.glsl", "prefix.frag.glsl", MAXL=MAXL),
            "compact": gc.program("compact.vert.glsl", "compact.frag.glsl"),
            "ray_disc": gc.program("quad.vert.glsl", "ray_disc.frag.glsl", GROUPS=self.G),
            "scatter": gc.program("scatter.vert.glsl", "scatter.frag.glsl", GROUPS=self.G),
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

    # -- the three-pass compaction ------------------------------------------
    def filtered(self, src: _List, test: str, uniforms: dict, phase: str):
        """The entries of src that pass `test`: (new list or None, count, max radius)."""
        ctx = self.ctx
        t0 = time.perf_counter()
        prog = self.progs[test]
        flags = self.tex(src.w, src.h, 2, "f4")
        self.fbo(flags).use()
        src.tex.use(0)
        self.set(prog, "list", 0)
        if test == "disc_test":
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
        self.timed(phase, t0)

        # Pass 1: counting pyramid, x then y, `factor` texels per step.
        t0 = time.perf_counter()
        F = self.factor
        lx, sx, fx = [flags], [1], []
        w, h = src.w, src.h
        rx = self.progs["reduce_x"]
        while w > 1:
            f = min(F, w)
            w = (w + f - 1) // f
            dst = self.tex(w, h, 2, "f4")
            self.fbo(dst).use()
            lx[-1].use(0)
            self.set(rx, "src", 0)
            self.set(rx, "factor", f)
            self.vao("reduce_x").render(self.mgl.TRIANGLE_STRIP, vertices=4)
            fx.append(f)
            sx.append(sx[-1] * f)
            lx.append(dst)
        ly, sy, fy = [lx[-1]], [1], []
        ry = self.progs["reduce_y"]
        while h > 1:
            f = F  # a power of two even when h is not (texels past the edge count 0)
            h = (h + f - 1) // f
            dst = self.tex(1, h, 2, "f4")
            self.fbo(dst).use()
            ly[-1].use(0)
            self.set(ry, "src", 0)
            self.set(ry, "factor", f)
            self.vao("reduce_y").render(self.mgl.TRIANGLE_STRIP, vertices=4)
            fy.append(f)
            sy.append(sy[-1] * f)
            ly.append(dst)
        self.stats["draws"] += len(lx) + len(ly) - 2
        self.timed("reduce_count_s", t0)
        t1 = time.perf_counter()
        top = np.frombuffer(ly[-1].read(), dtype=np.float32)
        self.stats["readback_s"] += time.perf_counter() - t1
        self.stats["readbacks"] += 1
        count, rmax = int(round(float(top[0]))), float(top[1])
        if count == 0:
            self.put(*lx, *ly[1:])
            self.timed("reduction_s", t0)
            return None, 0, 0.0
        nx, ny = len(fx), len(fy)
        if nx > MAXL or ny > MAXL:
            raise GPUUnavailable("list texture too large for the prefix pass")

        # Pass 2: output positions.
        t2 = time.perf_counter()
        pos = self.tex(src.w, src.h, 1, "i4")
        self.fbo(pos).use()
        pp = self.progs["prefix"]
        for l in range(MAXL):
            lx[min(l, len(lx) - 1)].use(l)
            ly[min(l, len(ly) - 1)].use(MAXL + l)
        pad = [1] * MAXL
        self.set(pp, "lx", list(range(MAXL)))
        self.set(pp, "ly", list(range(MAXL, 2 * MAXL)))
        sx = [v.bit_length() - 1 for v in sx]
        sy = [v.bit_length() - 1 for v in sy]
        self.set(pp, "sx", (sx[:nx] + pad)[:MAXL])
        self.set(pp, "fx", (fx + pad)[:MAXL])
        self.set(pp, "sy", (sy[:ny] + pad)[:MAXL])
        self.set(pp, "fy", (fy + pad)[:MAXL])
        self.set(pp, "nx", nx)
        self.set(pp, "ny", ny)
        self.vao("prefix").render(self.mgl.TRIANGLE_STRIP, vertices=4)
        self.timed("reduce_prefix_s", t2)
        t2 = time.perf_counter()

        # Pass 3: move every valid entry to its position.
        ow = min(self.LW, _pow2ceil(count))
        oh = math.ceil(count / ow)
        out = self.tex(ow, oh, 1, "i4")
        self.fbo(out).use()
        cp = self.progs["compact"]
        src.tex.use(0)
        pos.use(1)
        self.set(cp, "list", 0)
        self.set(cp, "posmap", 1)
        self.set(cp, "list_w", src.w)
        self.set(cp, "out_w", ow)
        self.set(cp, "out_h", oh)
        self.vao("compact").render(self.mgl.POINTS, vertices=src.n)
        self.stats["draws"] += 2
        self.timed("reduce_move_s", t2)
        self.put(*lx, *ly[1:], pos)
        self.timed("reduction_s", t0)
        return _List(out, count, ow, oh), count, rmax

    # -- leaves ---------------------------------------------------------------
    def leaf(self, rays: _List, discs: _List):
        ctx = self.ctx
        G = self.G
        S = math.ceil(rays.n / self.rays_per_slice)
        rd, sc = self.progs["ray_disc"], self.progs["scatter"]
        self.stats["leaves"] += 1
        self.stats["pair_tests"] += rays.n * discs.n
        for s0 in range(0, S, self.slices_per_pass):
            sp = min(self.slices_per_pass, S - s0)
            t0 = time.perf_counter()
            parts = [self.tex(discs.w, discs.h * sp, 4, "f4") for _ in range(G)]
            self.fbo(*parts).use()
            discs.tex.use(0)
            rays.tex.use(1)
            self.disc_c.use(2)
            self.disc_n.use(3)
            self.ray_o.use(4)
            self.ray_d.use(5)
            for g in range(G):
                self.energy[g].use(6 + g)
            for k, v in (("disc_list", 0), ("ray_list", 1), ("disc_c", 2), ("disc_n", 3), ("ray_o", 4),
                         ("ray_d", 5), ("energy", list(range(6, 6 + G)) if G > 1 else 6),
                         ("disc_w", discs.w), ("disc_h", discs.h), ("n_discs", discs.n),
                         ("ray_w", rays.w), ("n_rays", rays.n), ("slice0", s0),
                         ("rays_per_slice", self.rays_per_slice), ("data_w", self.DW),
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
            for g in range(G):
                parts[g].use(1 + g)
            for k, v in (("disc_list", 0), ("partial", list(range(1, 1 + G)) if G > 1 else 1),
                         ("disc_w", discs.w), ("disc_h", discs.h), ("n_discs", discs.n),
                         ("out_w", self.DW), ("out_h", self.result[0].height)):
                self.set(sc, k, v)
            self.vao("scatter").render(self.mgl.POINTS, vertices=discs.n * sp)
            ctx.disable(self.mgl.BLEND)
            self.stats["draws"] += 1
            self.put(*parts)
            self.timed("scatter_s", t0)

    # -- the depth-first octree -----------------------------------------------
    def node(self, lo, hi, rays: _List, discs: _List, depth):
        self.stats["nodes"] += 1
        self.stats["max_depth"] = max(self.stats["max_depth"], depth)
        if discs.n <= self.leaf_size or depth >= self.max_depth:
            self.leaf(rays, discs)
            return
        mid = ((lo + hi) * 0.5).astype(np.float32)
        mid64 = mid.astype(np.float64)
        for k in range(8):
            bits = ((k >> 0) & 1, (k >> 1) & 1, (k >> 2) & 1)
            clo = np.where(bits, mid64, lo)
            chi = np.where(bits, hi, mid64)
            cd, nd, rmax = self.filtered(discs, "disc_test",
                                         {"mid": tuple(float(x) for x in mid), "bits": bits}, "disc_node_s")
            if nd == 0:
                continue
            grow = rmax * (1 + 1e-5) + 1e-6 * self.scale
            cr, nr, _ = self.filtered(rays, "ray_test",
                                      {"box_lo": tuple(float(x) for x in clo - grow),
                                       "box_hi": tuple(float(x) for x in chi + grow)}, "ray_node_s")
            if nr:
                self.node(clo, chi, cr, cd, depth + 1)
                self.put(cr.tex)
            self.put(cd.tex)

    def run(self):
        p = self.prep
        G, DW = self.G, self.DW
        self.ray_o = self.upload(np.concatenate([p.o, p.t_end[:, None]], axis=1), 4, DW)
        self.ray_d = self.upload(np.concatenate([p.d, p.t_lo[:, None]], axis=1), 4, DW)
        P32 = np.zeros((p.N, 4 * G), np.float32)
        P32[:, :p.C] = p.P
        self.energy = [self.upload(P32[:, 4 * g:4 * g + 4], 4, DW) for g in range(G)]
        self.disc_c = self.upload(np.concatenate([p.c, np.zeros((p.M, 1), np.float32)], axis=1), 4, DW)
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
        # The root's rays: those that meet the discs' box grown by the largest radius.
        grow = float(p.r.max()) * (1 + 1e-5) + pad
        t0 = time.perf_counter()
        cr, nr, _ = self.filtered(rays, "ray_test", {"box_lo": tuple(float(x) for x in lo - grow),
                                                    "box_hi": tuple(float(x) for x in hi + grow)}, "ray_node_s")
        if nr:
            self.node(lo, hi, cr, discs, 0)
        t0 = time.perf_counter()
        out = np.zeros((p.M, 4 * G))
        for g in range(G):
            a = np.frombuffer(self.result[g].read(), dtype=np.float32).reshape(-1, 4)
            out[:, 4 * g:4 * g + 4] = a[:p.M]
        self.stats["final_readback_s"] = time.perf_counter() - t0
        return out[:, :p.C]


def run(gc, prep: Prepared, *, data_width=2048, list_width=1024, rays_per_slice=512, slices_per_pass=64,
        leaf_size=512, max_depth=12, reduce_factor=8, profile=False, timings=None):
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
    for k in ("ray_node_s", "disc_node_s", "ray_disc_s", "reduction_s", "scatter_s", "readback_s",
              "reduce_count_s", "reduce_prefix_s", "reduce_move_s"):
        stats.setdefault(k, 0.0)
    for k in ("draws", "readbacks", "leaves", "nodes", "max_depth", "pair_tests", "ray_disc_passes"):
        stats.setdefault(k, 0)
    eng = _Engine(gc, prep, data_width=data_width, list_width=list_width, rays_per_slice=rays_per_slice,
                  slices_per_pass=slices_per_pass, leaf_size=leaf_size, max_depth=max_depth, profile=profile,
                  stats=stats, reduce_factor=reduce_factor)
    t0 = time.perf_counter()
    try:
        return eng.run()
    except GPUUnavailable:
        raise
    except Exception as e:
        raise GPUUnavailable(f"fragment mode failed on {gc.renderer}: {type(e).__name__}: {e}") from e
    finally:
        stats["total_gpu_s"] = time.perf_counter() - t0
        eng.release()
