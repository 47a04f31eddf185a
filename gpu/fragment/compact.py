# SPDX-License-Identifier: GPL-3.0-or-later
"""The list compactor: a node's list split into its eight children's lists in three passes.

Input: the node's list (``NodeList``) and the flag textures a child test wrote
at each entry's place (two RGBA32F targets: a 0/1 flag per child, children
0-3 and 4-7; for discs two more with the radius in its child's channel).
Output: the eight children's lists (None where empty), their counts and the
largest radius of each child's discs.

1. counting pyramids (``reduce_mrt.frag.glsl``): the flags summed, the radii
   maxed, ``plan.factor`` texels per step, along x then y; one read-back of
   their top texels gives the counts and radii;
2. the inclusive prefix per child of every entry, read off the pyramids
   (``prefix_mrt.frag.glsl``);
3. a gather per non-empty child (``gather.frag.glsl``): one fragment per
   output slot, a binary search over the prefixes; for the rays of a child
   in ``leaf_mask`` it also writes their leaf-local copies.
"""
from __future__ import annotations

import math
import time

import numpy as np

from ..context import GPUUnavailable
from .plan import pow2ceil
from .textures import NodeList


class Compactor:
    def __init__(self, pool, progs, plan, clock, data):
        self.pool, self.progs, self.plan, self.clock, self.data = pool, progs, plan, clock, data

    def pyramid(self, base):
        """Counting pyramids of the textures ``base`` (the first 2 summed, the rest maxed), x then y.

        Returns (lx, ly, fx, fy, sx, sy): lx[t] and ly[t] the levels of texture t (lx[t][0] = base[t],
        ly[t][0] = lx[t][-1], the row totals), the factors and strides (entries per block) of each level.
        """
        lx, fx, sx = self._reduce_axis([[b] for b in base], "x")
        ly, fy, sy = self._reduce_axis([[x[-1]] for x in lx], "y")
        self.clock.add("draws", len(fx) + len(fy))
        return lx, ly, fx, fy, sx, sy

    def _reduce_axis(self, levels, axis):
        """Reduce the last level of each texture's list along ``axis`` until it is 1 texel wide (x) or high
        (y), `factor` texels per step; returns (levels, factors, strides)."""
        NT = len(levels)
        F = self.plan.factor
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
            dst = [self.pool.tex(w, h, 4, "f4") for _ in range(NT)]
            self.pool.fbo(*dst).use()
            for t in range(NT):
                levels[t][-1].use(t)
            prog.set("src", list(range(NT)))
            prog.set("factor", f)
            prog.render(self.pool.mgl.TRIANGLE_STRIP, 4)
            fs.append(f)
            ss.append(ss[-1] * f)
            for t in range(NT):
                levels[t].append(dst[t])
        return levels, fs, ss

    def compact(self, src: NodeList, flags, kind: str, leaf_mask: int = 0):
        """([NodeList or None] * 8, counts, max radii) of the children of ``src`` flagged in ``flags``.

        ``flags``: 4 textures for discs (flags, then radii), 2 for rays; given back to the pool here.
        """
        pool, stats, clock, plan = self.pool, self.clock.stats, self.clock, self.plan
        NT = len(flags)
        # Pass 1: counting pyramids.
        t0 = time.perf_counter()
        lx, ly, fx, fy, sx, sy = self.pyramid(flags)
        clock.timed("reduce_count_s", t0)
        t1 = time.perf_counter()
        top = np.concatenate([np.frombuffer(ly[t][-1].read(), dtype=np.float32) for t in range(NT)])
        stats["readback_s"] += time.perf_counter() - t1
        stats["readbacks"] += 1
        counts = [int(round(float(x))) for x in top[:8]]
        rmax = [float(x) for x in top[8:16]] if kind == "disc" else [0.0] * 8
        clock.add("out_" + kind, sum(counts))
        levels = [lv for t in range(NT) for lv in lx[t][1:] + ly[t][1:]]
        if sum(counts) == 0:
            pool.put(*flags, *levels)
            clock.timed("reduction_s", t0)
            return [None] * 8, counts, rmax
        nx, ny = len(fx), len(fy)
        NL = plan.NL
        if nx >= NL or ny >= NL:
            raise GPUUnavailable("list texture too large for the prefix pass")

        # Pass 2: inclusive prefixes, two sets of four children.
        t2 = time.perf_counter()
        pre = [pool.tex(src.w, src.h, 4, "f4") for _ in range(2)]
        pool.fbo(*pre).use()
        pp = self.progs["prefix"]
        for st in range(2):
            for l in range(NL):
                lx[st][min(l, nx)].use(st * NL + l)
                ly[st][min(l, ny)].use(2 * NL + st * NL + l)
        pad = [1] * NL
        lsx = [v.bit_length() - 1 for v in sx]
        lsy = [v.bit_length() - 1 for v in sy]
        pp.set_all({"lx": list(range(2 * NL)), "ly": list(range(2 * NL, 4 * NL)),
                    "sx": (lsx[:nx] + pad)[:NL], "fx": (fx + pad)[:NL],
                    "sy": (lsy[:ny] + pad)[:NL], "fy": (fy + pad)[:NL], "nx": nx, "ny": ny})
        pp.render(pool.mgl.TRIANGLE_STRIP, 4)
        stats["draws"] += 1
        pool.put(*flags, *levels)
        clock.timed("reduce_prefix_s", t2)

        # Pass 3: gather each non-empty child's list.
        t2 = time.perf_counter()
        out = [None] * 8
        data = self.data
        for k in range(8):
            if counts[k] == 0:
                continue
            with_rays = kind == "ray" and (leaf_mask >> k) & 1
            gp = self.progs["gather_rays" if with_rays else "gather"]
            ow = min(plan.LW, pow2ceil(counts[k]))
            oh = math.ceil(counts[k] / ow)
            dst = pool.tex(ow, oh, 1, "i4")
            rays = tuple(pool.tex(ow, oh, 4, "f4") for _ in range(plan.n_local)) if with_rays else None
            pool.fbo(dst, *(rays or ())).use()
            src.tex.use(0)
            pre[k // 4].use(1)
            uni = {"list": 0, "pre": 1, "list_w": src.w, "list_shift": src.w.bit_length() - 1, "n_src": src.n,
                   "chan": k % 4, "out_w": ow, "count": counts[k]}
            if with_rays:
                data.ray_o.use(2)
                data.ray_d.use(3)
                uni.update(ray_o=2, ray_d=3, data_w=plan.DW, data_shift=plan.DW.bit_length() - 1)
                if plan.local_energy:
                    gp.samplers("energy", 4, data.energy)
            gp.set_all(uni)
            gp.render(pool.mgl.TRIANGLE_STRIP, 4)
            stats["draws"] += 1
            out[k] = NodeList(dst, counts[k], ow, oh, rays)
        pool.put(*pre)
        clock.timed("reduce_move_s", t2)
        clock.timed("reduction_s", t0)
        return out, counts, rmax
