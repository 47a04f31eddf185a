"""A fixed-radius hit-point photon map: the estimator DETP improves on (bench only, not product code).

E(x) ~ sum of the power of photon hits within distance r of x whose surface faces the same way (n_hit . n_x
> 0.5), over pi r^2. Hits are the ends of segments that landed on a surface; a uniform hash grid of cell r
finds them.
"""
import numpy as np


def hit_points(segments, normals_of_prim=None):
    """(points, power) of the segment ends that hit something (lengths below the escape length)."""
    pts, pw, dirs = [], [], []
    for s in segments:
        hit = s.hit if hasattr(s, "hit") else np.ones(len(s), dtype=bool)
        p = s.origins[hit] + s.lengths[hit, None] * s.directions[hit]
        pts.append(p)
        pw.append(s.power[hit])
        dirs.append(s.directions[hit])
    return np.concatenate(pts), np.concatenate(pw), np.concatenate(dirs)


def estimate(points, power, dirs, centers, normals, r):
    """Irradiance per centre from hits within r arriving at the front of the centre's normal."""
    M = len(centers)
    out = np.zeros((M, power.shape[1]))
    if len(points) == 0:
        return out
    lo = np.minimum(points.min(0), centers.min(0)) - r
    key_p = np.floor((points - lo) / r).astype(np.int64)
    dims = key_p.max(0) + 3
    h = (key_p[:, 0] * dims[1] + key_p[:, 1]) * dims[2] + key_p[:, 2]
    order = np.argsort(h, kind="stable")
    hs = h[order]
    key_c = np.floor((centers - lo) / r).astype(np.int64)
    for dx in (-1, 0, 1):
        for dy in (-1, 0, 1):
            for dz in (-1, 0, 1):
                kc = key_c + [dx, dy, dz]
                hc = (kc[:, 0] * dims[1] + kc[:, 1]) * dims[2] + kc[:, 2]
                a = np.searchsorted(hs, hc, "left")
                b = np.searchsorted(hs, hc, "right")
                cnt = b - a
                if cnt.sum() == 0:
                    continue
                ci = np.repeat(np.arange(M), cnt)
                k = np.arange(cnt.sum()) - np.repeat(np.cumsum(cnt) - cnt, cnt)
                pi = order[np.repeat(a, cnt) + k]
                dp = points[pi] - centers[ci]
                ok = (np.einsum("ij,ij->i", dp, dp) <= r * r) & (np.einsum("ij,ij->i", dirs[pi], normals[ci]) < 0)
                for ch in range(power.shape[1]):
                    out[:, ch] += np.bincount(ci[ok], power[pi[ok], ch], M)
    return out / (np.pi * r * r)
