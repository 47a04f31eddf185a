# SPDX-License-Identifier: GPL-3.0-or-later
"""A bake's memory, estimated before the work, against a budget: lightmaps before any texel is prepared,
vertex bakes once the meshes are read.

The texel discs of every baked object are held at once (positions, normals, radii, clip chords, albedo,
the raster's candidates, the estimator's sums), so a bake's peak grows with the sum of its lightmaps' W x H.
Measured (peak RSS of ``python -m detp_bake bake --target IMAGE_TEXTURES``, a 1 m^2 floor whose UV square
fills the map, 20,000 photons, CPU backend; issue 24): 393 MB at 8^2 (the process itself), 826 MB at 512^2,
2,121 MB at 1024^2: 1,730 bytes a texel between the two, rounded up to BYTES_PER_TEXEL. The estimate counts
every texel of the map as covered, so a map its UVs fill partly is over-estimated (never under).

A vertex bake's peak grows with its discs, one per vertex (more where a vertex's faces disagree on the
normal): measured 625 MB at 123,201 vertices and 1,612 MB at 491,401 (a grid plane, 20,000 photons, CPU
backend): 2,810 bytes a vertex between the two, rounded up to BYTES_PER_VERTEX. Counted per vertex, not per
disc, so a flat-shaded mesh is under-estimated (up to 4x for quads): a refusal is never wrong, a pass may be.

The budget: the preference *Bake Memory* in MB, or with 0 (the default) three quarters of this
machine's physical memory. Past it the bake is refused, naming the largest resolution (or texel density)
that fits: a 16384^2 map is refused before its UV map or texels are made, not after minutes of work.
"""
from __future__ import annotations

import math
import os

from .errors import SettingsError

BYTES_PER_TEXEL = 1_800
BYTES_PER_VERTEX = 3_000
AUTO_SHARE = 0.75  # of the physical memory, with the preference at 0
FALLBACK_BYTES = 8 << 30  # when the physical memory cannot be read


def physical_memory() -> int | None:
    """This machine's physical memory in bytes (None where it cannot be read)."""
    try:
        return int(os.sysconf("SC_PAGE_SIZE")) * int(os.sysconf("SC_PHYS_PAGES"))
    except (AttributeError, ValueError, OSError):
        pass
    try:  # Windows
        import ctypes

        class _MemoryStatus(ctypes.Structure):
            _fields_ = [("dwLength", ctypes.c_ulong), ("dwMemoryLoad", ctypes.c_ulong),
                        ("ullTotalPhys", ctypes.c_ulonglong), ("ullAvailPhys", ctypes.c_ulonglong),
                        ("ullTotalPageFile", ctypes.c_ulonglong), ("ullAvailPageFile", ctypes.c_ulonglong),
                        ("ullTotalVirtual", ctypes.c_ulonglong), ("ullAvailVirtual", ctypes.c_ulonglong),
                        ("ullAvailExtendedVirtual", ctypes.c_ulonglong)]

        st = _MemoryStatus()
        st.dwLength = ctypes.sizeof(st)
        if ctypes.windll.kernel32.GlobalMemoryStatusEx(ctypes.byref(st)):
            return int(st.ullTotalPhys)
    except Exception:  # noqa: BLE001 (no such API here)
        pass
    return None


def budget(memory_mb: int = 0) -> tuple[int, str]:
    """(bytes, what they are) of the bake memory budget for the preference's value in MB."""
    if memory_mb and memory_mb > 0:
        return int(memory_mb) << 20, f"the preference Bake Memory ({int(memory_mb):,} MB)"
    phys = physical_memory()
    if phys is None:
        return FALLBACK_BYTES, "8 GB (Bake Memory at 0, and this machine's memory unknown)"
    return int(phys * AUTO_SHARE), (f"3/4 of this machine's {phys / 2 ** 30:.1f} GB (the preference Bake "
                                    "Memory at 0)")


def estimate(sizes) -> int:
    """Bytes for lightmaps of ``sizes`` [(width, height), ...], held at once."""
    return BYTES_PER_TEXEL * sum(int(w) * int(h) for w, h in sizes)


def _gb(b):
    return f"{b / 2 ** 30:.1f} GB" if b >= 2 ** 30 else f"{b / 2 ** 20:.0f} MB"


def check(sizes, budget_bytes: int, where: str, texels_per_meter: float = 0.0):
    """Refuse lightmaps of ``sizes`` past ``budget_bytes`` (a SettingsError naming what fits)."""
    need = estimate(sizes)
    if need <= budget_bytes:
        return
    n = len(sizes)
    what = (f"{n} lightmaps of {sizes[0][0]:,} x {sizes[0][1]:,}" if n > 1 and len(set(sizes)) == 1 else
            f"a lightmap of {sizes[0][0]:,} x {sizes[0][1]:,}" if n == 1 else f"{n} lightmaps")
    if texels_per_meter > 0:
        fits = f"the largest density that fits is {texels_per_meter * math.sqrt(budget_bytes / need):,.0f} texels per metre"
    else:
        side = max(sizes)[0]
        largest = int(math.isqrt(budget_bytes // (BYTES_PER_TEXEL * n)))
        largest = min(largest, side)
        fits = (f"the largest resolution that fits is {largest:,}" if largest >= 8 else
                "not even 8 x 8 fits")
    raise SettingsError(f"{what} would need about {_gb(need)} ({BYTES_PER_TEXEL:,} bytes a texel), past the "
                        f"bake memory budget of {_gb(budget_bytes)}, {where}: {fits}")


def check_vertices(counts, budget_bytes: int, where: str):
    """Refuse a vertex bake of meshes with ``counts`` {name: vertices} past ``budget_bytes``."""
    total = sum(int(n) for n in counts.values())
    need = BYTES_PER_VERTEX * total
    if need <= budget_bytes:
        return
    name, n = max(counts.items(), key=lambda kv: kv[1])
    what = f"'{name}'" + (f" and {len(counts) - 1} other meshes" if len(counts) > 1 else "")
    raise SettingsError(f"{what}: {total:,} vertices would need about {_gb(need)} ({BYTES_PER_VERTEX:,} bytes a "
                        f"vertex), past the bake memory budget of {_gb(budget_bytes)}, {where}: at most "
                        f"{budget_bytes // BYTES_PER_VERTEX:,} vertices fit; bake fewer objects at a time")
