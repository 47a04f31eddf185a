"""Geometry check for the texel-lattice gather (issue 13, bench/results/crossings.md): the share of the end-point
gather's candidate area that a lattice of bins of side b would still test point by point (the bins straddling
the disc's rim), for discs of radius r texels at random positions, against the gather grid's square of cells
(side GATHER_CELL r = 0.75 r) the disc's box touches. End points taken uniform in the plane.

    .venv/bin/python bench/lattice_rim.py
"""
import numpy as np


def main(trials=400, cell=0.75):
    rng = np.random.default_rng(1)
    for r in (3.2, 6.5):  # the noise-floor radius in texels at 256^2 and 512^2 (five-wall box, 1 M photons)
        for b in (0.25, 0.5, 1.0):
            cand = rim = inside = 0.0
            for _ in range(trials):
                c = rng.random(2) * 50 + 50
                h = cell * r
                lo, hi = np.floor((c - r) / h), np.floor((c + r) / h)
                cand += (hi - lo + 1).prod() * h * h
                i0, i1 = np.floor((c - r) / b) - 1, np.floor((c + r) / b) + 1
                X, Y = np.meshgrid(np.arange(i0[0], i1[0] + 1) * b, np.arange(i0[1], i1[1] + 1) * b, indexing="ij")
                dx0, dx1, dy0, dy1 = X - c[0], X + b - c[0], Y - c[1], Y + b - c[1]
                far = np.sqrt(np.maximum(dx0 ** 2, dx1 ** 2) + np.maximum(dy0 ** 2, dy1 ** 2))
                nx = np.where((dx0 <= 0) & (dx1 >= 0), 0, np.minimum(abs(dx0), abs(dx1)))
                ny = np.where((dy0 <= 0) & (dy1 >= 0), 0, np.minimum(abs(dy0), abs(dy1)))
                near = np.hypot(nx, ny)
                rim += ((far > r) & (near <= r)).sum() * b * b
                inside += (far <= r).sum()
            print(f"r = {r} texels, b = {b}: candidates / disc area {cand / trials / (np.pi * r * r):.2f}, "
                  f"rim bins' area / candidates' {rim / cand:.3f}, whole bins per disc {inside / trials:.0f}, "
                  f"bin rows {2 * r / b:.0f}")


if __name__ == "__main__":
    main()
