# SPDX-License-Identifier: GPL-3.0-or-later
"""The leaf kernel: every (ray, disc) pair of a leaf tested, each disc's flux scattered to the result.

Input: a leaf's ray list and disc list (``NodeList``; the rays with their
leaf-local copies when the split's gather made them) and the page's
``SceneTextures``. Output: the discs' flux added into ``data.result`` (the
only effect).

- the leaf's rays copied into leaf-local textures in list order
  (``ray_gather.frag.glsl``) unless the gather did it already;
- the ray-disc kernel (``ray_disc.frag.glsl``): one fragment per (group of
  ``plan.dpf`` discs, slice of the leaf's rays), the slices sized to fill an
  even number of 64-row tile bands, at most ``plan.rows_per_pass`` rows per
  draw, discs in chunks whose groups fit one draw's rows;
- the scatter (``scatter.vert.glsl``): one point per disc, the sum of its
  slices, onto its texel of the result with additive float blending.
"""
from __future__ import annotations

import math
import time

from .textures import NodeList


class LeafKernel:
    def __init__(self, pool, progs, plan, clock, data, prep):
        self.pool, self.progs, self.plan, self.clock, self.data = pool, progs, plan, clock, data
        self.reach_min_cos = prep.reach_min_cos

    def slicing(self, n_rays, gh):
        """(slices, rays per slice, slices per pass) for a leaf chunk whose slices are ``gh`` rows high.

        A CPU rasteriser hands out 64 x 64 tiles to its threads; the chunk is one tile wide, so the rows
        are what spreads a leaf over the threads. The slice count is rounded to fill an even number of
        tile bands (two at least), so two threads get equal work, unless that would take slices shorter
        than ``min_rays_per_slice`` rays.
        """
        plan = self.plan
        T = plan.TILE
        s0 = math.ceil(n_rays / plan.rays_per_slice)
        bands = max(2, math.ceil(gh * s0 / T))
        bands += bands % 2
        S = max(1, (bands * T) // gh)
        S = max(1, min(S, n_rays // plan.min_rays_per_slice))
        rps = math.ceil(n_rays / S)
        S = math.ceil(n_rays / rps)
        return S, rps, max(1, plan.rows_per_pass // gh)

    def local_rays(self, rays: NodeList):
        """The leaf's rays copied in list order (origin, direction[, power]): new textures, the caller's."""
        pool, plan, data = self.pool, self.plan, self.data
        local = [pool.tex(rays.w, rays.h, 4, "f4") for _ in range(plan.n_local)]
        pool.fbo(*local).use()
        rg = self.progs["ray_gather"]
        rays.tex.use(0)
        data.ray_o.use(1)
        data.ray_d.use(2)
        if plan.local_energy:
            rg.samplers("energy", 3, data.energy)
        rg.set_all({"list": 0, "ray_o": 1, "ray_d": 2, "list_w": rays.w, "count": rays.n,
                    "data_w": plan.DW, "data_shift": plan.DW.bit_length() - 1})
        rg.render(pool.mgl.TRIANGLE_STRIP, 4)
        self.clock.stats["draws"] += 1
        return local

    def run(self, rays: NodeList, discs: NodeList):
        pool, plan, data, clock = self.pool, self.plan, self.data, self.clock
        stats = clock.stats
        mgl, ctx = pool.mgl, pool.ctx
        rd, sc = self.progs["ray_disc"], self.progs["scatter"]
        stats["leaves"] += 1
        stats["pair_tests"] += rays.n * discs.n
        # The leaf's rays in list order, so the kernel's inner loop reads them without indirection: made by
        # the split's gather when the parent knew this child would be a leaf, else here.
        own = rays.rays is None
        if own:
            t0 = time.perf_counter()
            local = self.local_rays(rays)
            clock.timed("ray_disc_s", t0)  # the leaf's ray copy counts as part of the ray-disc phase
        else:
            local = rays.rays
        lo_t, ld_t = local[:2]
        D, G = plan.dpf, plan.G
        TW, RM = plan.TILE, plan.rows_per_pass
        DW = plan.DW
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
                parts = [pool.tex(TW, RM, 4, "f4") for _ in range(G * D)]
                fbo = pool.fbo(*parts)
                fbo.viewport = (0, 0, tw, gh * np_)
                fbo.use()
                discs.tex.use(0)
                rays.tex.use(1)
                data.disc_c.use(2)
                data.disc_n.use(3)
                if plan.clip:
                    data.disc_u.use(6 + G)
                    rd.set("disc_clip", 6 + G)
                if plan.nclip > 1:
                    data.disc_more.use(7 + G)
                    rd.set("disc_more", 7 + G)
                rd.set("reach_min_cos", self.reach_min_cos)
                lo_t.use(4)
                ld_t.use(5)
                rd.samplers("energy", 6, local[2:] if plan.local_energy else data.energy)
                rd.set_all({"disc_list": 0, "ray_list": 1, "disc_c": 2, "disc_n": 3, "ray_o": 4, "ray_d": 5,
                            "n_discs": discs.n, "disc0": c0, "n_groups": ng, "tile_w": tw, "group_h": gh,
                            "dlist_w": discs.w, "dlist_shift": discs.w.bit_length() - 1,
                            "ray_w": rays.w, "n_rays": rays.n, "slice0": s0, "rays_per_slice": rps,
                            "data_w": DW, "ray_shift": rays.w.bit_length() - 1,
                            "data_shift": DW.bit_length() - 1})
                rd.render(mgl.TRIANGLE_STRIP, 4)
                stats["draws"] += 1
                stats["ray_disc_passes"] += 1
                clock.timed("ray_disc_s", t0)

                t0 = time.perf_counter()
                data.result_fbo.use()
                ctx.enable(mgl.BLEND)
                discs.tex.use(0)
                for t, tex in enumerate(parts):
                    tex.use(1 + t)
                sc.set_all({"disc_list": 0, "partial": list(range(1, 1 + G * D)) if G * D > 1 else 1,
                            "disc0": c0, "n_groups": ng, "tile_w": tw, "group_h": gh, "n_slices": np_,
                            "dlist_w": discs.w, "dlist_shift": discs.w.bit_length() - 1,
                            "out_w": DW, "out_h": data.result[0].height})
                sc.render(mgl.POINTS, cn)
                ctx.disable(mgl.BLEND)
                stats["draws"] += 1
                pool.put(*parts)
                clock.timed("scatter_s", t0)
        if own:
            pool.put(*local)
