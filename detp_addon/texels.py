# SPDX-License-Identifier: GPL-3.0-or-later
"""Lightmap texels as estimation discs, and the margin around UV islands (no bpy).

Texel grid: ``width`` x ``height`` texels over the UV square; texel (x, y)
covers u in [x, x+1)/width, v in [y, y+1)/height, so row 0 is the *bottom* of
the image (v = 0), as in Blender's pixel buffer. Flat texel index = y*width + x.

Coverage, per UV triangle:
- a texel whose centre lies inside the triangle (barycentrics >= 0) is sampled
  at its centre;
- conservative coverage: a texel whose square overlaps the triangle (exact
  separating-axis test) but whose centre lies outside it is sampled at the
  point of the triangle nearest to its centre. Thin triangles thus still get
  texels, and the texels along an island's border are sampled *on* the border
  edge, so the two sides of a UV seam read the same world points.
- where several triangles claim a texel it goes to the one whose boundary its
  centre is deepest inside (or, outside all, nearest to). Texels whose centre is
  strictly inside (by 1e-3 texel) two triangles are counted as overlapping UVs.

Each covered texel becomes a disc at the world position of its sample point,
with the normal interpolated from the triangle's corner normals (the face
normal where those cancel) and the triangle's albedo.

Radius rule (automatic, ``radius == 0``): r = max(``radius_scale`` x s, r_min),
with s = sqrt(world area per texel) = sqrt(A_world / A_uv_texels) of the
texel's triangle (A_uv_texels: the triangle's UV area measured in texels), and
``min_radius`` = r_min a noise floor the caller chooses (bake_job uses
``noise_floor_radius``: the radius at which a disc would expect
``TARGET_CROSSINGS`` = 100 crossings, 10% noise, if the photons spread evenly
over the scene's surface area). At the footprint alone (scale 1) a disc covers
pi ~ 3.1 texels' worth of surface: sharp, but at 512^2 and 1M photons the
Cornell box reads ~58% noise per texel, which is why the floor exists. A
``radius`` > 0 (world units) replaces both. Noise goes as 1/r, blur as r.

Concave reach is left None for texels: on flat triangles there is nothing to
carry on; on curved, smooth-shaded meshes the tangent disc can lean behind the
facet and read low (see discs.py and docs/reference.md).

Margin: ``fill_margin`` grows every island outward one texel at a time
(8-neighbourhood) for ``margin`` steps, as Cycles' EXTEND margin does: an
empty texel reached at step k (its Chebyshev distance to the nearest covered
texel is k) takes its value from already-filled neighbours *of a single
island* (the island with most such neighbours, ties to the lowest label): the
mean of those sharing an edge with it, or of the diagonal ones if none does.
A straight border is so extended unchanged along rows or columns, values never
bleed from one island into another, and covered texels are never overwritten.
"""
from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np

from .discs import DiscError, DiscSet, check_radius

INSIDE_EPS = 1e-3  # texels: "strictly inside" for the overlap count


def _texel_radii(spacing, radius, radius_scale, min_radius):
    """(M,) the texels' disc radii: ``radius`` where it is set (> 0), else radius_scale x each texel's world
    spacing, at least ``min_radius``."""
    if radius > 0:
        return np.full(len(spacing), float(radius))
    return np.maximum(radius_scale * spacing, float(min_radius))


@dataclass
class TexelDiscs:
    """Discs of one object's lightmap and where they go in the image."""

    discs: DiscSet  # domain 'TEXEL'; element_to_disc is (height*width,), -1 for empty texels
    width: int
    height: int
    island: np.ndarray  # (height*width,) island label of each covered texel, -1 empty
    n_islands: int
    warnings: list = field(default_factory=list)
    stats: dict = field(default_factory=dict)
    tri: np.ndarray | None = None  # (M,) the triangle of each disc's sample point
    bary: np.ndarray | None = None  # (M, 3) its barycentrics there
    spacing: np.ndarray | None = None  # (M,) each texel's world spacing (its triangle's), for ``with_radius``

    def with_radius(self, radius=0.0, radius_scale=1.0, min_radius=0.0) -> "TexelDiscs":
        """These texels with the radii ``texel_discs`` gives them at these settings (bit for bit: the radius
        is the only thing of a texel they change), without rasterising the map again."""
        check_radius(radius)
        if self.spacing is None:
            raise DiscError("these texels kept no spacing (texel_discs keeps it; a piece's do not)")
        radii = _texel_radii(self.spacing, radius, radius_scale, min_radius)
        return replace(self, discs=replace(self.discs, radii=radii))

    @property
    def covered(self):
        return self.discs.element_to_disc >= 0

    def image(self, values, fill=0.0):
        """(height, width, C) image of per-disc ``values``, empty texels set to ``fill``."""
        values = np.asarray(values, dtype=np.float64)
        if values.ndim == 1:
            values = values[:, None]
        img = np.full((self.height * self.width, values.shape[1]), fill, dtype=np.float64)
        idx = self.discs.element_to_disc
        img[idx >= 0] = values[idx[idx >= 0]]
        return img.reshape(self.height, self.width, -1)


def uv_islands(tri_verts, tri_uv, tol=1e-6):
    """Island label per triangle: triangles sharing a corner (same vertex and same UV) are connected."""
    tri_verts = np.asarray(tri_verts, dtype=np.int64)
    T = len(tri_verts)
    if T == 0:
        return np.zeros(0, dtype=np.int64), 0
    q = np.round(np.asarray(tri_uv, dtype=np.float64).reshape(-1, 2) / tol).astype(np.int64)
    key = np.column_stack([tri_verts.reshape(-1), q])
    _, node = np.unique(key, axis=0, return_inverse=True)
    node = node.reshape(T, 3)
    parent = np.arange(int(node.max()) + 1)

    def find(a):
        root = a
        while parent[root] != root:
            root = parent[root]
        while parent[a] != root:
            parent[a], a = root, parent[a]
        return root

    for a, b, c in node.tolist():
        ra, rb, rc = find(a), find(b), find(c)
        m = min(ra, rb, rc)
        parent[ra] = parent[rb] = parent[rc] = m
    roots = np.array([find(a) for a in node[:, 0].tolist()])
    _, labels = np.unique(roots, return_inverse=True)
    return labels.astype(np.int64), int(labels.max()) + 1


def _closest_on_segment(p, a, b):
    ab = b - a
    t = np.einsum("ij,ij->i", p - a, ab) / np.maximum(np.einsum("ij,ij->i", ab, ab), 1e-300)
    t = np.clip(t, 0.0, 1.0)
    return a + t[:, None] * ab


def texel_discs(name, tri_pos, tri_nrm, tri_uv, tri_albedo, width, height, *, tri_verts=None,
                radius=0.0, radius_scale=1.0, min_radius=0.0, chunk=1 << 21, rows=None,
                tri_island=None, progress=None) -> TexelDiscs:
    """Discs for every covered texel of a ``width`` x ``height`` lightmap; see the module doc.

    tri_pos (T,3,3) world corner positions, tri_nrm (T,3,3) world corner normals, tri_uv (T,3,2),
    tri_albedo (T,3), tri_verts (T,3) vertex indices (for the islands; default: every triangle its own).

    ``rows = (y0, y1)``: only the texels of rows y0..y1-1 (a piece of the map, pieces.py): the result is that
    band's, as if cut from the whole map's (the same discs in the same order, bit for bit: each texel's
    coverage reads only its own square), its grid ``width`` x (y1 - y0); a band its UVs miss gives no discs
    (no error). ``tri_island``: (labels, count) of uv_islands, computed once by a caller taking many bands.
    ``progress(done)``: called after each slice of candidate texels with the share done so far (0..1].
    """
    W, H = int(width), int(height)
    if W < 1 or H < 1:
        raise DiscError("the lightmap resolution must be at least 1 x 1")
    y0, y1 = (0, H) if rows is None else (int(rows[0]), int(rows[1]))
    if not 0 <= y0 < y1 <= H:
        raise DiscError(f"rows {y0}..{y1} are not within the lightmap's {H}")
    band = y1 - y0
    check_radius(radius)
    P = np.asarray(tri_pos, dtype=np.float64).reshape(-1, 3, 3)
    N = np.asarray(tri_nrm, dtype=np.float64).reshape(-1, 3, 3)
    UV = np.asarray(tri_uv, dtype=np.float64).reshape(-1, 3, 2)
    A = np.asarray(tri_albedo, dtype=np.float64).reshape(-1, 3)
    T = len(P)
    warnings: list[str] = []
    if T == 0:
        raise DiscError(f"mesh '{name}' has no faces to bake")
    if not (np.all(np.isfinite(P)) and np.all(np.isfinite(UV))):
        raise DiscError(f"mesh '{name}' has NaN or infinite coordinates or UVs")
    if tri_island is None:
        if tri_verts is None:
            tri_verts = np.arange(3 * T).reshape(T, 3)
        tri_island = uv_islands(tri_verts, UV)
    tri_island, n_islands = tri_island

    # Texel-space corners, world areas, UV areas (in texels).
    X = UV * np.array([W, H], dtype=np.float64)
    e1, e2 = X[:, 1] - X[:, 0], X[:, 2] - X[:, 0]
    area2_uv = e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0]  # signed, twice the area
    fn = np.cross(P[:, 1] - P[:, 0], P[:, 2] - P[:, 0])
    area_w = 0.5 * np.linalg.norm(fn, axis=1)
    ok_uv = np.abs(area2_uv) > 1e-9 * max(W, H)  # below that the UV triangle has no interior
    ok_w = area_w > 1e-24
    n_zero_uv = int((~ok_uv).sum())
    n_zero_w = int((ok_uv & ~ok_w).sum())
    if n_zero_uv:
        warnings.append(f"{name}: {n_zero_uv} triangle(s) have zero UV area and get no texels")
    if n_zero_w:
        warnings.append(f"{name}: {n_zero_w} triangle(s) have zero world area and get no texels")
    outside = ~np.all((UV >= -1e-6) & (UV <= 1 + 1e-6), axis=(1, 2))
    if outside.any():
        warnings.append(f"{name}: {int(outside.sum())} triangle(s) reach outside the 0..1 UV square; "
                        "the parts outside are not baked")
    use = np.nonzero(ok_uv & ok_w)[0]
    spacing = np.sqrt(area_w / np.maximum(0.5 * np.abs(area2_uv), 1e-300))

    # Candidate texels: each triangle's bounding box (conservative: texel squares touching it).
    lo = np.clip(np.floor(X[use].min(axis=1)).astype(np.int64), 0, [W - 1, H - 1])
    hi = np.clip(np.floor(X[use].max(axis=1)).astype(np.int64), 0, [W - 1, H - 1])
    if rows is not None:  # a band: the boxes that meet its rows, cut to them
        meets = (hi[:, 1] >= y0) & (lo[:, 1] <= y1 - 1)
        use, lo, hi = use[meets], lo[meets], hi[meets]
        lo[:, 1], hi[:, 1] = np.maximum(lo[:, 1], y0), np.minimum(hi[:, 1], y1 - 1)
    span = hi - lo + 1
    per = span.prod(axis=1)

    best_score = np.full(W * band, -np.inf)
    best_tri = np.full(W * band, -1, dtype=np.int64)
    best_pt = np.zeros((W * band, 2))
    inside_count = np.zeros(W * band, dtype=np.int32)
    # Edge functions, normalised so they are signed distances in texels (positive inside).
    sign = np.sign(area2_uv)
    starts = np.concatenate([[0], np.cumsum(per)])
    total = int(starts[-1])
    # Candidates are enumerated in fixed-size slices of the concatenated bounding boxes, so memory stays
    # bounded even for one huge triangle at a high resolution.
    for g0 in range(0, total, chunk):
        if progress is not None and g0:
            progress(g0 / total)
        g = np.arange(g0, min(g0 + chunk, total))
        k_of = np.searchsorted(starts, g, side="right") - 1
        k = g - starts[k_of]
        tx = lo[k_of, 0] + k % span[k_of, 0]
        ty = lo[k_of, 1] + k // span[k_of, 0]
        t = use[k_of]
        c = np.column_stack([tx + 0.5, ty + 0.5])
        tri = X[t]
        dist_in = np.full(len(t), np.inf)
        conservative = np.ones(len(t), dtype=bool)
        for j in range(3):
            a, b = tri[:, j], tri[:, (j + 1) % 3]
            e = b - a
            ln = np.maximum(np.hypot(e[:, 0], e[:, 1]), 1e-300)
            nx, ny = -e[:, 1] * sign[t] / ln, e[:, 0] * sign[t] / ln  # inward unit normal
            dj = (c[:, 0] - a[:, 0]) * nx + (c[:, 1] - a[:, 1]) * ny
            dist_in = np.minimum(dist_in, dj)
            conservative &= dj > -0.5 * (np.abs(nx) + np.abs(ny)) + 1e-9
        keep = conservative
        t, c, tri, dist_in, tx, ty = t[keep], c[keep], tri[keep], dist_in[keep], tx[keep], ty[keep]
        inside = dist_in >= 0
        pt = c.copy()
        score = dist_in.copy()
        out = np.nonzero(~inside)[0]
        if out.size:
            cands = [_closest_on_segment(c[out], tri[out, j], tri[out, (j + 1) % 3]) for j in range(3)]
            d2 = np.stack([((q - c[out]) ** 2).sum(axis=1) for q in cands], axis=1)
            jb = np.argmin(d2, axis=1)
            pt[out] = np.stack(cands, axis=1)[np.arange(out.size), jb]
            score[out] = -np.sqrt(d2[np.arange(out.size), jb])
        flat = (ty - y0) * W + tx
        np.add.at(inside_count, flat[dist_in > INSIDE_EPS], 1)
        # Keep the best candidate per texel: sort by score, last write wins.
        order = np.argsort(score, kind="stable")
        flat, score, t, pt = flat[order], score[order], t[order], pt[order]
        better = score > best_score[flat]
        flat, score, t, pt = flat[better], score[better], t[better], pt[better]
        best_score[flat] = score
        best_tri[flat] = t
        best_pt[flat] = pt

    covered = np.nonzero(best_tri >= 0)[0]
    M = len(covered)
    n_overlap = int((inside_count > 1).sum())
    if n_overlap:
        warnings.append(f"{name}: {n_overlap} texel(s) are covered by more than one triangle "
                        "(overlapping UV islands or folded UVs); each takes one of them")
    if M == 0 and rows is not None:
        e = np.zeros((0, 3))
        ds = DiscSet(name, e, e.copy(), np.zeros(0), e.copy(), "TEXEL", np.full(W * band, -1, np.int64), 0, None,
                     e.copy(), texel_island=np.full(W * band, -1, np.int64), texel_width=W)
        stats = {"texels": 0, "islands": n_islands, "overlap_texels": 0, "zero_uv_triangles": n_zero_uv,
                 "texel_spacing_median": float("nan")}
        return TexelDiscs(ds, W, band, ds.texel_island, n_islands, warnings, stats, np.zeros(0, np.int64),
                          np.zeros((0, 3)))
    if M == 0:
        if len(ok_w) and not ok_w.any():  # (a zero scale component, say: issue 23)
            raise DiscError(f"mesh '{name}' has zero area in the world (is its scale 0 along some axis?): "
                            "nothing of it can be baked to a lightmap")
        raise DiscError(f"mesh '{name}' covers no texel of its UV map at {W} x {H}: check its UVs")
    t = best_tri[covered]
    q = best_pt[covered]
    # Barycentrics of the sample point in its triangle.
    tri = X[t]
    v0, v1, v2 = tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0], q - tri[:, 0]
    den = v0[:, 0] * v1[:, 1] - v0[:, 1] * v1[:, 0]
    b1 = (v2[:, 0] * v1[:, 1] - v2[:, 1] * v1[:, 0]) / den
    b2 = (v0[:, 0] * v2[:, 1] - v0[:, 1] * v2[:, 0]) / den
    bary = np.clip(np.column_stack([1 - b1 - b2, b1, b2]), 0.0, 1.0)
    bary /= bary.sum(axis=1, keepdims=True)
    centers = np.einsum("ij,ijk->ik", bary, P[t])
    nrm = np.einsum("ij,ijk->ik", bary, N[t])
    nl = np.linalg.norm(nrm, axis=1)
    face_n = fn[t] / np.maximum(2 * area_w[t], 1e-300)[:, None]
    bad = ~np.isfinite(nl) | (nl < 1e-6)
    normals = np.where(bad[:, None], face_n, nrm / np.where(bad, 1.0, nl)[:, None])
    radii = _texel_radii(spacing[t], radius, radius_scale, min_radius)
    e2d = np.full(W * band, -1, dtype=np.int64)
    e2d[covered] = np.arange(M)
    island = np.full(W * band, -1, dtype=np.int64)
    island[covered] = tri_island[t]
    # Towards the texel's own triangle (its centroid), in the plane: tells the disc clipping which side of a
    # wall through the sample point is the texel's surface (see clipping.py).
    inward = P[t].mean(axis=1) - centers
    inward -= np.einsum("ij,ij->i", inward, normals)[:, None] * normals
    ds = DiscSet(name, centers, normals, radii, A[t], "TEXEL", e2d, 0, None, inward, texel_island=island,
                 texel_width=W)
    stats = {"texels": M, "islands": n_islands, "overlap_texels": n_overlap, "zero_uv_triangles": n_zero_uv,
             "texel_spacing_median": float(np.median(spacing[t]))}
    return TexelDiscs(ds, W, band, island, n_islands, warnings, stats, t, bary, spacing[t])


_NEIGHBOURS = [(dy, dx) for dy in (-1, 0, 1) for dx in (-1, 0, 1) if (dy, dx) != (0, 0)]


def _shift(a, dy, dx, fill):
    """b[y, x] = a[y + dy, x + dx] (``fill`` outside)."""
    H, W = a.shape[:2]
    b = np.full_like(a, fill)
    ys, yd = (slice(dy, H), slice(0, H - dy)) if dy >= 0 else (slice(0, H + dy), slice(-dy, H))
    xs, xd = (slice(dx, W), slice(0, W - dx)) if dx >= 0 else (slice(0, W + dx), slice(-dx, W))
    b[yd, xd] = a[ys, xs]
    return b


def fill_margin(image, island, margin, copy=True):
    """Grow islands outward by ``margin`` texels, one island per texel; see the module doc.

    image (H, W, C), island (H, W) labels (-1 empty). Returns (filled image, filled labels). ``copy=False``
    fills ``image`` in place where it is already a float64 array (a 4096^2 map's image is 400 MB). Memory:
    the labels, a few boolean masks of the map and the frontier's neighbours, never all eight shifted copies
    of the labels at once (a 4096^2 map's would be 1 GB).
    """
    img = np.array(image, dtype=np.float64, copy=copy)
    lab = np.array(island, dtype=np.int64, copy=True)
    H, W = lab.shape
    C = img.shape[2]
    for _ in range(int(margin)):
        empty = lab < 0
        if not empty.any():
            break
        filled = ~empty
        near = np.zeros_like(empty)
        for dy, dx in _NEIGHBOURS:
            near |= _shift(filled, dy, dx, False)
        frontier = empty & near
        del near, filled
        if not frontier.any():
            break
        ys, xs = np.nonzero(frontier)
        del frontier
        L = np.full((len(ys), len(_NEIGHBOURS)), -1, dtype=np.int64)  # (F, 8): what nb_lab[:, ys, xs].T was
        for k, (dy, dx) in enumerate(_NEIGHBOURS):
            yy, xx = ys + dy, xs + dx
            inb = (yy >= 0) & (yy < H) & (xx >= 0) & (xx < W)
            L[inb, k] = lab[yy[inb], xx[inb]]
        # The island with most filled neighbours, ties to the lowest label.
        valid = L >= 0
        big = np.iinfo(np.int64).max
        Ls = np.where(valid, L, big)
        counts = (Ls[:, :, None] == Ls[:, None, :]).sum(axis=2) * valid
        key = counts.astype(np.float64) * 1e12 - np.where(valid, L, 0)  # more neighbours first, then lower label
        key = np.where(valid, key, -np.inf)
        choice = Ls[np.arange(len(ys)), np.argmax(key, axis=1)]
        sel = valid & (L == choice[:, None])
        # Its edge-adjacent neighbours of that island if it has any, else its diagonal ones: a straight
        # border is extended along the rows or columns unchanged.
        ortho = np.array([abs(dy) + abs(dx) == 1 for dy, dx in _NEIGHBOURS])
        has_ortho = (sel & ortho[None]).any(axis=1)
        sel &= np.where(has_ortho[:, None], ortho[None], ~ortho[None])
        acc = np.zeros((len(ys), C))
        for k, (dy, dx) in enumerate(_NEIGHBOURS):
            yy, xx = ys + dy, xs + dx
            inb = (yy >= 0) & (yy < H) & (xx >= 0) & (xx < W) & sel[:, k]
            acc[inb] += img[yy[inb], xx[inb]]
        img[ys, xs] = acc / sel.sum(axis=1, keepdims=True)
        lab[ys, xs] = choice
    return img, lab


TARGET_CROSSINGS = 100.0


def noise_floor_radius(scene_area, photons, target=TARGET_CROSSINGS):
    """Radius of a disc expecting ``target`` crossings when ``photons`` spread evenly over ``scene_area``."""
    if scene_area <= 0 or photons <= 0:
        return 0.0
    return float(np.sqrt(target * scene_area / (np.pi * photons)))


def resolution_for(tri_pos, tri_uv, texels_per_meter, lo=8, hi=8192):
    """Square resolution giving ``texels_per_meter`` texels per world metre, from the mesh's world/UV area ratio."""
    P = np.asarray(tri_pos, dtype=np.float64).reshape(-1, 3, 3)
    UV = np.asarray(tri_uv, dtype=np.float64).reshape(-1, 3, 2)
    aw = 0.5 * np.linalg.norm(np.cross(P[:, 1] - P[:, 0], P[:, 2] - P[:, 0]), axis=1).sum()
    e1, e2 = UV[:, 1] - UV[:, 0], UV[:, 2] - UV[:, 0]
    au = 0.5 * np.abs(e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0]).sum()
    if au <= 0 or aw <= 0:
        return lo
    res = float(texels_per_meter) * np.sqrt(aw / au)
    return int(np.clip(4 * np.ceil(res / 4), lo, hi))


