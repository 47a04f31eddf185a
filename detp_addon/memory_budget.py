# SPDX-License-Identifier: GPL-3.0-or-later
"""A bake's memory, estimated before the work, against a budget: lightmaps before any texel is prepared,
vertex bakes once the meshes are read.

Lightmaps. A texel costs about BYTES_PER_TEXEL while it is baked (its disc, clip chords, plane index, shadow
rays, the photon pass' gathers and the denoiser's filter): measured (peak RSS of ``python -m detp_bake bake
--target IMAGE_TEXTURES``, a 1 m^2 floor whose UV square fills the map, 20,000 photons, CPU backend; issue 24)
393 MB at 8^2 (the process itself), 826 MB at 512^2, 2,121 MB at 1024^2: 1,730 bytes a texel between the two,
rounded up. Maps that do not fit at once are made and baked in pieces of rows (pieces.py): then a piece costs
that, and the whole maps only their results (HELD_BYTES_PER_TEXEL), until the images are written
(WRITE_BYTES_PER_TEXEL). ``estimate`` is the peak in the fewest pieces the smallest budget allows (the process,
the results and the smallest piece, or the writing); ``piece_texels`` sizes the pieces for a budget;
``check_halo`` refuses, once the radius is known, a budget too small for a piece and the rows of halo the
denoiser reads beside it. The estimate counts every texel of the map as covered, so a map its UVs fill partly
is over-estimated (never under).

Vertex bakes: a bake's peak grows with its discs (discs.disc_count: one per vertex and normal of its faces, so
a flat-shaded mesh has several a vertex): measured 625 MB at 123,201 vertices and 1,612 MB at 491,401 (a smooth
grid plane, a disc a vertex, 20,000 photons, CPU backend): 2,810 bytes a disc between the two, rounded up to
BYTES_PER_DISC, and the process (PROCESS_BYTES) beside them. A flat-shaded grid of 123,201 vertices has 489,998
discs: 1,735 MB measured (bench/lightmap_memory.py --vertex 350 --flat), 1,970 MB by the estimate (370 MB
when it counted vertices).

The budget: the preference *Bake Memory* in MB, or with 0 (the default) the environment variable
DETP_BAKE_MEMORY_MB if set, else three quarters of this machine's physical memory. Past it the bake is
refused, naming the largest resolution (or texel density) that fits: a 16384^2 map is refused before its UV
map or texels are made, not after minutes of work.
"""
from __future__ import annotations

import math
import os

from .errors import SettingsError

BYTES_PER_TEXEL = 1_950  # a texel while its piece is baked (discs, chords, plane index, filter, sums)
# (1,800 until 2026-12-25; then a whole map's texels are also kept for its next bake, about 150 bytes a texel
# more: pieces.TexelSource.discs. The demo's 7 maps of 512² at 1 M photons peaked at 3.68 GB, then 3.91 GB,
# against this estimate's 4.07 GB.)
# Kept for the whole map while its pieces are baked (pieces.py): the value (3 float64), its noise and radius,
# the disc index and island label of every texel of the map (int32), 48 bytes, rounded up.
HELD_BYTES_PER_TEXEL = 64
# Writing the images (bake_job._write_images, write.LightmapWriter), with the results still held: the
# float64 image and its margin fill (24 + 8 labels + masks), the float32 copy staged for the EXR (12), the
# EXR's top-down copy (12), the RGBA buffer and Blender's image (16 + 16): 88 bytes beside the 48 held,
# rounded up.
WRITE_BYTES_PER_TEXEL = 160
PROCESS_BYTES = 500 << 20  # Blender, numpy and the scene before any texel (393 MB measured at 8^2), rounded up
MIN_PIECE_ROWS = 64  # the smallest piece the budget must allow: this many rows of the widest map
MIN_KEPT_ROWS = 16  # a piece's own rows, at least, beside its denoise halo (pieces.halo_rows)
BYTES_PER_DISC = 3_000
AUTO_SHARE = 0.75  # of the physical memory, with the preference at 0
FALLBACK_BYTES = 8 << 30  # when the physical memory cannot be read
ENV = "DETP_BAKE_MEMORY_MB"  # the budget in MB where the preference is 0 (the command line, a farm's jobs)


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
    """(bytes, what they are) of the bake memory budget for the preference's value in MB (0: the environment
    variable DETP_BAKE_MEMORY_MB if set, else 3/4 of the physical memory)."""
    if memory_mb and memory_mb > 0:
        return int(memory_mb) << 20, f"the preference Bake Memory ({int(memory_mb):,} MB)"
    env = os.environ.get(ENV, "").strip()
    if env:
        try:
            mb = int(env)
        except ValueError:
            mb = 0
        if mb <= 0:
            raise SettingsError(f"{ENV} must be a whole number of MB > 0, not {env!r}")
        return mb << 20, f"{ENV} ({mb:,} MB)"
    phys = physical_memory()
    if phys is None:
        return FALLBACK_BYTES, "8 GB (Bake Memory at 0, and this machine's memory unknown)"
    return int(phys * AUTO_SHARE), (f"3/4 of this machine's {phys / 2 ** 30:.1f} GB (the preference Bake "
                                    "Memory at 0)")


def _texels(sizes):
    return sum(int(w) * int(h) for w, h in sizes)


def estimate(sizes) -> int:
    """Peak bytes of a bake of lightmaps of ``sizes`` [(width, height), ...] in the fewest pieces the smallest
    budget allows: the process, the results held for every map and the smallest piece (MIN_PIECE_ROWS rows of
    the widest map) or, writing, the images; one piece (everything at once) where that is less."""
    n = _texels(sizes)
    one = PROCESS_BYTES + BYTES_PER_TEXEL * n
    piece = min(n, MIN_PIECE_ROWS * max(int(w) for w, _h in sizes)) if sizes else 0
    pieces = PROCESS_BYTES + max(HELD_BYTES_PER_TEXEL * n + BYTES_PER_TEXEL * piece, WRITE_BYTES_PER_TEXEL * n)
    return min(one, pieces)


def fits_at_once(sizes, budget_bytes: int) -> bool:
    """Whether the maps of ``sizes`` are baked in one piece within ``budget_bytes`` (no piece, no halo)."""
    return PROCESS_BYTES + BYTES_PER_TEXEL * _texels(sizes) <= budget_bytes


def piece_texels(sizes, budget_bytes: int) -> int:
    """Texels of a piece (halo included, pieces.py) within ``budget_bytes``: every map's texels if they fit at
    once, else what the budget leaves beside the results held (at least MIN_PIECE_ROWS rows of the widest)."""
    n = _texels(sizes)
    if fits_at_once(sizes, budget_bytes):
        return n
    free = budget_bytes - PROCESS_BYTES - HELD_BYTES_PER_TEXEL * n
    floor = MIN_PIECE_ROWS * max((int(w) for w, _h in sizes), default=1)
    return int(max(floor, free // BYTES_PER_TEXEL))


def _gb(b):
    return f"{b / 2 ** 30:.1f} GB" if b >= 2 ** 30 else f"{b / 2 ** 20:.0f} MB"


def check_halo(sizes, halos, budget_bytes: int, where: str):
    """Once the maps' denoise reach is known (pieces.halo_rows, from the radius: the photon count's noise
    floor): refuse maps whose smallest piece, MIN_KEPT_ROWS rows and the halo of rows the denoiser reads on
    either side, does not fit beside the results held. (Not where the maps fit at once: no piece, no halo.)"""
    if fits_at_once(sizes, budget_bytes):
        return
    n = _texels(sizes)
    for (w, h), halo in zip(sizes, halos):
        rows = min(int(h), MIN_KEPT_ROWS + 2 * int(halo))
        need = PROCESS_BYTES + HELD_BYTES_PER_TEXEL * n + BYTES_PER_TEXEL * int(w) * rows
        if need > budget_bytes:
            raise SettingsError(
                f"a lightmap of {w:,} x {h:,} is baked in pieces of rows, and the denoiser reads {halo:,} rows "
                f"on either side of each (its reach, twice the texels' radius times the strength): the smallest "
                f"piece would need about {_gb(need)}, past the bake memory budget of {_gb(budget_bytes)}, {where}: "
                "more photons (a smaller radius), a lower denoise strength, denoise off or a lower resolution fit")


def check(sizes, budget_bytes: int, where: str, texels_per_meter: float = 0.0):
    """Refuse lightmaps of ``sizes`` past ``budget_bytes`` (a SettingsError naming what fits)."""
    need = estimate(sizes)
    if need <= budget_bytes:
        return
    n = len(sizes)
    what = (f"{n} lightmaps of {sizes[0][0]:,} x {sizes[0][1]:,}" if n > 1 and len(set(sizes)) == 1 else
            f"a lightmap of {sizes[0][0]:,} x {sizes[0][1]:,}" if n == 1 else f"{n} lightmaps")
    # The largest scale of every map that fits (by bisection: the estimate grows with the scale).
    lo, hi = 0.0, 1.0
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        if estimate([(max(1, int(w * mid)), max(1, int(h * mid))) for w, h in sizes]) <= budget_bytes:
            lo = mid
        else:
            hi = mid
    if texels_per_meter > 0:
        fits = f"the largest density that fits is {math.floor(texels_per_meter * lo):,} texels per metre"
    else:
        side = max(sizes)[0]
        largest = int(side * lo)
        fits = (f"the largest resolution that fits is {largest:,}" if largest >= 8 else
                "not even 8 x 8 fits")
    raise SettingsError(f"{what} would need about {_gb(need)} (the results at {WRITE_BYTES_PER_TEXEL:,} bytes a "
                        f"texel, baked in pieces), past the bake memory budget of {_gb(budget_bytes)}, {where}: "
                        f"{fits}")


def check_discs(counts, budget_bytes: int, where: str):
    """Refuse a vertex bake of meshes with ``counts`` {name: discs} (discs.disc_count: a vertex per normal of
    its faces, so a flat-shaded cube's 8 vertices are 24 discs) past ``budget_bytes``."""
    total = sum(int(n) for n in counts.values())
    need = PROCESS_BYTES + BYTES_PER_DISC * total
    if need <= budget_bytes:
        return
    fit = max(0, budget_bytes - PROCESS_BYTES) // BYTES_PER_DISC
    name, n = max(counts.items(), key=lambda kv: kv[1])
    what = f"'{name}'" + (f" and {len(counts) - 1} other meshes" if len(counts) > 1 else "")
    raise SettingsError(f"{what}: {total:,} discs (a disc per vertex and normal of its faces) would need about "
                        f"{_gb(need)} ({BYTES_PER_DISC:,} bytes a disc and the process), past the bake memory budget of "
                        f"{_gb(budget_bytes)}, {where}: at most {fit:,} discs fit; bake "
                        "fewer objects at a time, or smooth-shade them (a flat-shaded quad mesh has 4 discs a "
                        "vertex)")
