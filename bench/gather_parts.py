"""Where the end-point gather's GPU time goes (issue 13): the bake with the gather shader swapped, in one process.

    .venv/bin/python bench/gather_parts.py [--res 256] [--variants full,i64,noacc,empty,full]

The five-wall box of bench/lightmap_limits.py, 1 M photons, GPU backend (compute mode). Variants of
``entry_gather.comp.glsl``, written next to it for the run and removed after (timing only: all but
``full`` and ``i64`` give wrong sums):

- ``full``: the shader as committed;
- ``i64``: the fixed-point sums in int64_t registers (GL_ARB_gpu_shader_int64) instead of two uint words;
- ``noacc``: the per-crossing sum replaced by one increment (the cost of summing the crossings' power);
- ``empty``: every invocation returns at once (the floor: buffers, uploads, dispatch, read-back).

Prints one JSON line per variant: gather GPU seconds, candidate pairs, whether the bake is bit-equal to the
first variant's, and the load.
"""
import argparse
import copy
import json
import os
import sys
import time

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(HERE)
sys.path.insert(0, HERE)
sys.path.insert(0, os.path.join(ROOT, "tests"))

import numpy as np  # noqa: E402

from speed_accuracy import _import_package  # noqa: E402

_import_package()

SHADERS = os.path.join(ROOT, "gpu", "shaders")
ACC = """        any = true;
        for (int ch = 0; ch < CHANNELS; ++ch) {
            int v = seg_p[i * uint(CHANNELS) + uint(ch)];
            uint uv = uint(v);
            uint old = sum_lo[ch];
            sum_lo[ch] = old + uv;
            sum_hi[ch] += ((old + uv < old) ? 1u : 0u) + (v < 0 ? 0xFFFFFFFFu : 0u);
        }"""


def variants(src):
    assert ACC in src, "entry_gather.comp.glsl changed: update bench/gather_parts.py"
    out = {"full": src, "noacc": src.replace(ACC, "        any = true;\n        sum_lo[0] += 1u;")}
    out["empty"] = src.replace("    uvec4 wk = work[k];", "    uvec4 wk = work[k];\n    if (wk.z != 0xFFFFFFFFu) {"
                               " if (wk.x == 0xFFFFFFFFu) atomicAdd(acc[0], 1u); return; }", 1)
    s = src.replace("#version 430\n", "#version 430\n#extension GL_ARB_gpu_shader_int64 : require\n", 1)
    s = s.replace("""    uint sum_lo[CHANNELS];
    uint sum_hi[CHANNELS];
    for (int ch = 0; ch < CHANNELS; ++ch) { sum_lo[ch] = 0u; sum_hi[ch] = 0u; }""",
                  "    int64_t sum[CHANNELS];\n    for (int ch = 0; ch < CHANNELS; ++ch) sum[ch] = 0l;")
    s = s.replace(ACC, "        any = true;\n        for (int ch = 0; ch < CHANNELS; ++ch) "
                  "sum[ch] += int64_t(seg_p[i * uint(CHANNELS) + uint(ch)]);")
    s = s.replace("""        uint old = atomicAdd(acc[a], sum_lo[ch]);
        uint carry = (old + sum_lo[ch] < old) ? 1u : 0u;
        uint high = sum_hi[ch] + carry;""", """        uvec2 w = unpackUint2x32(uint64_t(sum[ch]));
        uint old = atomicAdd(acc[a], w.x);
        uint carry = (old + w.x < old) ? 1u : 0u;
        uint high = w.y + carry;""")
    assert "sum_lo" not in s
    out["i64"] = s
    return out


def load():
    return os.getloadavg()[0]


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--res", type=int, default=256)
    ap.add_argument("--variants", default="full,i64,noacc,empty,full")
    ap.add_argument("--photons", type=float, default=1e6)
    a = ap.parse_args()
    from detp_bake.detp_addon.bake import BakeSettings, bake
    from detp_bake.gpu import context as C
    from test_gpu_limits import box_lightmap

    src = open(os.path.join(SHADERS, "entry_gather.comp.glsl")).read()
    var = variants(src)
    names = a.variants.split(",")
    files = {}
    for v in set(names):
        files[v] = f"_bench_gather_{v}.comp.glsl"
        with open(os.path.join(SHADERS, files[v]), "w") as f:
            f.write(var[v])
    cls = C.GPUContext
    orig = cls.compute
    cur = {}

    def compute(self, name, **d):
        return orig(self, cur["f"] if name == "entry_gather.comp.glsl" else name, **d)

    cls.compute = compute
    photons = int(a.photons)
    scene, meshes = box_lightmap(a.res, photons)
    ref = None
    try:
        for v in names:
            cur["f"] = files[v]
            T = {}
            s = BakeSettings(photons=photons, backend="GPU", direct="shadow_rays", gpu_options={"timings": T})
            l0 = load()
            t = time.perf_counter()
            rep = bake(scene, copy.deepcopy(meshes), s)
            total = time.perf_counter() - t
            val = np.concatenate(rep.values)
            ref = val if ref is None else ref
            print(json.dumps({"res": a.res, "variant": v, "total_s": round(total, 2),
                              "gather_gpu_s": round(T.get("gather_gpu_s", float("nan")), 2),
                              "pairs": T.get("gather_pairs"), "bit_equal_first": bool(np.array_equal(val, ref)),
                              "load": [l0, load()]}), flush=True)
    finally:
        cls.compute = orig
        for f in files.values():
            os.remove(os.path.join(SHADERS, f))


if __name__ == "__main__":
    main()
