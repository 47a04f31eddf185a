"""The distributed bake (detp_addon/distributed.py): photon batches on a Dask cluster.

Every comparison here is exact (bits), not statistical: a cluster runs the same batches (batch i depends on
(seed, stream, i) only) and adds them in the same tree as the in-process bake, so any difference at all is a
bug. One LocalCluster of 3 worker processes on loopback serves the file (started once: ~3 s); the scene is
a small lit room (2 lights: the pilot split runs, shadow rays, clipped discs) and a few dozen batches.
"""
import contextlib
import dataclasses
import os
import signal
import socket
import subprocess
import sys
import time

import numpy as np
import pytest

pytest.importorskip("distributed")

from detp_bake.detp_addon import distributed as D  # noqa: E402
from detp_bake.detp_addon.bake import BakeSettings, bake  # noqa: E402
from detp_bake.detp_addon.errors import DetpError, SettingsError  # noqa: E402
from detp_bake.detp_addon.photons import Cancelled  # noqa: E402
from detp_bake.detp_addon.scene import AreaLight, PointLight, Scene  # noqa: E402

from test_engine import _plane_mesh, box_triangles  # noqa: E402


def _room():
    """A floor (the baked mesh, 24 x 24 quads) in a closed grey box, a point and an area light."""
    tris, mesh = _plane_mesh(n=24, size=2.0, albedo=(0.6, 0.5, 0.4))
    box = box_triangles(-1.2, 1.2) + np.array([0, 0, 1.15])
    alltris = np.concatenate([tris, box])
    albedo = np.concatenate([np.tile([0.6, 0.5, 0.4], (len(tris), 1)), np.full((len(box), 3), 0.7)])
    lights = [PointLight(np.array([0.3, 0, 1.0]), np.array([30.0] * 3)),
              AreaLight(np.array([0, 0, 2.2]), np.array([0.3, 0, 0]), np.array([0, 0.3, 0]),
                        np.array([0, 0, -1.0]), np.array([20.0] * 3))]
    return Scene(alltris, albedo, np.zeros((len(alltris), 3)), lights=lights), mesh


SETTINGS = BakeSettings(photons=40_000, backend="CPU", seed=3, batch_size=4096, direct="shadow_rays")


@pytest.fixture(scope="module")
def room():
    return _room()


@pytest.fixture(scope="module")
def cluster():
    with D.Cluster.open(workers=3) as c:
        yield c


@pytest.fixture(scope="module")
def in_process(room):
    """The in-process bakes the cluster's must equal: the fixed budget and a quality target."""
    scene, mesh = room
    return {"fixed": bake(scene, [mesh], SETTINGS),
            "quality": bake(scene, [mesh], dataclasses.replace(SETTINGS, quality=0.07, max_photons=200_000))}


def _on(cluster, scene, mesh, settings, **kw):
    """bake() on ``cluster``, the report's distributed entry filled as bake_on_cluster fills it."""
    runners = []

    def runner(*a):
        runners.append(D.ClusterBatches(cluster, settings, *a))
        return runners[-1]

    rep = bake(scene, [mesh], settings, runner=runner, **kw)
    rep.distributed = runners[0].info()
    runners[0].close()
    return rep


def _left_on(cluster, wait=20.0):
    """The bake tasks the scheduler still holds, after waiting up to ``wait`` s for them to go."""
    def left():
        return cluster.client.run_on_scheduler(
            lambda dask_scheduler: [k for k in dask_scheduler.tasks if str(k).startswith("detp-")])

    end = time.monotonic() + wait
    while left() and time.monotonic() < end:
        time.sleep(0.2)
    return left()


def _same(a, b):
    assert np.array_equal(a.values[0], b.values[0])
    assert np.array_equal(a.noise[0], b.noise[0], equal_nan=True)
    assert np.array_equal(a.emitted_power, b.emitted_power)
    assert (a.photons, a.segments, a.stop_reason) == (b.photons, b.segments, b.stop_reason)
    assert a.expected_error == b.expected_error and a.light_weights == b.light_weights


def test_in_process_bake_imports_no_dask(pkg_path):
    """The default path (no cluster asked for) must not import dask: Blender's start-up and the worker stay
    as fast as before. (Fails if distributed.py imported dask at its top and bake.py imported it.)"""
    code = ("import sys; sys.path.insert(0, 'tests'); import numpy as np; from test_engine import _plane_mesh; "
            "from detp_bake.detp_addon.bake import BakeSettings, bake; "
            "from detp_bake.detp_addon.scene import PointLight, Scene; t, m = _plane_mesh(); "
            "s = Scene(t, np.full((len(t), 3), 0.5), np.zeros((len(t), 3)), "
            "lights=[PointLight(np.array([0, 0, 1.0]), np.ones(3))]); "
            "r = bake(s, [m], BakeSettings(photons=5000, backend='CPU', direct='shadow_rays')); "
            "assert r.summary()['distributed'] is None; "
            "print(sorted(k for k in sys.modules if k.split('.')[0] in ('dask', 'distributed')))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120,
                         cwd=os.path.dirname(os.path.dirname(os.path.abspath(__file__))),
                         env={**os.environ, "PYTHONPATH": pkg_path})
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip().splitlines()[-1] == "[]"


def test_cluster_bake_is_the_in_process_bake_bit_for_bit(room, cluster, in_process):
    """Same seed and settings: the same bake, bit for bit, in process and on 1 and 3 workers; the JSON entry
    says where it ran, and no batch's accumulator came back to the client (one per sum only)."""
    scene, mesh = room
    ref = in_process["fixed"]
    assert ref.summary()["distributed"] is None
    with D.Cluster.open(workers=1) as one:
        on_one = _on(one, scene, mesh, SETTINGS)
    on_three = _on(cluster, scene, mesh, SETTINGS)
    _same(ref, on_one)
    _same(ref, on_three)
    d = on_three.summary()["distributed"]
    assert d["scheduler"] == cluster.address and d["workers"] == 3 and d["local"] is True
    assert on_one.summary()["distributed"]["workers"] == 1
    n_batches = sum(d["batches_per_worker"].values())
    # 2 pilot sums of one batch each, then the fixed pass' 10 batches.
    assert n_batches == 2 + 10 and set(d["batches_per_worker"]) <= set(cluster.workers)
    M = len(ref.values[0])
    one_sum = M * (4 + 1) * 8 + 100  # a BatchFlux: acc, alt; emitted and a few scalars
    assert d["sums"] == 3 and d["bytes_received"] <= d["sums"] * one_sum < n_batches * one_sum
    # Each worker built its tracer (the Embree BVH) once for this scene, not once per batch.
    built = {a: cluster.client.submit(D._CALL, D._PKG, D._ROOT, "w_cache_info", workers=[a], pure=False).result()
             for a in d["batches_per_worker"]}
    assert all(b.get("tracer", 0) == 1 for b in built.values()), built
    assert d["bytes_sent"] > scene.triangles.nbytes  # the scene, sent once
    assert d["bytes_between_workers"] > 2 * scene.triangles.nbytes  # ... and copied to the 2 other workers


def test_open_ended_bake_on_cluster_stops_where_in_process_does(room, cluster, in_process):
    """A quality target: the stop rule reads the cluster's sum of runs, after each run in order, and stops at
    the same run with the same bits (the runs in flight past it are dropped)."""
    scene, mesh = room
    ref = in_process["quality"]
    assert ref.stop_reason == "quality" and ref.photons > 4 * SETTINGS.batch_size
    got = _on(cluster, scene, mesh, dataclasses.replace(SETTINGS, quality=0.07, max_photons=200_000))
    _same(ref, got)
    assert _left_on(cluster) == []  # the runs in flight past the stop, and every partial sum, are dropped
    tb = _on(cluster, scene, mesh, dataclasses.replace(SETTINGS, time_budget=1.0, max_photons=10_000_000))
    assert tb.stop_reason == "time budget" and tb.photons % SETTINGS.batch_size == 0


def test_worker_killed_mid_bake_loses_nothing(room, cluster, in_process):
    """SIGKILL one worker process after the third batch: its tasks run again elsewhere (the scene has a copy
    on every worker), and the bake is the in-process one, bit for bit."""
    scene, mesh = room
    pids = cluster.client.run(os.getpid)
    victim = pids[sorted(pids)[0]]
    seen = []

    def progress(f, msg):
        seen.append(msg)
        if len(seen) == 3:
            os.kill(victim, signal.SIGKILL)

    got = _on(cluster, scene, mesh, SETTINGS, progress=progress)
    assert len(seen) > 3 and "photons" in seen[2]  # killed mid-bake, not after it
    with pytest.raises(ProcessLookupError):
        os.kill(victim, 0)
    _same(in_process["fixed"], got)
    cluster.client.wait_for_workers(3, timeout=60)  # (the nanny restarts it, for the tests after this one)


def test_cancel_drops_the_futures(room, cluster):
    """Esc (should_cancel) after two batches of the fixed pass are done: Cancelled, and the scheduler
    forgets the bake's tasks though the traceback (held in ``info``) keeps the bake's frames and their
    futures alive: only releasing them drops the tasks."""
    scene, mesh = room
    done = []

    def progress(f, msg):
        if msg.endswith(" photons") and " / " in msg:  # the fixed pass' "done / asked"
            done.append(msg)

    with pytest.raises(Cancelled) as info:
        _on(cluster, scene, mesh, dataclasses.replace(SETTINGS, photons=400_000), progress=progress,
            should_cancel=lambda: len(done) >= 2)
    assert done[:2] and done[-1].endswith(" / 400,000 photons") and len(done) < 98

    assert _left_on(cluster) == []
    del info


def test_bake_worker_process_runs_the_cluster_bake(room, in_process, tmp_path):
    """The UI's path: the worker process (worker_process.worker_command, under the engine's fixed name)
    with 2 cluster workers in the job's settings: the same bits (so in process,
    on 1, 2 and 3 workers), and the distributed entry in the result file (the operator's last_bake_json)."""
    from detp_bake.detp_addon import jobio

    scene, mesh = room
    job, res = tmp_path / "job.npz", tmp_path / "result.npz"
    jobio.save_job(job, scene, [mesh], dataclasses.replace(SETTINGS, cluster_workers=2))
    from detp_bake.operators.worker_process import worker_command, worker_env

    out = subprocess.run(worker_command([str(job), str(res)]), capture_output=True, text=True, timeout=180,
                         env=worker_env())
    assert out.returncode == 0, out.stdout[-2000:] + out.stderr[-2000:]
    assert "LOG local Dask cluster of 2 worker processes" in out.stdout
    got = jobio.load_report(res)
    _same(in_process["fixed"], got)
    assert got.distributed["workers"] == 2 and sum(got.distributed["batches_per_worker"].values()) == 12


def test_ctrl_c_mid_bake_cancels(room, cluster):
    """Ctrl-C (KeyboardInterrupt) while the client waits on the cluster: Cancelled, nothing left there."""
    scene, mesh = room
    done = []

    def interrupt():
        if len(done) >= 2:
            raise KeyboardInterrupt

    with pytest.raises(Cancelled):
        _on(cluster, scene, mesh, dataclasses.replace(SETTINGS, photons=400_000), should_cancel=interrupt,
            progress=lambda f, msg: done.append(msg) if msg.endswith(" / 400,000 photons") else None)
    assert _left_on(cluster) == []


def test_esc_in_blender_leaves_no_cluster_behind(room, tmp_path):
    """Esc on the Bake button kills the bake's worker process (BakeRunner.cancel: proc.kill()); the
    LocalCluster it started goes with it (its processes watch their parent): none is left after 20 s."""
    psutil = pytest.importorskip("psutil")
    from detp_bake.detp_addon import jobio

    scene, mesh = room
    job = tmp_path / "job.npz"
    jobio.save_job(job, scene, [mesh], dataclasses.replace(SETTINGS, photons=2_000_000, cluster_workers=2))
    from detp_bake.operators.worker_process import worker_command, worker_env

    proc = subprocess.Popen(worker_command([str(job), str(tmp_path / "result.npz")]), env=worker_env(), text=True,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
    try:
        for line in proc.stdout:  # wait for the fixed pass to be under way on the cluster
            if line.startswith("PROGRESS") and "/ 2,000,000 photons" in line:
                break
        children = psutil.Process(proc.pid).children(recursive=True)
        assert len(children) >= 2
    finally:
        proc.kill()
        proc.wait(timeout=20)
    end = time.monotonic() + 20
    while any(c.is_running() and c.status() != psutil.STATUS_ZOMBIE for c in children) and time.monotonic() < end:
        time.sleep(0.2)
    assert not [c.pid for c in children if c.is_running() and c.status() != psutil.STATUS_ZOMBIE]
    assert not (tmp_path / "result.npz").exists()


def _free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_unreachable_scheduler_is_a_clear_error_in_time(room):
    """No scheduler at the address: ClusterError naming it, within the connect timeout (bake() raises it
    before anything is traced: nothing to write)."""
    addr = f"tcp://127.0.0.1:{_free_port()}"
    t = time.monotonic()
    with pytest.raises(D.ClusterError, match=f"cannot reach the Dask scheduler at {addr} within 2 s"):
        D.Cluster.open(scheduler=addr, connect_timeout=2)
    assert issubclass(D.ClusterError, DetpError)  # a user error: "Bake failed: <the message>"
    assert time.monotonic() - t < 2 + 10
    with pytest.raises(D.ClusterError, match="not a scheduler address"):
        bake(*room[:1], [room[1]], dataclasses.replace(SETTINGS, scheduler="nowhere"))
    with pytest.raises(SettingsError, match="not both"):
        BakeSettings(cluster_workers=2, scheduler=addr).validate()


def test_worker_missing_a_dependency_is_named(tmp_path, pkg_path):
    """`dask scheduler` and a `dask worker` whose embreex does not import: Cluster.open names the worker and
    the module (before a bake starts), within the probe timeout."""
    fake = tmp_path / "embreex"
    fake.mkdir()
    (fake / "__init__.py").write_text("raise ImportError('no Embree on this machine (test stub)')\n")
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(tmp_path), pkg_path])}
    with dask_farm(os.path.join(os.path.dirname(sys.executable), "dask"), env) as addr:
        with pytest.raises(D.ClusterError, match=r"Dask worker tcp://127\.0\.0\.1:\d+ cannot run the bake: "
                                                 r"embreex is missing .*no Embree on this machine"):
            D.Cluster.open(scheduler=addr, connect_timeout=60, probe_timeout=30)


@contextlib.contextmanager
def dask_farm(worker_dask, env, cwd=None):
    """`dask scheduler` (this venv's) on a free loopback port and one `worker_dask worker` (env, cwd) on it:
    yields the scheduler's address; both are stopped after."""
    port = _free_port()
    addr = f"tcp://127.0.0.1:{port}"
    dask = os.path.join(os.path.dirname(sys.executable), "dask")
    procs = [subprocess.Popen([dask, "scheduler", "--host", "127.0.0.1", "--port", str(port), "--no-dashboard"],
                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)]
    try:
        procs.append(subprocess.Popen([worker_dask, "worker", addr, "--nthreads", "1", "--no-dashboard",
                                       "--host", "127.0.0.1"], env=env, cwd=cwd, stdout=subprocess.DEVNULL,
                                      stderr=subprocess.DEVNULL))
        yield addr
    finally:
        for p in reversed(procs):
            p.terminate()
        for p in reversed(procs):
            try:
                p.wait(timeout=20)
            except subprocess.TimeoutExpired:
                p.kill()


def test_command_line_and_preferences_pick_the_cluster():
    """--workers and --scheduler exclude each other; either wins over the preferences, where a scheduler's
    address wins over local workers."""
    from types import SimpleNamespace

    from detp_bake.operators import bake_job, cli
    from detp_bake.operators.preferences import DEFAULTS

    with pytest.raises(SystemExit):
        cli._parser().parse_args(["demo", "--workers", "2", "--scheduler", "tcp://h:8786"])
    assert DEFAULTS["cluster_workers"] == 0 and DEFAULTS["scheduler"] == ""
    prefs = SimpleNamespace(cluster_workers=4, scheduler=" tcp://farm:8786 ")
    assert bake_job.cluster_from(prefs) == {"cluster_workers": 0, "scheduler": "tcp://farm:8786"}
    assert bake_job.cluster_from(SimpleNamespace(cluster_workers=4, scheduler="")) == \
        {"cluster_workers": 4, "scheduler": ""}
    assert cli.cluster_of(cli._parser().parse_args(["demo"])) is None
    over = cli.cluster_of(cli._parser().parse_args(["demo", "--workers", "2"]))
    assert bake_job.cluster_from(prefs, over) == {"cluster_workers": 2, "scheduler": ""}
    over = cli.cluster_of(cli._parser().parse_args(["demo", "--scheduler", "tcp://h:1"]))
    assert bake_job.cluster_from(prefs, over) == {"cluster_workers": 0, "scheduler": "tcp://h:1"}
    assert bake_job.cluster_from(prefs) == {"cluster_workers": 0, "scheduler": "tcp://farm:8786"}  # no state left


def test_the_command_lines_workers_reach_the_bake_without_a_global(registered, pkg_path, tmp_path):
    """`python -m detp_bake bake --workers 1`: the option travels with the bake (cli.cluster_of ->
    bake_now -> settings_from), not through module state; the JSON says the bake ran on one Dask worker."""
    import json

    import bpy

    import blender_util as U

    U.reset()
    plane = U.grid_plane(size=2.0, cuts=4, color=(0.5, 0.5, 0.5))
    U.add_light("POINT", location=(0, 0, 1.5), energy=100.0, shadow_soft_size=0.0)
    s = bpy.context.scene.detp
    s.photons, s.backend, s.seed = 4_000, "CPU", 0
    U.select_only([plane])
    src = str(tmp_path / "in.blend")
    bpy.ops.wm.save_as_mainfile(filepath=src, compress=False)
    out, js = str(tmp_path / "out.blend"), str(tmp_path / "out.json")
    r = subprocess.run([sys.executable, "-m", "detp_bake", "bake", src, "--out", out, "--json", js, "--workers", "1"],
                       capture_output=True, text=True, env=dict(os.environ, PYTHONPATH=pkg_path), timeout=300)
    assert r.returncode == 0, r.stdout[-1500:] + r.stderr[-1500:]
    dist = json.load(open(js))["distributed"]
    assert dist and sum(dist["batches_per_worker"].values()) >= 1, dist
