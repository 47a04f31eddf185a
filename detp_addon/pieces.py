# SPDX-License-Identifier: GPL-3.0-or-later
"""Lightmaps baked in pieces, so a bake's memory is bounded by a piece, not by the map (issue 24).

A lightmap's texels are made (texels.texel_discs) and estimated (bake.bake) a band of rows at a time: each
piece's discs, clip chords, plane index, shadow rays and denoise filter live only while it is baked; what is
kept for the whole map is its result (per texel: the value, its noise, the radius; per texel of the map: the
disc index and the island label), written into the images at the end.

Each piece is a bake of its own over the same scene with the same settings, so it traces the same photons
(the same seeds and batches) and every texel reads the same crossings as in one bake of the whole map: the
photon passes are re-traced once per piece (time, not memory: tracing is a small share of a lightmap bake).
The denoiser (denoise.texel_filter) reads a texel's neighbours up to its reach: a piece is baked with a halo of
that many rows on either side (``halo_rows``) and keeps only its own rows, so its filtered texels see the
neighbours they would see in one bake. The denoiser's weights also read the noise, whose QMC calibration
(noise.noise_scale's factor) is one number fitted over all discs: measured per piece it would differ from
piece to piece (a piece's discs overlap, so few are independent) and so would the denoised values, in bands.
So a denoised bake in pieces first runs each piece's photon pass for that factor's sums, over every texel
once, and bakes the pieces with it (``_noise_factor``: the photon pass twice, time not memory). What stays
per piece: the denoiser's measured noise ratio (the written noise, not the values), and the photon split over
the lights (stage_light_split's pilot of the piece: which photons, not what they estimate); an open-ended
(quality, time) bake's stop rule and a cluster's bake measure the factor per piece; a time budget is shared
out, each piece stopping at its share of it, so the whole bake keeps to about it (the
texels' preparation outside it). The shadow rays per
disc are set from every texel's count, as one bake sets them (direct.samples_for), not a piece's; their random
draws are the piece's own (one stream over a bake's discs), so the direct light's noise is another draw of the
same size. The expected error is summed over the texels each piece keeps (BakeReport.error_terms).

A map that fits in one piece (``piece_texels`` >= all maps' texels together) is baked as before, in one bake
with every object, bit for bit.
"""
from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
import numpy as np

from .bake import BakeReport, BakeSettings, bake
from .denoise import RADIUS_FACTOR, STENCIL
from .direct import samples_for
from .discs import DiscError, DiscSet
from .cache_keys import arrays_key
from .memo import MEMO, cached
from .memory_budget import MIN_KEPT_ROWS
from .photons import Cancelled
from .texels import TexelDiscs, texel_discs, uv_islands

__all__ = ["TexelSource", "at_once", "halo_rows", "row_pieces", "bake_lightmaps", "maps_of"]


# A whole map's texels (texels.texel_discs: they read only the object's triangles, UVs, albedo and the map's
# size and radius settings), kept for the map's next bake: a 512² map set's rasterising took 1.6-2.2 s of each
# bake of the demo's 7 objects; about 150 bytes a texel, so a map past an eighth of the cache is made each bake.
_TEXELS = MEMO.space("pieces.texels")


@dataclass
class TexelSource:
    """One object's lightmap before its texels are made: its triangles and texel_discs' arguments.
    ``surfaces``: the object's textures over these triangles (textures.Surfaces; None where the albedo is
    flat): each texel takes the albedo at its own point of its triangle."""

    name: str
    tri_pos: np.ndarray
    tri_nrm: np.ndarray
    tri_uv: np.ndarray
    tri_albedo: np.ndarray
    width: int
    height: int
    tri_verts: np.ndarray | None = None
    radius: float = 0.0
    radius_scale: float = 1.0
    min_radius: float = 0.0
    surfaces: object | None = None
    _islands: tuple | None = field(default=None, repr=False)

    def islands(self):
        if self._islands is None:
            T = len(np.asarray(self.tri_pos).reshape(-1, 3, 3))
            tv = self.tri_verts if self.tri_verts is not None else np.arange(3 * T).reshape(T, 3)
            self._islands = uv_islands(tv, np.asarray(self.tri_uv, dtype=np.float64).reshape(-1, 3, 2))
        return self._islands

    def discs(self, rows=None, progress=None) -> TexelDiscs:
        def make():
            return texel_discs(self.name, self.tri_pos, self.tri_nrm, self.tri_uv, self.tri_albedo, self.width,
                               self.height, tri_verts=self.tri_verts, radius=self.radius,
                               radius_scale=self.radius_scale, min_radius=self.min_radius, rows=rows,
                               tri_island=self.islands() if rows else None, progress=progress)

        if rows is None:  # a whole map: kept for its next bake (a piece's are cleared with the piece's set-up)
            key = arrays_key(self.tri_pos, self.tri_nrm, self.tri_uv, self.tri_albedo, self.tri_verts,
                             prefix=repr(("texel_discs", self.name, int(self.width), int(self.height),
                                          float(self.radius), float(self.radius_scale),
                                          float(self.min_radius))).encode())
            td = cached(_TEXELS, key, make)
        else:
            td = make()
        if self.surfaces is not None and len(td.discs):
            v = self.surfaces.varying("albedo")[td.tri]
            td.discs.albedo[v] = np.clip(self.surfaces.evaluate("albedo", td.tri[v], td.bary[v]), 0.0, 1.0)
        return td

    @property
    def texels(self):
        return int(self.width) * int(self.height)


def at_once(sources: list[TexelSource], piece_texels: int) -> bool:
    """Whether the maps of ``sources`` fit in one piece of ``piece_texels`` (memory_budget.piece_texels)."""
    return sum(src.texels for src in sources) <= piece_texels


def halo_rows(src: TexelSource, settings: BakeSettings) -> int:
    """Rows of texels the denoiser reads on either side of a texel (0 without it): its reach rho = strength x
    RADIUS_FACTOR x r over the world length of one texel step (the shorter of the two axes, each triangle's own
    from its UV-to-world map), at least STENCIL steps, plus the one ring its noise is smoothed over and one
    for rounding. r is the texel's radius before clipping (clipping only shrinks it)."""
    if not settings.denoise:
        return 0
    P = np.asarray(src.tri_pos, dtype=np.float64).reshape(-1, 3, 3)
    X = np.asarray(src.tri_uv, dtype=np.float64).reshape(-1, 3, 2) * np.array([src.width, src.height], float)
    e = np.stack([X[:, 1] - X[:, 0], X[:, 2] - X[:, 0]], axis=2)  # (T, 2, 2) texel-space edges as columns
    det = e[:, 0, 0] * e[:, 1, 1] - e[:, 0, 1] * e[:, 1, 0]
    ok = np.abs(det) > 1e-9 * max(src.width, src.height)
    if not ok.any():
        return 0
    w = np.stack([P[ok, 1] - P[ok, 0], P[ok, 2] - P[ok, 0]], axis=2)  # (T, 3, 2) world edges
    inv = np.stack([np.stack([e[ok, 1, 1], -e[ok, 0, 1]], 1), np.stack([-e[ok, 1, 0], e[ok, 0, 0]], 1)], 1)
    J = np.einsum("tij,tjk->tik", w, inv / det[ok, None, None])  # world per texel step, columns x and y
    step = np.linalg.norm(J, axis=1).min(axis=1)  # (T,)
    area_w = 0.5 * np.linalg.norm(np.cross(w[:, :, 0], w[:, :, 1]), axis=1)
    if src.radius > 0:
        r = np.full(len(step), float(src.radius))
    else:
        spacing = np.sqrt(area_w / np.maximum(0.5 * np.abs(det[ok]), 1e-300))
        r = np.maximum(src.radius_scale * spacing, float(src.min_radius))
    rho = float(settings.denoise_strength) * RADIUS_FACTOR * r
    good = step > 0
    reach = float(np.max(rho[good] / step[good])) if good.any() else 0.0
    return int(min(src.height, max(STENCIL, math.ceil(reach)) + 2))


def row_pieces(width, height, piece_texels, halo):
    """[(y0, y1), ...] bands of rows, each with its halo at most ``piece_texels`` texels, and at least
    memory_budget.MIN_KEPT_ROWS rows of its own (memory_budget.check_halo refuses a budget that cannot)."""
    rows = max(MIN_KEPT_ROWS, int(piece_texels) // max(int(width), 1) - 2 * int(halo))
    return [(y0, min(y0 + rows, int(height))) for y0 in range(0, int(height), rows)]


def bake_lightmaps(scene, sources: list[TexelSource], settings: BakeSettings, *, piece_texels: int,
                   progress=None, should_cancel=None, log=None, runner=None):
    """Bake the lightmaps of ``sources``, in pieces of at most ``piece_texels`` texels (halo included) where
    they do not all fit in one. Returns (BakeReport, [TexelDiscs per source]): the whole maps' texels and
    values, as one bake's. A map baked in pieces keeps, of its discs, only the radii (its TexelDiscs' discs
    have no centres, normals or albedo) and its tri / bary are None."""
    log = log or (lambda s: None)
    kw = dict(should_cancel=should_cancel, runner=runner)
    if at_once(sources, piece_texels):  # one piece: one bake of every object, as before
        tds = []
        for k, src in enumerate(sources):
            tds.append(src.discs())
            log(f"{src.name}: {tds[-1].stats['texels']:,} texels of {src.width:,} x {src.height:,} prepared")
        report = bake(scene, [td.discs for td in tds], settings, progress=progress, log=log, **kw)
        report.warnings[:0] = [w for td in tds for w in td.warnings]
        return report, tds
    plans = []
    for src in sources:
        h = halo_rows(src, settings)
        plans.append((src, h, row_pieces(src.width, src.height, piece_texels, h)))
    n_all = sum(len(p) for _s, _h, p in plans)
    log(f"lightmaps baked in {n_all} pieces of at most {piece_texels:,} texels (the bake memory budget's)")
    if settings.time_budget > 0:  # the user's budget is the whole bake's: each piece its share of it
        settings = dataclasses.replace(settings, time_budget=float(settings.time_budget) / n_all)
        log(f"time budget: {settings.time_budget:.3g} s a piece ({n_all} pieces)")
    k2, n_pass = None, 1
    overlap = {}  # each map's texels of more than one triangle, counted over the pieces without their halo
    if _calibrate(settings):
        n_pass = 2
        k2, n_discs = _noise_factor(scene, plans, settings, kw, progress, log, n_all, overlap)
    else:
        n_discs = 0
        for src, _h, pieces in plans:
            for band in pieces:
                td = src.discs(rows=band)
                n_discs += len(td.discs)
                overlap[src.name] = overlap.get(src.name, 0) + td.stats["overlap_texels"]
    if (settings.direct == "shadow_rays" and int(settings.direct_samples) == 0 and settings.quality <= 0):
        # The shadow rays per disc, as one bake of every texel sets them (from the photons per disc), not per
        # piece (a piece's fewer discs would get more).
        settings = dataclasses.replace(settings, direct_samples=samples_for(settings.photons, 0, n_discs))
    reports, maps, values, noise, texel_warnings = [], [], [], [], []
    sums = np.zeros(3)  # texels kept with an area, their sum of E, their sum of variance (the expected error)
    termless = False
    done = 0
    for src, h, pieces in plans:
        W, H = int(src.width), int(src.height)
        e2d = np.full(W * H, -1, dtype=np.int32 if W * H < 2 ** 31 else np.int64)
        island = np.full(W * H, -1, dtype=e2d.dtype)
        # (Sized for every texel of the map, filled as the pieces come: no second copy when they are joined.)
        vals, nz, radii = np.zeros((W * H, 3)), np.zeros(W * H), np.zeros(W * H)
        stats, warnings = [], []
        count = 0
        for k, (y0, y1) in enumerate(pieces):
            if should_cancel is not None and should_cancel():
                raise Cancelled()
            b0, b1 = max(0, y0 - h), min(H, y1 + h)
            td = src.discs(rows=(b0, b1))
            own = td.discs.element_to_disc[(y0 - b0) * W:(y1 - b0) * W]
            got = own[own >= 0]
            msg = (f"{src.name}: texels of rows {y0:,}-{y1 - 1:,} of {H:,} (piece {done + 1} of {n_all}, "
                   f"{h} rows of halo): {len(got):,} texels prepared")
            log(msg)
            if progress is not None:
                progress((n_pass - 1 + done / n_all) / n_pass, msg)
            for w in td.warnings:  # (the overlap's count is the band's, halo included: the total is added below)
                if w not in warnings and "covered by more than one triangle" not in w:
                    warnings.append(w)
            done += 1
            if len(got) == 0:
                continue
            d0, d1 = int(got[0]), int(got[-1]) + 1  # (row-major: a band's own discs are one run)

            def sub(f, text, base=done - 1):
                if progress is not None:
                    progress((n_pass - 1 + (base + f) / n_all) / n_pass, text)

            rep = bake(scene, [td.discs], settings, progress=sub, log=lambda m: log("  " + m), noise_k2=k2, **kw)
            n = d1 - d0
            vals[count:count + n] = rep.values[0][d0:d1]
            nz[count:count + n] = rep.noise[0][d0:d1]
            radii[count:count + n] = rep.discs[0].radii[d0:d1]
            stats.append(td.stats)
            e2d[y0 * W:y1 * W] = np.where(own >= 0, own - d0 + count, -1)
            island[y0 * W:y1 * W] = td.island[(y0 - b0) * W:(y1 - b0) * W]
            count += d1 - d0
            if rep.error_terms is not None:
                E, var = rep.error_terms
                E, var = E[d0:d1], var[d0:d1]
                ok = np.isfinite(E)
                sums += (int(ok.sum()), float(E[ok].sum()), float(var[ok].sum()))
            else:  # (a cluster's bake has no terms: the expected error is then the pieces' largest)
                termless = True
            # Of the piece's report only its figures stay (its discs, values and terms would hold the piece).
            reports.append(dataclasses.replace(rep, discs=[], values=[], noise=[], error_terms=None))
            del td, rep
            MEMO.clear()  # (what the estimators kept is of this piece's discs: no other piece reads it)
        if count == 0:
            raise DiscError(f"mesh '{src.name}' covers no texel of its UV map at {W} x {H}: check its UVs")
        none = np.zeros((0, 3))  # (not kept: see the docstring)
        ds = DiscSet(src.name, none, none, radii[:count], none, "TEXEL", e2d, 0, texel_island=island, texel_width=W)
        n_isl = src.islands()[1]
        spacing = [s["texel_spacing_median"] for s in stats if np.isfinite(s["texel_spacing_median"])]
        if overlap.get(src.name):
            warnings.append(f"{src.name}: {overlap[src.name]} texel(s) are covered by more than one triangle "
                            "(overlapping UV islands or folded UVs); each takes one of them")
        st = {"texels": count, "islands": n_isl, "overlap_texels": int(overlap.get(src.name, 0)),
              "zero_uv_triangles": stats[0]["zero_uv_triangles"],
              "texel_spacing_median": float(np.median(spacing)) if spacing else float("nan"), "pieces": len(pieces),
              "halo_rows": h}
        maps.append(TexelDiscs(ds, W, H, island, n_isl, warnings, st, None, None))
        texel_warnings.extend(warnings)
        values.append(vals[:count])
        noise.append(nz[:count])
    if progress is not None:
        progress(1.0, "estimated")
    report = _report(reports, maps, values, noise, None if termless else sums)
    report.warnings[:0] = texel_warnings
    return report, maps


def _calibrate(settings: BakeSettings) -> bool:
    """Whether the pieces need one QMC noise factor measured over the whole maps first: where it moves the
    values (the denoiser's weights read the noise), for a fixed photon count in this process."""
    adaptive = settings.quality > 0 or settings.time_budget > 0
    cluster = int(settings.cluster_workers) > 0 or str(settings.scheduler).strip()
    return bool(settings.denoise and settings.sampler == "qmc" and not adaptive and not cluster)


def _noise_factor(scene, plans, settings, kw, progress, log, n_all, overlap):
    """(noise.noise_scale's factor over every texel of the maps, as one bake of them all measures it: its sums
    added over the pieces (without their halo: each texel once), each piece's photon pass run for them
    (the same photons as the bake's); the texels counted). Adds each map's overlapping texels to ``overlap``."""
    n, num, den = 0, 0.0, 0.0
    done = discs = 0
    for src, _h, pieces in plans:
        for y0, y1 in pieces:
            if kw.get("should_cancel") is not None and kw["should_cancel"]():
                raise Cancelled()
            td = src.discs(rows=(y0, y1))
            overlap[src.name] = overlap.get(src.name, 0) + td.stats["overlap_texels"]
            msg = (f"{src.name}: texels of rows {y0:,}-{y1 - 1:,} (piece {done + 1} of {n_all}, the noise's "
                   f"calibration): {len(td.discs):,} texels prepared")
            log(msg)
            if progress is not None:
                progress(0.5 * done / n_all, msg)
            done += 1
            if len(td.discs) == 0:
                continue
            discs += len(td.discs)
            sums = bake(scene, [td.discs], settings, log=lambda m: None, until_noise=True, **kw)
            del td
            MEMO.clear()
            if sums is not None:
                n, num, den = n + sums[0], num + sums[1], den + sums[2]
    k2 = min(max(num / den, 0.0), 1.0) if n >= 64 and den > 0 else 1.0  # (noise_scale's rule)
    log(f"noise factor over the {n:,} texels of the pieces: {np.sqrt(k2):.4f}")
    return k2, discs


def _report(reports: list[BakeReport], maps, values, noise, sums) -> BakeReport:
    """One report of the pieces' bakes: their timings added, the first piece's photon figures (every piece
    traces the same photons), the warnings of any, the expected error over the texels kept."""
    first = reports[0]
    timings = {}
    for rep in reports:
        for key, v in rep.timings.items():
            timings[key] = timings.get(key, 0.0) + v
    warnings = []
    for rep in reports:
        for w in rep.warnings:
            if w not in warnings:
                warnings.append(w)
    n, sE, sV = sums if sums is not None else (0, 0.0, 0.0)
    if n > 0:
        err = float(np.sqrt(sV / n) / (sE / n)) if sE > 0 else float("inf")
    else:
        err = float(max(r.expected_error for r in reports))
    den = None
    if first.denoise is not None:
        den = dict(first.denoise)
        den["objects"] = [o for r in reports for o in (r.denoise or {}).get("objects", [])]
        den["expected_relative_rmse"] = err if den.get("measured") else None
        den["pieces"] = len(reports)
    rep = BakeReport([m.discs for m in maps], values, noise, timings, first.photons, first.segments,
                     first.backend, first.renderer, first.emitted_power, warnings, err, first.stop_reason,
                     first.light_weights, radius_scale=first.radius_scale,
                     noise_factor=float(np.median([r.noise_factor for r in reports])),
                     distributed=first.distributed, denoise=den)
    return rep


def maps_of(report: BakeReport) -> list[TexelDiscs]:
    """The whole maps' TexelDiscs of a report of bake_lightmaps (read back from a worker's result file): the
    grid, islands and texel count its DiscSets carry."""
    out = []
    for ds in report.discs:
        W = int(ds.texel_width)
        H = len(ds.element_to_disc) // W
        out.append(TexelDiscs(ds, W, H, ds.texel_island, 0, [], {"texels": len(ds)}, None, None))
    return out
