"""The Cornell box's Cycles vertex reference at 4096 spp, 64 bounces (issue 27's vertex goal): the committed
2048-spp 64-bounce bake (bench/refs/cornell_cycles_2048spp_64bounces.npz, seed 12345) and a second one of
another seed (this script: seed 54321, the same settings, cached beside it), averaged. The two halves'
difference measures the reference's own noise.

    .venv/bin/python bench/cornell_ref4096.py      # bakes the second half if it is not there (many minutes)

``reference()`` (for the benches): (per-object 4096-spp values, per-object half difference (a - b) / 2), both
red channel per vertex, the same order as scenes.cornell()'s objects.
"""
import os
import sys

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)

import numpy as np  # noqa: E402

REFS = os.path.join(HERE, "refs")
FIRST = os.path.join(REFS, "cornell_cycles_2048spp_64bounces.npz")
SECOND_SEED = 54321
SECOND = os.path.join(REFS, f"cornell_cycles_2048spp_64bounces_s{SECOND_SEED}.npz")


def reference(n_objects=7):
    a = np.load(FIRST)
    if not os.path.exists(SECOND):  # (the second half not baked yet: the 2048-spp one, its noise unknown)
        print(f"reference: {SECOND} is not there: 2048 spp only, its noise not taken out", flush=True)
        return [a[f"o{i}"] for i in range(n_objects)], [np.zeros_like(a[f"o{i}"]) for i in range(n_objects)]
    b = np.load(SECOND)
    ref = [0.5 * (a[f"o{i}"] + b[f"o{i}"]) for i in range(n_objects)]
    half = [0.5 * (a[f"o{i}"] - b[f"o{i}"]) for i in range(n_objects)]
    return ref, half


def main():
    if os.path.exists(SECOND):
        print(f"{SECOND} is there")
    else:
        from speed_accuracy import _import_package  # (links the package, imports bpy)

        _import_package()
        import scenes as S

        objs, _ = S.cornell()
        vals, dt = S.cycles_bake(objs, 2048, seed=SECOND_SEED, bounces=64)
        np.savez_compressed(SECOND, seconds=dt, command=f"bench/cornell_ref4096.py: Cycles DIFFUSE vertex bake, "
                            f"2048 spp, no adaptive sampling, seed {SECOND_SEED}, diffuse and max bounces 64 "
                            "(scenes.cycles_bake, as speed_accuracy.py's cached reference)",
                            **{f"o{i}": v for i, v in enumerate(vals)})
        print(f"baked {SECOND} ({dt:.0f} s, shared machine)")
    ref, half = reference()
    r, h = np.concatenate(ref), np.concatenate(half)
    # the 4096-spp mean's own noise: each half's noise is |a - b| / sqrt(2), the mean's half of that
    print(f"4096-spp reference: mean {r.mean():.4f}, own noise {np.sqrt(np.mean(h ** 2)) / r.mean():.4%} "
          f"(each 2048-spp half: {np.sqrt(2 * np.mean(h ** 2)) / r.mean():.4%})")


if __name__ == "__main__":
    main()
