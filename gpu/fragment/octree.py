# SPDX-License-Identifier: GPL-3.0-or-later
"""The child tests and the depth-first octree walk.

``ChildTest.flags`` runs the disc-child or ray-child kernel
(``split_test.frag.glsl``) over a node's list and returns the flag textures
the ``Compactor`` turns into the children's lists. ``Traversal.walk`` visits
the octree depth-first from the discs' box: only the root-to-current-node
path exists (with the lists of the current node's eight children); a node
with at most ``plan.leaf_size`` discs, or at ``plan.max_depth``, goes to the
``LeafKernel``. Each (ray, disc) pair is tested in one leaf, the one holding
the disc's centre.
"""
from __future__ import annotations

import math
import time

import numpy as np

from .textures import NodeList


class ChildTest:
    """One fragment per entry of a node's list, against all eight children at once."""

    def __init__(self, pool, progs, plan, clock, data):
        self.pool, self.progs, self.plan, self.clock, self.data = pool, progs, plan, clock, data

    def flags(self, src: NodeList, kind: str, uniforms: dict, phase: str):
        """The flag textures of ``src``'s entries (kind "disc": 4, flags then radii; "ray": 2).

        ``uniforms``: the node's geometry (discs: ``mid``; rays: ``box_lo``, ``box_hi``, ``child_mask``,
        ``extra_end``). The pass's time goes to ``phase``.
        """
        t0 = time.perf_counter()
        pool, plan, data = self.pool, self.plan, self.data
        test = "disc_split" if kind == "disc" else "ray_split"
        prog = self.progs[test]
        NT = 4 if kind == "disc" else 2
        flags = [pool.tex(src.w, src.h, 4, "f4") for _ in range(NT)]
        pool.fbo(*flags).use()
        src.tex.use(0)
        if kind == "disc":
            data.disc_c.use(1)
            data.disc_n.use(2)
        else:
            data.ray_o.use(1)
            data.ray_d.use(2)
        prog.set_all({"list": 0, "data0": 1, "data1": 2, "list_w": src.w, "count": src.n, "data_w": plan.DW,
                      "data_shift": plan.DW.bit_length() - 1})
        prog.set_all(uniforms)
        prog.render(pool.mgl.TRIANGLE_STRIP, 4)
        self.clock.stats["draws"] += 1
        self.clock.add("in_" + kind, src.n)
        self.clock.timed(phase, t0)
        return flags


class Traversal:
    def __init__(self, plan, prep, child_test, compactor, leaf, pool, clock):
        self.plan, self.prep = plan, prep
        self.child_test, self.compactor, self.leaf, self.pool, self.clock = (child_test, compactor, leaf, pool,
                                                                            clock)
        self.scale = 1.0

    def split(self, src, kind, uniforms, phase, leaf_mask=0):
        """The children's lists, counts and largest radii of ``src``: the child test, then the compaction."""
        flags = self.child_test.flags(src, kind, uniforms, phase)
        return self.compactor.compact(src, flags, kind, leaf_mask)

    def walk(self):
        """Every pair of the page: the root's lists (all rays and discs) and the depth-first walk."""
        p, plan = self.prep, self.plan
        lo = p.c.astype(np.float64).min(axis=0)
        hi = p.c.astype(np.float64).max(axis=0)
        self.scale = float(max((hi - lo).max(), 1e-9))
        pad = 1e-6 * self.scale
        lo, hi = lo - pad, hi + pad
        rays = self.pool.new_list(np.arange(p.N, dtype=np.int32), plan.LW)
        discs = self.pool.new_list(np.arange(p.M, dtype=np.int32), plan.LW)
        # The root's rays are all the prepared ones: prep.py already dropped the rays that miss the discs'
        # box (in float64; a float32 box test here would only drop rays the leaves reject anyway).
        if p.N:
            self.node(lo, hi, rays, discs, 0)

    def node(self, lo, hi, rays: NodeList, discs: NodeList, depth):
        plan, stats = self.plan, self.clock.stats
        stats["nodes"] += 1
        stats["max_depth"] = max(stats["max_depth"], depth)
        if discs.n <= plan.leaf_size or depth >= plan.max_depth:
            self.leaf.run(rays, discs)
            return
        # Split along all three axes (an octree node), or, with partial_splits, when fewer splits bring the
        # node's discs down to the leaf size (the bottom of the tree), along only the longest one or two:
        # leaves then keep close to leaf_size instead of dropping 8x below it. Unsplit axes get mid = +inf
        # (every centre in the lower half: those children stay empty). Off by default: on llvmpipe at
        # 1e5 x 1e6 it cut the ray-disc tests by 30-40% (leaf sizes 100-150) but took 15-30% longer, the
        # extra leaves' small draws using the rasteriser's threads badly.
        axes = 3
        if plan.partial_splits:
            axes = min(3, max(1, math.ceil(math.log2(discs.n / plan.leaf_size))))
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
                     if 0 < dn[k] and (dn[k] <= plan.leaf_size or depth + 1 >= plan.max_depth))
        rl, rn, _ = self.split(rays, "ray", {"box_lo": boxes_lo, "box_hi": boxes_hi, "child_mask": active,
                                             "extra_end": float(self.prep.extra_end)},
                               "ray_node_s", leaf_mask=leaves)
        for k in range(8):
            if dn[k] and rn[k]:
                self.node(child[k][0], child[k][1], rl[k], dl[k], depth + 1)
        self.pool.put(*[t for x in dl + rl if x is not None for t in x.textures()])
