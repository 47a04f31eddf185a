"""The scrambled Halton stream that drives photon paths (detp_addon.sampling.HaltonStream)."""
import numpy as np
import pytest

from detp_bake.detp_addon.sampling import HaltonStream, uniform_disk


def test_each_point_is_uniform_over_scrambles():
    """Unbiasedness rests on every point being uniform in the cube over the random scrambles. Over 2,000
    seeds the mean of one coordinate has sigma sqrt(1/12/2000) = 0.0065: 4 sigma is 0.026."""
    for index in (0, 1, 7, 12345):
        xs = np.array([HaltonStream(s, [index]).random(1)[0] for s in range(2000)])
        assert abs(xs.mean() - 0.5) < 0.026
        assert abs((xs < 0.25).mean() - 0.25) < 4 * np.sqrt(0.25 * 0.75 / 2000)
        assert xs.min() >= 0.0 and xs.max() < 1.0


def test_integration_error_falls_faster_than_monte_carlo():
    """The integral of x*y over the unit square (1/4) with N points: independent points have sigma
    sqrt((1/9 - 1/16) / N) (0.0022 at N = 10,000). Halton's error is O(log^2 N / N); over 20 scrambles
    its RMS must be under a tenth of that sigma (measured: 1/36)."""
    N = 10_000
    errs = []
    for s in range(20):
        q = HaltonStream(s, np.arange(N))
        errs.append((q.random(N) * q.random(N)).mean() - 0.25)
    assert np.sqrt(np.mean(np.square(errs))) < 0.1 * np.sqrt((1 / 9 - 1 / 16) / N)


def test_stream_is_deterministic_extensible_and_sized():
    a = HaltonStream((3, 1), np.arange(1000))
    b = HaltonStream((3, 1), np.arange(1000))
    np.testing.assert_array_equal(a.uniform(-1, 1, (1000, 2)), b.uniform(-1, 1, (1000, 2)))
    # Points 500..999 alone are the same points: batches continue one sequence.
    c = HaltonStream((3, 1), np.arange(500, 1000))
    whole = HaltonStream((3, 1), np.arange(1000)).uniform(-1, 1, (1000, 2))
    np.testing.assert_array_equal(c.uniform(-1, 1, (500, 2)), whole[500:])
    assert not np.array_equal(HaltonStream(4, np.arange(100)).random(100), HaltonStream(5, np.arange(100)).random(100))
    with pytest.raises(ValueError):
        HaltonStream(0, np.arange(10)).random(11)
    # Samplers draw through it like through a numpy Generator.
    xy = uniform_disk(HaltonStream(0, np.arange(4096)), 4096)
    assert np.all((xy ** 2).sum(axis=1) <= 1.0) and abs(xy.mean()) < 0.01
