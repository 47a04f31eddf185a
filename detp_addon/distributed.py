# SPDX-License-Identifier: GPL-3.0-or-later
"""Photon batches on a Dask cluster: the one module that imports ``dask`` / ``distributed`` (late, no bpy).

A bake's photon batches are independent and their disc fluxes add, so a cluster runs the photon passes
(``batches.batch_flux`` of each batch) and adds them; everything else of the bake (discs, clipping, the
pilot, the shadow-rayed direct light, the quantities) stays on the client, in process. See
docs/distributed.md.

- ``Cluster.open(workers=N)`` starts a ``distributed.LocalCluster`` of N worker processes (one thread
  each) on loopback; ``Cluster.open(scheduler=ADDRESS)`` connects to a running one (``dask scheduler``,
  ``dask worker ADDRESS``). Both check every worker first (``w_probe``: the project, numpy and embreex
  import, and the worker runs the client's code, by a digest of its sources), within the timeouts below,
  and raise ClusterError naming what is wrong.
- ``ClusterBatches`` is bake()'s batch runner on a Cluster (``bake_on_cluster``; bake() takes this path
  when ``settings.cluster_workers`` or ``settings.scheduler`` is set). It scatters the scene's arrays to
  every worker once, and each Targets once (``broadcast``: a worker that dies leaves copies on the
  others). A worker builds the PhotonTracer (its Embree BVH) and the flux backend once per scene, keyed by
  the scattered data's key (``_CACHE``).
- ``sum(targets, plan)`` (LocalBatches' interface) submits one task per batch and adds them ON the
  cluster in ``batches.tree_sum``'s tree (adjacent pairs per level, an odd last one carried up), so only
  the total's (M, 4) accumulator comes back and the bits are those of the in-process bake. Batch tasks are
  pure: a worker that dies mid-bake loses nothing, the scheduler runs its tasks again elsewhere.
- ``runs(...)``: the open-ended bake's runs (one batch each), summed in ``FluxSum``'s order; after each run
  k the client's stop rule reads ``bake.open_numbers`` of the sum of runs 0..k, computed on a worker (one
  float), never the accumulator itself.

Progress is reported per batch done; ``should_cancel`` (Esc) and Ctrl-C cancel the futures and raise
Cancelled. Tasks are sent as ``cluster_entry.call`` pickled by value, with plain data only (see there).
"""
from __future__ import annotations

import dataclasses

import hashlib
import json
import os
import pickle
import threading
import time
import uuid

import numpy as np

from . import cluster_entry
from .batches import add_batch, batch_clock
from .clock import Clock
from .errors import DetpError
from .memo import MEMO

__all__ = ["ClusterError", "Cluster", "ClusterBatches", "bake_on_cluster", "CONNECT_TIMEOUT_S",
           "START_TIMEOUT_S", "PROBE_TIMEOUT_S", "INSTALL_HINT"]

# Reaching a scheduler (and, once reached, waiting for its first worker).
CONNECT_TIMEOUT_S = 10.0
# Starting a LocalCluster: N processes that each import numpy and the engine (slow on a loaded machine).
START_TIMEOUT_S = 60.0
# Every worker's check of its dependencies (w_probe), all at once.
PROBE_TIMEOUT_S = 30.0
# Modules a worker must import (moderngl is not: a worker without a GPU falls back to the CPU backend).
WORKER_DEPS = ("numpy", "embreex")
INSTALL_HINT = ("install them into the Python that runs the bake: python -m pip install "
                "'dask[distributed]==2026.8.0' (into Blender: the command in the README's 'Bakes on a cluster')")
POLL_S = 0.2  # how often a waiting client looks at should_cancel

_ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
_PKG = __package__.rpartition(".")[0]  # the client's name of the package (see cluster_entry)


class ClusterError(DetpError):
    """A distributed bake could not start or go on: no scheduler, a worker without a dependency, ... (a user
    error: its message is the reason)."""


def _distributed():
    try:
        import distributed
    except ImportError as exc:
        raise ClusterError(f"the distributed bake needs dask and distributed ({exc}): {INSTALL_HINT}") from None
    return distributed


class _ByValue:
    """``cluster_entry.call`` pickled by value (cloudpickle), so a worker needs no module of ours by name."""

    _blob = None

    def __call__(self, *args):
        return cluster_entry.call(*args)

    def __reduce__(self):
        if _ByValue._blob is None:
            import cloudpickle

            cloudpickle.register_pickle_by_value(cluster_entry)
            _ByValue._blob = cloudpickle.dumps(cluster_entry.call)
        return pickle.loads, (_ByValue._blob,)


_CALL = _ByValue()


def code_digest(root: str = _ROOT) -> str:
    """sha256 of the engine's sources (detp_addon/, gpu/: .py and .glsl), so a worker can be checked to run
    the client's code (the same code is what makes a cluster's bake the in-process one, bit for bit)."""
    h = hashlib.sha256()
    for sub in ("detp_addon", "gpu"):
        for d, _, files in sorted(os.walk(os.path.join(root, sub))):  # (gpu/shaders/ too)
            for name in sorted(files):
                if name.endswith((".py", ".glsl")):
                    with open(os.path.join(d, name), "rb") as f:
                        h.update(f"{os.path.relpath(os.path.join(d, name), root)}\0".encode())
                        h.update(f.read())
    return h.hexdigest()[:16]


# -- the client side -----------------------------------------------------------
class Cluster:
    """A Dask client, on a LocalCluster it started (``workers``) or on a running scheduler (``scheduler``).

    ``close()`` (or leaving a ``with`` block) closes the client and the LocalCluster it started; a running
    cluster is left running.
    """

    def __init__(self, client, local, address, log=None):
        self.client, self.local, self.address = client, local, address
        self.log = log or (lambda s: None)
        self.warnings: list[str] = []
        self.probes: dict = {}

    @classmethod
    def open(cls, workers: int = 0, scheduler: str = "", *, log=None, connect_timeout=None, start_timeout=None,
             probe_timeout=None) -> "Cluster":
        """Start (``workers``) or reach (``scheduler``) the cluster and check its workers; ClusterError
        saying what is wrong otherwise. Timeouts (seconds): the module's CONNECT_TIMEOUT_S, START_TIMEOUT_S
        and PROBE_TIMEOUT_S unless given."""
        log = log or (lambda s: None)
        connect_timeout = CONNECT_TIMEOUT_S if connect_timeout is None else float(connect_timeout)
        start_timeout = START_TIMEOUT_S if start_timeout is None else float(start_timeout)
        probe_timeout = PROBE_TIMEOUT_S if probe_timeout is None else float(probe_timeout)
        workers, scheduler = int(workers or 0), (scheduler or "").strip()
        if workers and scheduler:
            raise ClusterError("a distributed bake takes either a number of local workers or a scheduler's "
                               f"address, not both (workers {workers}, scheduler {scheduler!r})")
        if workers < 0:
            raise ClusterError(f"the number of local workers must be >= 0, not {workers}")
        if not workers and not scheduler:
            raise ClusterError("no cluster asked for: give a number of local workers or a scheduler's address")
        dd = _distributed()
        import logging

        t0 = time.perf_counter()
        if workers:
            try:
                local = _start_local(dd, workers, start_timeout)
            except ClusterError:
                raise
            except Exception as exc:  # noqa: BLE001  (start failures come as many types)
                raise ClusterError(f"cannot start a local Dask cluster of {workers} worker processes "
                                   f"within {start_timeout:g} s: {type(exc).__name__}: {exc}") from None
            try:
                client = dd.Client(local, timeout=connect_timeout)
            except BaseException:
                local.close()
                raise
            address = local.scheduler_address
            log(f"local Dask cluster of {workers} worker processes at {address} "
                f"({time.perf_counter() - t0:.1f} s)")
        else:
            if "://" not in scheduler and ":" not in scheduler:
                raise ClusterError(f"{scheduler!r} is not a scheduler address (tcp://HOST:PORT, e.g. "
                                   "tcp://192.168.1.10:8786, what `dask scheduler` prints)")
            local, address = None, scheduler
            silence = logging.getLogger("distributed")
            level = silence.level
            silence.setLevel(logging.CRITICAL)  # the failed connection's own log lines: our error says it
            try:
                client = dd.Client(scheduler, timeout=connect_timeout)
            except Exception as exc:  # noqa: BLE001  (OSError, TimeoutError, CommClosedError, ValueError)
                raise ClusterError(f"cannot reach the Dask scheduler at {scheduler} within {connect_timeout:g} s "
                                   f"({type(exc).__name__}: {exc}); start one with `dask scheduler` and "
                                   f"`dask worker {scheduler}` on each machine, or check the address") from None
            finally:
                silence.setLevel(level)
            try:
                client.wait_for_workers(1, timeout=connect_timeout)
            except Exception:  # noqa: BLE001
                client.close()
                raise ClusterError(f"the Dask scheduler at {scheduler} has no workers (waited {connect_timeout:g} "
                                   f"s): start them with `dask worker {scheduler}`") from None
            log(f"connected to the Dask scheduler at {scheduler}")
        self = cls(client, local, address, log)
        try:
            self.check_workers(probe_timeout)
        except BaseException:
            self.close()
            raise
        return self

    @property
    def workers(self) -> list[str]:
        return sorted(self.client.scheduler_info(n_workers=-1)["workers"])

    def check_workers(self, timeout=None):
        """Run w_probe on every worker; ClusterError naming the first one that lacks a dependency or runs
        other code. Differences that may only change the last bits (numpy versions) are warnings."""
        dd = _distributed()
        timeout = PROBE_TIMEOUT_S if timeout is None else float(timeout)
        addrs = self.workers
        futs = {a: self.client.submit(_CALL, _PKG, _ROOT, "w_probe", key=f"detp-probe-{uuid.uuid4().hex}",
                                      workers=[a], allow_other_workers=False, pure=False) for a in addrs}
        try:
            dd.wait(list(futs.values()), timeout=timeout)
        except Exception:  # noqa: BLE001  (TimeoutError)
            slow = [a for a, f in futs.items() if not f.done()]
            self.client.cancel(list(futs.values()))
            raise ClusterError(f"worker(s) {', '.join(slow)} did not answer the dependency check within "
                               f"{timeout:g} s") from None
        here = w_probe()
        for a, f in futs.items():
            if f.status == "error":
                msg = str(f.exception()).split("\n")[0]
                raise ClusterError(f"Dask worker {a} cannot run the bake: {msg.partition(': ')[2] or msg}")
            p = f.result()
            self.probes[a] = p
            if "missing" in p:
                raise ClusterError(f"Dask worker {a} cannot run the bake: {p['missing']}")
            if p["digest"] != here["digest"]:
                raise ClusterError(f"Dask worker {a} runs other detp_bake code than this machine (source digest "
                                   f"{p['digest']} against {here['digest']}, at {p['root']}): install the same "
                                   "version on every worker")
            if p["numpy"] != here["numpy"] or p["embreex"] != here["embreex"]:
                self.warnings.append(f"worker {a} has numpy {p['numpy']} and embreex {p['embreex']}, this machine "
                                     f"{here['numpy']} and {here['embreex']}: the bake may differ in the last bits")
        self.log(f"{len(addrs)} Dask worker(s) checked: detp_bake {here['digest']}, numpy {here['numpy']}, "
                 f"embreex {here['embreex']}")

    def close(self):
        try:
            self.client.close()
        finally:
            if self.local is not None:
                self.local.close()
                self.local = None

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def _start_local(dd, workers, timeout):
    import logging

    return dd.LocalCluster(n_workers=workers, threads_per_worker=1, processes=True, host="127.0.0.1",
                           dashboard_address=":0", silence_logs=logging.ERROR, timeout=timeout)


def _nbytes(obj) -> int:
    """Bytes of the arrays (and strings) in a payload: what its transfer costs, near enough."""
    if isinstance(obj, np.ndarray):
        return int(obj.nbytes)
    if isinstance(obj, dict):
        return sum(_nbytes(v) for v in obj.values())
    if isinstance(obj, (list, tuple)):
        return sum(_nbytes(v) for v in obj)
    if isinstance(obj, (str, bytes)):
        return len(obj)
    return 8


def scene_payload(scene) -> dict:
    """The scene as plain data for the workers: its arrays and one JSON string (jobio.scene_to_arrays)."""
    from . import jobio

    meta, arrays = jobio.scene_to_arrays(scene)
    return {"meta": json.dumps(meta), **{k: np.asarray(v) for k, v in arrays.items() if v is not None}}


def targets_payload(targets) -> dict:
    """A Targets as plain arrays (the ones it has)."""
    return {f.name: getattr(targets, f.name) for f in dataclasses.fields(targets)  # every per-disc array
            if getattr(targets, f.name) is not None}


def _plan_dict(plan) -> dict:
    return {"n_photons": int(plan.n_photons), "batch_size": int(plan.batch_size), "stream": int(plan.stream),
            "weights": tuple(float(w) for w in plan.weights)}


def _settings_dict(settings, direct_lights) -> dict:
    """What a worker needs of the settings to build its tracer and backend."""
    return {"max_bounces": int(settings.max_bounces), "seed": int(settings.seed), "sampler": settings.sampler,
            "backend": settings.backend, "end_tolerance": float(settings.end_tolerance),
            "gpu_options": dict(settings.gpu_options), "direct_lights": tuple(sorted(int(e) for e in direct_lights)),
            "cache_mb": int(settings.cache_mb)}


class BatchDone:
    """What ``on_batch`` gets for a batch done on the cluster (its result stays there): its photons."""

    __slots__ = ("index", "photons")

    def __init__(self, index, photons):
        self.index, self.photons = int(index), int(photons)


class _Held:
    """The futures a sum holds, counted per place that holds them; one is released (``Future.release``)
    when the last lets go, and ``release_all`` cancels what is left (the scheduler forgets a task no client
    wants, and its workers drop it). Explicit, not left to garbage collection: a future caught in a
    reference cycle (an exception's traceback) would keep its task, and its (M, 4) result, on the cluster.
    (Client.cancel is not used: it cancels the dependents too, and trips an assertion in the scheduler on
    the partial sums released already.)"""

    def __init__(self):
        self._n, self._f = {}, {}

    def hold(self, f):
        self._n[id(f)] = self._n.get(id(f), 0) + 1
        self._f[id(f)] = f
        return f

    def drop(self, f):
        k = id(f)
        self._n[k] -= 1
        if not self._n[k]:
            del self._n[k]
            _release(self._f.pop(k))

    def release_all(self):
        for f in self._f.values():
            _release(f)
        self._n.clear()
        self._f.clear()


def _release(f):
    try:
        f.release()
    except Exception:  # noqa: BLE001  (the scheduler may be gone already)
        pass


class ClusterBatches:
    """The bake's batch runner on a Cluster (``bake(..., runner=ClusterBatches.factory(cluster, settings))``):
    ``sum(targets, plan, ...)`` as bake.LocalBatches', the batches traced and estimated on the workers and
    added there in ``batches.tree_sum``'s tree, so the total has the in-process bits and only it comes back.

    The scene is scattered to every worker once, each Targets once (the latest kept). ``runs(...)`` is
    the open-ended bake's loop, its stop rule fed from the cluster (see there).
    """

    def __init__(self, cluster: Cluster, settings, tracer, backend, should_cancel=None, *, log=None):
        self.cluster, self.client = cluster, cluster.client
        self.tracer, self.backend, self.should_cancel = tracer, backend, should_cancel
        self.log = log or cluster.log
        self.stats = batch_clock()
        self.settings = _settings_dict(settings, sorted(tracer.direct_lights))
        self.bake_id = uuid.uuid4().hex[:12]
        self.n_sums = 0
        self.batches_per_worker: dict[str, int] = {}
        self.backends: dict[str, int] = {}
        self.warnings: list[str] = list(cluster.warnings)
        self.bytes_sent = self.bytes_received = self.n_tasks = 0
        self.timings = Clock(scatter_s=0.0, wait_s=0.0)
        self.n_workers = len(cluster.workers)
        self._moved0 = self._worker_bytes()
        self._seen_at = self._alone_since = time.monotonic()  # (when workers were last seen: _check)
        self.scene_f = self._scatter(scene_payload(tracer.scene))
        self._targets = None  # (Targets, its future)
        self.log(f"scene sent to {self.n_workers} Dask worker(s)")

    @classmethod
    def factory(cls, cluster, settings, log=None):
        """What bake()'s ``runner`` takes: (tracer, backend, should_cancel) -> a ClusterBatches."""
        return lambda tracer, backend, should_cancel=None: cls(cluster, settings, tracer, backend, should_cancel,
                                                               log=log)

    # -- sending ---------------------------------------------------------------
    def _scatter(self, payload):
        with self.timings.section("scatter_s"):
            f = self.client.scatter([payload], broadcast=True)[0]
            # Sent once, to the scheduler and on to one worker, which the others copy from (their transfers
            # are in bytes_between_workers).
            self.bytes_sent += _nbytes(payload)
        return f

    def _targets_future(self, targets):
        if self._targets is None or self._targets[0] is not targets:
            old = self._targets
            self._targets = (targets, self._scatter(targets_payload(targets)))
            if old is not None:
                old[1].release()
        return self._targets[1]

    def _submit(self, name, *args, key):
        self.n_tasks += 1
        self.bytes_sent += 200 + _nbytes([a for a in args if not hasattr(a, "key")])
        return self.client.submit(_CALL, _PKG, _ROOT, name, *args, key=key, pure=False)

    def _batch(self, tf, plan_d, i, squares, tag):
        return self._submit("w_batch", self.scene_f.key, self.scene_f, tf.key, tf, self.settings, plan_d, int(i),
                            bool(squares), key=f"detp-{self.bake_id}-{tag}-b{i}")

    def _combine(self, a, b, key):
        return self._submit("w_combine", a, b, key=key)

    def _collect(self, packed):
        self.bytes_received += _nbytes(packed["flux"])
        bf, per_worker, backends, warnings = _unpack(packed)
        for w, n in per_worker.items():
            self.batches_per_worker[w] = self.batches_per_worker.get(w, 0) + n
        for b, n in backends.items():
            self.backends[b] = self.backends.get(b, 0) + n
        for w in warnings:
            if w not in self.warnings:
                self.warnings.append(w)
        add_batch(self.stats, bf)
        return bf

    # -- a sum of batches --------------------------------------------------------
    def sum(self, targets, plan, indices=None, *, squares=False, on_batch=None):
        """``tree_sum`` of the batches ``indices`` (default: all) of ``plan``, added on the cluster."""
        tf = self._targets_future(targets)
        plan_d = _plan_dict(plan)
        idx = list(range(plan.n_batches) if indices is None else indices)
        if not idx:
            raise ValueError("nothing to add")
        self.n_sums += 1
        tag = f"{self.n_sums}"
        held = _Held()
        t = time.perf_counter()
        try:
            batch = {held.hold(self._batch(tf, plan_d, i, squares, tag)): i for i in idx}
            level, depth, inner, nxt = list(batch), 0, [], []
            while len(level) > 1:  # batches.tree_sum's shape, on futures
                depth += 1
                nxt = [held.hold(self._combine(level[k], level[k + 1],
                                               key=f"detp-{self.bake_id}-{tag}-c{depth}.{k // 2}"))
                       for k in range(0, len(level) - 1, 2)]
                inner += nxt
                if len(level) % 2:
                    nxt.append(level[-1])
                level = nxt
            top = held.hold(level[0])  # (held again: a sum of one batch has the batch as its top)
            # The client lets go of the partial sums at once (the scheduler keeps each until its sum has it),
            # of a batch when it is done, of the total when it is here: no result waits on the cluster.
            for f in inner:
                if f is not top:
                    held.drop(f)
            del level, nxt, inner
            self._wait_batches(batch, held, plan, on_batch)
            return self._collect(self._result(top, held))
        finally:
            held.release_all()
            self.timings.add("wait_s", time.perf_counter() - t)

    # -- the open-ended budget ---------------------------------------------------
    def runs(self, targets, plan_of, stop, ctx, *, k_max, window=None):
        """Runs k = 0, 1, ... (``plan_of(k)``, one batch each) summed in ``FluxSum``'s order on the cluster.

        After each run k, in order, ``stop(k, numbers)`` reads ``w_stop(sum of runs 0..k, k + 1, ctx)``'s
        small result (computed on a worker: ``ctx`` is scattered once) and returns True to stop there. At
        most ``k_max`` runs; ``window`` runs (default 2 per worker) are kept in flight ahead of the rule,
        and those past the stop are cancelled. Returns (the sum of runs 0..k, k + 1).
        """
        tf = self._targets_future(targets)
        ctx_f = self._scatter(ctx)
        window = int(window or 2 * max(1, self.n_workers))
        self.n_sums += 1
        tag = f"{self.n_sums}"
        held = _Held()  # every future below is held once per list or dict it is in, and released when in none
        stack = []  # FluxSum's binary counter on futures: [(block size, future)]
        partial, numbers, pending = {}, {}, {}
        k_next = k = 0
        t = time.perf_counter()
        try:
            while True:
                while k_next < min(k + window, k_max):
                    key = f"detp-{self.bake_id}-{tag}r{k_next}"
                    f = self._batch(tf, _plan_dict(plan_of(k_next)), 0, True, f"{tag}r{k_next}")
                    pending[held.hold(f)] = k_next
                    size, part = 1, held.hold(f)
                    while stack and stack[-1][0] == size:
                        _, left = stack.pop()
                        new = held.hold(self._combine(left, part, key=f"{key}-p{size}"))
                        held.drop(left)
                        held.drop(part)
                        size, part = 2 * size, new
                    stack.append((size, part))
                    tot = held.hold(part)
                    for j, (_, left) in enumerate(reversed(stack[:-1])):
                        new = held.hold(self._combine(left, tot, key=f"{key}-t{j}"))
                        held.drop(tot)
                        tot = new
                    partial[k_next] = tot
                    numbers[k_next] = held.hold(self._submit("w_stop", tot, k_next + 1, ctx_f, key=f"{key}-n"))
                    k_next += 1
                nf = numbers.pop(k)
                nums = self._result(nf, held)
                held.drop(nf)
                for f in [f for f in pending if f.done()]:
                    pending.pop(f)
                    held.drop(f)
                if stop(k, nums) or k + 1 >= k_max:
                    return self._collect(self._result(partial[k], held)), k + 1
                held.drop(partial.pop(k))
                k += 1
        finally:  # the runs past the stop, and everything else: released (cancelled where not done)
            held.release_all()
            stack.clear()
            partial.clear()
            numbers.clear()
            pending.clear()
            ctx_f.release()
            self.timings.add("wait_s", time.perf_counter() - t)

    # -- waiting -----------------------------------------------------------------
    def _wait_batches(self, batch, held, plan, on_batch):
        dd = _distributed()
        pending = dict(batch)
        batch.clear()
        try:
            while pending:
                self._check(held)
                try:
                    finished, _ = dd.wait(list(pending), timeout=POLL_S, return_when="FIRST_COMPLETED")
                except TimeoutError:
                    continue
                for f in finished:
                    if f.status == "error":
                        self._raise(f, held)
                    i = pending.pop(f)
                    held.drop(f)
                    if on_batch is not None:
                        on_batch(BatchDone(i, plan.sizes[i]))
                del finished, f
        except KeyboardInterrupt:
            held.release_all()
            raise self._cancelled() from None

    def _result(self, fut, held):
        dd = _distributed()
        try:
            while True:
                self._check(held)
                try:
                    dd.wait([fut], timeout=POLL_S)
                except TimeoutError:
                    continue
                if fut.status == "error":
                    self._raise(fut, held)
                if fut.status == "cancelled":
                    raise ClusterError(f"the Dask scheduler at {self.cluster.address} dropped task {fut.key} "
                                       "(was it restarted?)")
                return fut.result()
        except KeyboardInterrupt:
            held.release_all()
            raise self._cancelled() from None

    @staticmethod
    def _cancelled():
        from .photons import Cancelled

        return Cancelled()

    def _check(self, held):
        if self.should_cancel is not None and self.should_cancel():
            held.release_all()
            raise self._cancelled()
        now = time.monotonic()
        if now - self._seen_at < 2.0:
            return
        if self.client.scheduler_info(n_workers=-1)["workers"]:
            self._seen_at = self._alone_since = now
        elif now - self._alone_since > CONNECT_TIMEOUT_S:
            held.release_all()
            raise ClusterError(f"the Dask cluster at {self.cluster.address} has had no workers for "
                               f"{CONNECT_TIMEOUT_S:g} s: the bake cannot go on (start some with "
                               f"`dask worker {self.cluster.address}`); nothing was written")
        else:
            self._seen_at = now

    def _raise(self, f, held):
        exc = f.exception()
        held.release_all()
        if type(exc).__name__ == "KilledWorker":
            raise ClusterError(f"a batch of the bake killed every Dask worker that ran it ({exc}): out of memory? "
                               "A smaller Ray Memory preference makes smaller batches") from None
        text = str(exc)
        if "ImportError" in text or "ModuleNotFoundError" in text or "not installed" in text:
            raise ClusterError(f"a Dask worker cannot run the bake: {text.splitlines()[0]}") from None
        raise exc

    # -- the report ----------------------------------------------------------------
    def _worker_bytes(self) -> int:
        try:
            out = self.client.run(lambda dask_worker: int(dask_worker.transfer_outgoing_bytes_total))
            return int(sum(out.values()))
        except Exception:  # noqa: BLE001  (a worker going away, an older distributed)
            return 0

    def info(self) -> dict:
        """The JSON report's ``distributed`` entry."""
        return {"scheduler": self.cluster.address, "workers": self.n_workers,
                "local": self.cluster.local is not None,
                "batches_per_worker": dict(sorted(self.batches_per_worker.items())),
                "backends": dict(sorted(self.backends.items())),
                "bytes_sent": int(self.bytes_sent), "bytes_received": int(self.bytes_received),
                "bytes_between_workers": max(0, self._worker_bytes() - self._moved0),
                "tasks": int(self.n_tasks), "sums": int(self.n_sums),
                **{k: round(v, 4) for k, v in self.timings.items()}}

    def close(self):
        for f in (self.scene_f, None if self._targets is None else self._targets[1]):
            if f is not None:
                try:
                    f.release()
                except Exception:  # noqa: BLE001
                    pass


def bake_on_cluster(scene, meshes, settings, *, progress=None, should_cancel=None, log=None):
    """bake() with its photon batches on the cluster ``settings`` ask for (``cluster_workers`` local worker
    processes, or the running ``scheduler``); the report's ``distributed`` entry says how it went."""
    from .bake import bake

    log = log or (lambda s: None)
    runners = []
    with Cluster.open(int(getattr(settings, "cluster_workers", 0) or 0), getattr(settings, "scheduler", ""),
                      log=log) as cluster:
        make = ClusterBatches.factory(cluster, settings, log)

        def runner(tracer, backend, should_cancel=None):
            runners.append(make(tracer, backend, should_cancel))
            return runners[-1]

        try:
            report = bake(scene, meshes, settings, progress=progress, should_cancel=should_cancel, log=log,
                          runner=runner)
        finally:
            for r in runners:
                r.close()
        r = runners[0]
        report.distributed = r.info()
        ran = sorted(r.backends)
        if ran and ran != [report.backend]:  # the client made a backend too, but the workers' estimated
            report.backend, report.renderer = "/".join(ran), f"on the Dask workers ({report.renderer} here)"
        for w in r.warnings:
            if w not in report.warnings:
                report.warnings.append(w)
    return report


# -- the worker side (run through cluster_entry.call) ---------------------------
_CACHE = MEMO.space("distributed.worker")  # a worker's tracers, backends and targets, under the one budget
_BUILT_LOCK = threading.Lock()
_BUILT: dict = {}  # what this worker built, by kind (tracer, backend, targets): w_cache_info
BVH_FACTOR = 3  # an Embree BVH's memory over its scene arrays' (near enough, for the budget)


def _cached(key, make, nbytes):
    hit = _CACHE.get(key)
    if hit is not None:
        return hit
    value = make()
    with _BUILT_LOCK:
        _BUILT[key[0]] = _BUILT.get(key[0], 0) + 1
    return _CACHE.put(key, value, nbytes)


def _address():
    try:
        from distributed import get_worker

        return get_worker().address
    except Exception:  # noqa: BLE001
        return f"pid {os.getpid()}"


def _worker_tracer(scene_key, payload, s):
    def make():
        from . import jobio
        from .photons import PhotonTracer

        arrays = {k: v for k, v in payload.items() if k != "meta"}
        arrays.setdefault("transparency", None)
        scene = jobio.scene_from_arrays(json.loads(payload["meta"]), arrays)
        return PhotonTracer(scene, max_bounces=s["max_bounces"], seed=s["seed"], sampler=s["sampler"],
                            direct_lights=s["direct_lights"])

    return _cached(("tracer", scene_key, s["max_bounces"], s["seed"], s["sampler"], s["direct_lights"]), make,
                   BVH_FACTOR * _nbytes(payload))


def _worker_backend(s):
    def make():
        from types import SimpleNamespace

        from .backends import make_backend

        warnings = []
        b = make_backend(SimpleNamespace(backend=s["backend"], end_tolerance=s["end_tolerance"],
                                         gpu_options=dict(s["gpu_options"])), warnings=warnings)
        return b, warnings

    return _cached(("backend", s["backend"], s["end_tolerance"], repr(sorted(s["gpu_options"].items()))), make,
                   1 << 20)


def _worker_targets(key, payload):
    def make():
        from .batches import Targets

        return Targets(**{f.name: payload.get(f.name) for f in dataclasses.fields(Targets)})

    return _cached(("targets", key), make, _nbytes(payload))


def _pack(bf, per_worker, backends, warnings) -> dict:
    """A BatchFlux and its bookkeeping as plain data, by name: {"flux": its fields, "workers": {worker:
    batches}, "backends": {backend: batches}, "warnings": [...]}."""
    from .records import fields_of

    return {"flux": fields_of(bf), "workers": dict(per_worker), "backends": dict(backends),
            "warnings": tuple(warnings)}


def _unpack(t):
    from .batches import BatchFlux
    from .records import build

    return build(BatchFlux, t["flux"], where="a Dask task's result"), t["workers"], t["backends"], t["warnings"]


def _merge(a, b):
    out = dict(a)
    for k, n in b.items():
        out[k] = out.get(k, 0) + n
    return out


def w_batch(scene_key, scene, targets_key, targets, s, plan_d, i, squares):
    """Batch i of the plan, traced and estimated on this worker: a packed BatchFlux."""
    from .batches import PhotonPlan, batch_flux

    MEMO.resize(int(s["cache_mb"]) << 20)  # the client's budget on this worker too
    tracer = _worker_tracer(scene_key, scene, s)
    backend, warnings = _worker_backend(s)
    bf = batch_flux(tracer, _worker_targets(targets_key, targets), backend, PhotonPlan(**plan_d), i,
                    squares=squares)
    warnings = [*warnings, *getattr(backend, "warnings", [])]
    return _pack(bf, {_address(): 1}, {backend.name: 1}, warnings)


def w_combine(a, b):
    """batches.combine of two packed sums."""
    from .batches import combine

    fa, wa, ba, va = _unpack(a)
    fb, wb, bb, vb = _unpack(b)
    return _pack(combine(fa, fb), _merge(wa, wb), _merge(ba, bb), list(dict.fromkeys([*va, *vb])))


def w_stop(packed, k, ctx):
    """The numbers the open-ended bake's stop rule reads of the sum of its first k runs (bake.open_numbers,
    with ``ctx`` its per-disc inputs): a few floats, not the (M, 4) sum."""
    from . import bake

    bf = _unpack(packed)[0]
    return bake.open_numbers(bf, k, ctx)


def w_probe() -> dict:
    """This process's versions of what a bake needs, or under "missing" the first that does not import."""
    import sys

    out = {"python": sys.version.split()[0], "root": _ROOT, "digest": code_digest(), "address": _address()}
    for name in WORKER_DEPS:
        try:
            mod = __import__(name)
        except Exception as exc:  # noqa: BLE001
            out["missing"] = (f"{name} is missing ({type(exc).__name__}: {exc}); install the project's "
                              "requirements on this worker")
            break
        out[name] = getattr(mod, "__version__", "?")
    return out


def w_cache_info() -> dict:
    """How many tracers, backends and Targets this worker has built (the cache's misses)."""
    return dict(_BUILT)


def w_echo(x):
    """``x`` back: what a task costs beyond its work (bench/dask_bake.py's scheduler overhead)."""
    return x
