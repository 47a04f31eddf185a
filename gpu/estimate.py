# SPDX-License-Identifier: GPL-3.0-or-later
"""GPU backend of ``disc_flux``: not written yet (issue 3)."""


class GPUUnavailable(RuntimeError):
    """No usable GL context or GPU backend; the reason is the message."""


def disc_flux(o, d, L, P, c, n, r, *, end_tolerance, **options):
    raise GPUUnavailable("the GPU backend of disc_flux is not implemented yet (issue 3); use backend='cpu'")


def renderer():
    """The GL renderer string of the context the backend would use."""
    raise GPUUnavailable("the GPU backend is not implemented yet (issue 3)")
