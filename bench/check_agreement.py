# SPDX-License-Identifier: GPL-3.0-or-later
"""Where the GPU and CPU backends disagree on a seed-table scene, check that
every disagreement lies in the float32 ambiguity band of the tests.

    python bench/check_agreement.py [DISCS RAYS]      (default 100000 500000)
"""
import os
import sys

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)
sys.path.insert(0, os.path.join(os.path.dirname(HERE), "tests"))
import seed_table  # noqa: E402

estimate, _ = seed_table._import_package()
from detp_bake.detp_addon.backends import gpu_disc_flux  # noqa: E402
from test_gpu_estimate import flux_bounds  # noqa: E402


def main():
    M, N = (int(sys.argv[1]), int(sys.argv[2])) if len(sys.argv) > 2 else (100000, 500000)
    import math
    sc = seed_table.scene(M, N, seed=1000 + int(math.log10(M)) * 10 + N // M)
    o, d, L, P, c, n, r = sc
    cpu = estimate.disc_flux(*sc, backend="cpu")
    for mode in ("compute", "fragment"):
        g = gpu_disc_flux(*sc, mode=mode)
        rel = np.abs(g.sum(1) - cpu.sum(1)) / np.maximum(cpu.sum(1), 1e-12)
        bad = np.nonzero(rel > 1e-4)[0]
        print(f"{mode}: {len(bad)} of {M} discs differ from the CPU backend by more than 1e-4 relative")
        if len(bad):
            tight, loose, brute = flux_bounds(o, d, L, P, c[bad], n[bad], r[bad])
            slack = 1e-5 * loose + 1e-9
            inside = np.all((g[bad] >= tight - slack) & (g[bad] <= loose + slack), axis=1)
            print(f"  all inside the float32 band [tight, loose]: {bool(inside.all())}; "
                  f"CPU backend equals brute there: {bool(np.allclose(cpu[bad], brute, rtol=1e-12, atol=1e-12))}")
            for k, j in enumerate(bad):
                print(f"  disc {j}: gpu {g[j].sum():.6f} cpu {cpu[j].sum():.6f} tight {tight[k].sum():.6f} "
                      f"loose {loose[k].sum():.6f}")


if __name__ == "__main__":
    main()
