"""Records cross process boundaries by field name (detp_addon/records.py): the worker's result file
(jobio.save_report / load_report), the job file's discs and settings, and a Dask task's BatchFlux
(distributed._pack / _unpack). Every field gets a value of its own, so a field read into another's place,
or dropped, fails the round trip; a name the reader does not know is refused by name."""
import dataclasses

import numpy as np
import pytest

from detp_bake.detp_addon import distributed as D
from detp_bake.detp_addon import jobio
from detp_bake.detp_addon.bake import BakeReport, BakeSettings
from detp_bake.detp_addon.batches import BatchFlux
from detp_bake.detp_addon.discs import DiscSet
from detp_bake.detp_addon.records import RecordError, build

from test_engine import _plane_mesh


def _discs(rng, name="floor", M=5):
    return DiscSet(name, rng.random((M, 3)), rng.random((M, 3)), rng.random(M), rng.random((M, 3)), "CORNER",
                   rng.integers(-1, M, 7), 3, reach=rng.random(M), inward=rng.random((M, 3)),
                   radius_cap=rng.random(M), neighbours=rng.integers(0, M, (4, 2)))


def _same_field(a, b):
    if isinstance(a, DiscSet):
        for f in dataclasses.fields(DiscSet):
            _same_field(getattr(a, f.name), getattr(b, f.name))
    elif isinstance(a, (list, tuple)) and a and isinstance(a[0], (np.ndarray, DiscSet)):
        assert len(a) == len(b)
        for x, y in zip(a, b):
            _same_field(x, y)
    elif isinstance(a, np.ndarray) or isinstance(b, np.ndarray):
        assert np.array_equal(np.asarray(a), np.asarray(b), equal_nan=True)
    elif isinstance(a, float) and np.isnan(a):
        assert np.isnan(b)
    else:
        assert a == b


def test_the_report_survives_the_result_file_field_by_field(tmp_path):
    rng = np.random.default_rng(1)
    rep = BakeReport([_discs(rng), _discs(rng, "wall", 3)], [rng.random((5, 3)), rng.random((3, 3))],
                     [rng.random(5), rng.random(3)], {"trace_s": 1.5, "estimate_s": 2.25}, 123_456, 654_321,
                     "GPU", "llvmpipe (EGL)", rng.random(3), ["a warning"], expected_error=0.0321,
                     stop_reason="quality", light_weights=[0.25, 0.75], radius_scale=1.375, noise_factor=0.625,
                     distributed={"workers": 3}, exact_direct=[rng.random((5, 3)), rng.random((3, 3))],
                     exact_share=[rng.random(5), rng.random(3)])
    path = tmp_path / "r.npz"
    jobio.save_report(path, rep)
    back = jobio.load_report(path)
    for f in dataclasses.fields(BakeReport):
        _same_field(getattr(rep, f.name), getattr(back, f.name))
    rep.expected_error = float("nan")  # no measure: NaN survives too
    rep.exact_direct = rep.exact_share = None  # (no quiet light: none)
    jobio.save_report(path, rep)
    back = jobio.load_report(path)
    assert np.isnan(back.expected_error) and back.exact_direct is None and back.exact_share is None


def test_the_job_file_keeps_every_setting_and_refuses_an_unknown_one(tmp_path):
    tris, mesh = _plane_mesh(n=2)
    from detp_bake.detp_addon.scene import PointLight, Scene

    scene = Scene(tris, np.full((len(tris), 3), 0.5), np.zeros((len(tris), 3)),
                  lights=[PointLight(np.array([0, 0, 1.0]), np.ones(3))])
    s = BakeSettings(photons=12_345, max_bounces=7, seed=11, radius=0.125, backend="CPU", quality=0.04)
    rng = np.random.default_rng(2)
    ds = _discs(rng)
    path = tmp_path / "j.npz"
    jobio.save_job(path, scene, [mesh, ds], s)
    _, meshes, back = jobio.load_job(path)
    assert back == s
    _same_field(ds, meshes[1])
    with pytest.raises(RecordError, match="BakeSettings.*unknown field.*photon_count"):
        build(BakeSettings, {**dataclasses.asdict(s), "photon_count": 1})


def test_a_dask_tasks_batch_flux_goes_by_name():
    rng = np.random.default_rng(3)
    bf = BatchFlux(rng.random((4, 4)), rng.random(3), 1000, 2000, rng.random(4), rng.random(4), 5, 0.5, 0.25)
    back, workers, backends, warnings = D._unpack(D._pack(bf, {"w1": 5}, {"CPU": 5}, ["w"]))
    for f in dataclasses.fields(BatchFlux):
        _same_field(getattr(bf, f.name), getattr(back, f.name))
    assert (workers, backends, tuple(warnings)) == ({"w1": 5}, {"CPU": 5}, ("w",))
    with pytest.raises(RecordError, match="missing field.*acc"):
        build(BatchFlux, {"emitted": np.zeros(3), "photons": 1, "segments": 1, "alt": np.zeros(1)})
