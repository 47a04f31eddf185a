"""A numpy prototype of the exact texel-lattice gather (issue 13), checked against ``crossings.end_gather`` on
one real photon batch; bench only, not product code (bench/results/crossings.md).

    .venv/bin/python bench/lattice_proto.py [--res 256] [--bins 1,0.5] [--sample 1500] [--broken]

Bakes the five-wall box of bench/lightmap_limits.py (1 M photons, GPU backend) up to its first end-point
gather and keeps that batch's segments and flush discs. For a random sample of the flush discs it then sums
each disc's crossings the lattice way and compares with ``end_gather`` (exact against the brute force):

- discs are grouped by normal (bitwise); per group the segments whose end point q lies within 1 mm of the
  plane are *sure* when d.n < 0 and, at both extreme plane offsets a of the group's discs, tau = (a -
  q.n)/(d.n) lies in (-L, L end_tolerance] (so 0 < t <= L (1 + end_tolerance) for every disc of the group)
  and the crossing point moves at most delta <= 1e-5 m from q's projection; the rest are tested point by point;
- sure end points go into 2D bins of side b (texels); a bin whose every point lies within r - delta_max -
  1e-9 of the disc centre is added whole, a bin straddling r +- (delta_max + 1e-9) is tested point by point
  with the unchanged predicate (``predicate.crossing_mask``); discs with clip chords are tested point by point.

Prints, per bin side, the largest difference from end_gather (relative to the largest value: float64
summation order only, ~1e-15, when exact) and the point-by-point pairs against end_gather's candidate pairs
for the same discs. ``--broken`` lets whole bins reach half a bin past the rim: the difference must jump.
"""
import argparse
import os
import sys

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)
sys.path.insert(0, os.path.join(os.path.dirname(HERE), "tests"))

import numpy as np  # noqa: E402

from speed_accuracy import _import_package  # noqa: E402

_import_package()

EPS = 1e-9
NEAR = 1e-3
DELTA_CAP = 1e-5


class _Captured(BaseException):  # not an Exception: the GPU backend turns those into a CPU fallback
    pass


def capture(res):
    from detp_bake.detp_addon.bake import BakeSettings, bake
    from detp_bake.gpu import gather as G
    from test_gpu_limits import box_lightmap

    scene, meshes = box_lightmap(res, 10 ** 6)
    orig, cap = G.run, {}

    def run(gc, o, d, L, P, c, n, r, end_tolerance, reach=None, clip=None, **kw):
        cap.update(o=o, d=d, L=L, P=P, c=c, n=n, r=r, et=end_tolerance, reach=reach, clip=clip)
        raise _Captured

    G.run = run
    try:
        bake(scene, meshes, BakeSettings(photons=10 ** 6, backend="GPU", direct="shadow_rays"))
    except _Captured:
        pass
    finally:
        G.run = orig
    if not cap:
        raise SystemExit("the bake made no end-point gather (no GPU compute mode?)")
    return cap


def lattice(cap, S, b, broken=False):
    from detp_bake.detp_addon.predicate import crossing_mask

    o, d, L, P, c, n, r, et, clip = (cap[k] for k in ("o", "d", "L", "P", "c", "n", "r", "et", "clip"))
    if cap["reach"] is not None:
        raise SystemExit("prototype: no reach")
    q = o + L[:, None] * d
    un, gid = np.unique(n, axis=0, return_inverse=True)
    gid = gid.reshape(-1)
    cut = np.zeros(len(c), bool) if clip is None else (np.asarray(clip).reshape(len(c), -1, 4)[..., 3] < 1e29).any(1)
    out = np.zeros((len(S), P.shape[1]))
    pairs = {"rim": 0, "unsure": 0, "chorded": 0}
    for g in np.unique(gid[S]):
        nn = un[g]
        a = c[gid == g] @ nn
        a0, a1 = a.min(), a.max()
        ua = np.cross(nn, [1.0, 0, 0] if abs(nn[0]) < 0.9 else [0, 1.0, 0])
        ua /= np.linalg.norm(ua)
        va = np.cross(nn, ua)
        qn, dn = q @ nn, d @ nn
        idx = np.nonzero(np.abs(qn - 0.5 * (a0 + a1)) <= NEAR)[0]
        with np.errstate(divide="ignore", invalid="ignore"):
            t0, t1 = (a0 - qn[idx]) / dn[idx], (a1 - qn[idx]) / dn[idx]
        delta = np.maximum(np.abs(t0), np.abs(t1)) * np.linalg.norm(d[idx] - dn[idx, None] * nn, axis=1)
        Li = L[idx]
        sure = ((dn[idx] < 0) & (t0 > -Li) & (t1 > -Li) & (t0 <= Li * et) & (t1 <= Li * et)
                & (delta <= DELTA_CAP))
        sid, uid = idx[sure], idx[~sure]
        dmax = float(delta[sure].max()) if sure.any() else 0.0
        xs, ys = q[sid] @ ua, q[sid] @ va
        bx, by = np.floor(xs / b), np.floor(ys / b)
        for k in np.nonzero(gid[S] == g)[0]:
            j = S[k]
            if cut[j]:
                cand = idx[np.all(np.abs(q[idx] - c[j]) <= r[j] + NEAR, axis=1)]
                m = crossing_mask(o[cand], d[cand], L[cand], c[j], n[j], r[j], et, None,
                                  np.repeat(np.asarray(clip)[j].reshape(1, -1, 4), len(cand), 0))
                out[k] = P[cand[m]].sum(axis=0)
                pairs["chorded"] += len(cand)
                continue
            cx, cy = c[j] @ ua, c[j] @ va
            s_ = np.nonzero((np.abs(xs - cx) <= r[j] + b) & (np.abs(ys - cy) <= r[j] + b))[0]
            x0, y0 = bx[s_] * b - cx, by[s_] * b - cy
            far = np.sqrt(np.maximum(x0 ** 2, (x0 + b) ** 2) + np.maximum(y0 ** 2, (y0 + b) ** 2))
            nx = np.where((x0 <= 0) & (x0 + b >= 0), 0, np.minimum(abs(x0), abs(x0 + b)))
            ny = np.where((y0 <= 0) & (y0 + b >= 0), 0, np.minimum(abs(y0), abs(y0 + b)))
            whole = far <= r[j] - dmax - EPS + (0.5 * b if broken else 0.0)
            rim = ~whole & ~(np.hypot(nx, ny) > r[j] + dmax + EPS)
            tot = P[sid[s_[whole]]].sum(axis=0)
            rs = sid[s_[rim]]
            tot = tot + P[rs[crossing_mask(o[rs], d[rs], L[rs], c[j], n[j], r[j], et)]].sum(axis=0)
            uc = uid[np.all(np.abs(q[uid] - c[j]) <= r[j] + NEAR, axis=1)]
            tot = tot + P[uc[crossing_mask(o[uc], d[uc], L[uc], c[j], n[j], r[j], et)]].sum(axis=0)
            out[k] = tot
            pairs["rim"] += len(rs)
            pairs["unsure"] += len(uc)
    return out, pairs


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--res", type=int, default=256)
    ap.add_argument("--bins", default="1,0.5", help="bin sides, in texels")
    ap.add_argument("--sample", type=int, default=1500)
    ap.add_argument("--broken", action="store_true")
    a = ap.parse_args()
    from detp_bake.detp_addon import crossings as X

    cap = capture(a.res)
    o, d, L, P, c, n, r, et, clip = (cap[k] for k in ("o", "d", "L", "P", "c", "n", "r", "et", "clip"))
    S = np.random.default_rng(0).choice(len(c), min(a.sample, len(c)), replace=False)
    from detp_bake.detp_addon.inputs import Rays, Targets

    rays, sampled = Rays(o, d, L, P, et), Targets(c[S], n[S], r[S], clip=None if clip is None else clip[S])
    ref = X.end_gather(rays, sampled)
    grid = X._gather_grid(c[S], n[S], r[S], X.segments_pad(rays, sampled), None)
    cid = X.end_cells(grid, o + L[:, None] * d)
    cand = int(grid.cell_count[cid[cid >= 0]].sum())
    print(f"{a.res}^2: one batch, {len(o)} segments, {len(c)} flush discs, {len(S)} sampled, "
          f"end_gather candidates {cand}, median r {np.median(r[S]) * a.res / 2:.2f} texels")
    for bt in [float(x) for x in a.bins.split(",")]:
        out, pairs = lattice(cap, S, bt * 2.0 / a.res, a.broken)
        err = float(np.abs(out - ref).max() / max(np.abs(ref).max(), 1e-300))
        tot = sum(pairs.values())
        print(f"  bins {bt} texel{' (BROKEN)' if a.broken else ''}: max diff {err:.2e} of the largest; point-by-point "
              f"pairs {tot} ({pairs}) = {tot / cand:.3f} of the candidates")


if __name__ == "__main__":
    main()
