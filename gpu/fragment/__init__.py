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
- At a leaf, one fragment per (group of ``discs_per_fragment`` discs, slice of
  the leaf's rays) loops over the slice's rays; a vertex shader then scatters
  each disc's sum to its texel of the result texture with additive blending.

The pieces, each with its inputs and outputs in its module's docstring:

- ``plan.Plan``: every size and shader variant of a run, from the limits, the
  data and the tuning parameters (``GPUUnavailable`` where they do not fit);
  ``plan.PhaseClock``: per-phase seconds and counters;
- ``programs``: the programs of a plan, and uniform setting that raises
  ``UniformError`` on a name the program's source does not declare;
- ``textures.TexturePool`` (textures and framebuffers, reused),
  ``textures.NodeList``, ``textures.SceneTextures`` (a page's rays, discs
  and result on the GPU);
- ``octree.ChildTest`` (disc-child / ray-child kernels: flags per entry),
  ``compact.Compactor`` (the three-pass compaction: flags to the children's
  lists), ``leaf.LeafKernel`` (ray-disc tests and scatter), and
  ``octree.Traversal`` (the depth-first walk that calls them).

``run`` pages rays and discs past the textures' size, one engine run
(``run_page``) per page; limits under which a page cannot hold one disc's
clip chords, or that would take more than ``MAX_PAGES`` pages, are a
``GPUUnavailable`` with the reason.
"""
from __future__ import annotations

import time

import numpy as np

from ...detp_addon.clock import Clock
from ..context import GPUUnavailable
from ..prep import Prepared
from . import programs
from .compact import Compactor
from .leaf import LeafKernel
from .octree import ChildTest, Traversal
from .plan import PhaseClock, Plan, capacity, chord_count, subset
from .programs import UniformError
from .textures import SceneTextures, TexturePool

__all__ = ["run", "run_page", "UniformError"]

_PHASES = ("ray_node_s", "disc_node_s", "ray_disc_s", "reduction_s", "scatter_s", "readback_s",
           "reduce_count_s", "reduce_prefix_s", "reduce_move_s")
# Pages of one call at most: a GL context has textures of 1024 texels or more (GL 3.3), so the largest
# inputs (2^24 rays and discs) take at most 256 pages; more means limits lowered past any real context's.
MAX_PAGES = 1024
_COUNTERS = ("draws", "readbacks", "leaves", "nodes", "max_depth", "pair_tests", "ray_disc_passes")


def run_page(gc, prep: Prepared, plan: Plan, stats: dict, profile=False):
    """The (M, C) flux of one page (every texture within the context's size), with ``plan``'s sizes."""
    for k in _PHASES:
        stats.setdefault(k, 0.0)
    for k in _COUNTERS:
        stats.setdefault(k, 0)
    progs = programs.build(gc, plan)
    pool = TexturePool(gc.ctx, gc.moderngl)
    clock = PhaseClock(gc.ctx, stats, profile)
    t0 = time.perf_counter()
    try:
        data = SceneTextures(pool, prep, plan)
        ctx, mgl = gc.ctx, gc.moderngl
        ctx.disable(mgl.DEPTH_TEST | mgl.CULL_FACE)
        ctx.blend_func = (mgl.ONE, mgl.ONE)
        ctx.blend_equation = mgl.FUNC_ADD
        Traversal(plan, prep, ChildTest(pool, progs, plan, clock, data), Compactor(pool, progs, plan, clock, data),
                  LeafKernel(pool, progs, plan, clock, data, prep), pool, clock).walk()
        t1 = time.perf_counter()
        out = data.read_result()
        stats["final_readback_s"] = time.perf_counter() - t1
        return out
    except (GPUUnavailable, UniformError):
        raise
    except Exception as e:
        raise GPUUnavailable(f"fragment mode failed on {gc.renderer}: {type(e).__name__}: {e}") from e
    finally:
        stats["total_gpu_s"] = time.perf_counter() - t0
        stats["textures_made"] = pool.textures_made
        stats["framebuffers_made"] = pool.framebuffers_made
        for p in progs.values():
            p.release()
        pool.release()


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
    stats = timings if timings is not None else Clock()
    limits = limits or gc.limits
    cap = capacity(limits, data_width, list_width)
    K = chord_count(prep.clip)
    cap_discs = cap // max(1, K - 1)  # the extra chords' texture holds K - 1 per disc
    if cap_discs < 1:
        raise GPUUnavailable(f"the fragment mode's textures hold {cap} texels per page, fewer than the {K - 1} "
                             "extra clip chords of one disc: raise max_texture_size / max_viewport or data_width")
    pages = -(-N // cap) * -(-M // cap_discs)
    if pages > MAX_PAGES:
        raise GPUUnavailable(f"the fragment mode's textures hold {cap} rays and {cap_discs} discs per page "
                             f"(limits: texture size {limits.max_texture_size}, viewport {limits.max_viewport}; "
                             f"data_width {data_width}, list_width {list_width}): {N} rays x {M} discs would take "
                             f"{pages} pages, more than {MAX_PAGES}")
    tuning = dict(data_width=data_width, list_width=list_width, rays_per_slice=rays_per_slice,
                  rows_per_pass=rows_per_pass, discs_per_fragment=discs_per_fragment, leaf_size=leaf_size,
                  max_depth=max_depth, reduce_factor=reduce_factor, partial_splits=partial_splits)
    if N > cap or M > cap_discs:
        # Past the textures' size: page the rays and the discs, each page one run of the engine.
        out = np.zeros((M, C))
        for m0 in range(0, M, cap_discs):
            for n0 in range(0, N, cap):
                sub = subset(prep, slice(n0, n0 + cap), slice(m0, m0 + cap_discs))
                out[m0:m0 + cap_discs] += run(gc, sub, limits=limits, timings=stats, profile=profile, **tuning)
                stats["texture_pages"] = stats.get("texture_pages", 0) + 1
        return out
    return run_page(gc, prep, Plan.make(limits, prep, **tuning), stats, profile)
