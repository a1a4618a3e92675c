"""vo-batch's jobs on Dask ``distributed``: a local cluster of worker processes, or a running scheduler.

One video is one task. Each worker loads the model once, when it joins (:class:`OdometerPlugin`,
a worker plugin, so a worker that replaces a dead one loads it too), and runs every video it is
given with those sessions. A worker that dies takes only its current video with it: the
scheduler hands that task to another worker once (``allowed-failures`` 1) and, if that one dies
too, the video is a failed row; the other videos carry on.

A local cluster's workers are forked from vo-batch's own process, which has already imported the
runtime. Dask's default start, a fresh interpreter per worker, imports NumPy, SciPy, OpenCV,
onnxruntime and Dask again in each worker (and in each replacement of a dead one): the 2-core
machine of ``bench/batch.py`` took 5-8 s to bring up two such workers against 0.4-0.5 s forked,
under the same load. The fork is safe because this process has started no OpenCV or onnxruntime
thread pool by then (it reads no frame and loads no model); each worker loads the model itself.
Dask's nanny also gives its workers an environment of its own (``MALLOC_TRIM_THRESHOLD_`` among
it, which makes glibc return freed memory at once): vo-run's work cost 22 % more CPU under it
(2.87 against 2.36 s on a 60-frame video), so a local worker keeps vo-batch's environment.

Imported only when a batch runs (the ``batch`` extra), never by the base install.
"""

from __future__ import annotations

import logging
import os
import threading
import uuid
from collections.abc import Iterator, Sequence
from contextlib import ExitStack, contextmanager
from pathlib import Path
from typing import Any

import dask
from distributed import Client, LocalCluster, WorkerPlugin, as_completed, get_worker
from distributed.scheduler import KilledWorker

from ..errors import InputError
from ..model.session import VisualOdometer
from .jobs import Job, RunOptions, VideoResult, run_video

PLUGIN_NAME = "deepvo-odometer"
# Times the scheduler gives a task whose worker died to another one (Dask's default is 3).
ALLOWED_FAILURES = 1
# A local cluster's settings: forked workers in vo-batch's environment (module docstring); a worker
# gets its next video only when it finishes one (Dask sends a second ahead by default, which can sit
# behind a long video while another worker idles: 0.6-1.4 s idle at the end of bench/batch.py's
# batch); no work stealing, with nothing waiting on a worker to steal; Dask's sampling profiler (a
# stack sample every 10 ms, for the dashboard, which vo-batch does not open) off.
LOCAL_CONFIG = {
    "distributed.worker.multiprocessing-method": "fork",
    "distributed.nanny.pre-spawn-environ": {},
    "distributed.scheduler.worker-saturation": 1.0,
    "distributed.scheduler.work-stealing": False,
    "distributed.worker.profile.enabled": False,
}
# Seconds to reach a scheduler at --address before giving up.
CONNECT_TIMEOUT_S = 30


class OdometerPlugin(WorkerPlugin):
    """Loads the model's sessions once per worker process and keeps them for all its videos.

    A video runs on sessions no other video uses at the same time (OpenCV's DIS flow keeps buffers of
    its own): a worker with more than one thread (``dask worker --nthreads N``) that runs several
    videos at once loads another copy for each one beyond the first, and keeps it too.
    """

    name = PLUGIN_NAME

    def __init__(self, *, model_dir: Path, provider: str, threads: int) -> None:
        self.model_dir, self.provider, self.threads = model_dir, provider, threads
        self.idle: list[VisualOdometer] = []  # the sessions no video is running on

    def setup(self, worker) -> None:
        import cv2

        # As in vo-run: FFmpeg's and OpenCV's own multi-line noise stays out of the batch's output, and
        # OpenCV keeps to this worker's share of the cores.
        os.environ.setdefault("OPENCV_FFMPEG_LOGLEVEL", "-8")
        cv2.utils.logging.setLogLevel(cv2.utils.logging.LOG_LEVEL_SILENT)
        cv2.setNumThreads(self.threads)
        self._lock = threading.Lock()
        self.idle = [self._load()]

    def _load(self) -> VisualOdometer:
        return VisualOdometer(model_dir=self.model_dir, provider=self.provider, threads=self.threads)

    @contextmanager
    def odometer(self) -> Iterator[VisualOdometer]:
        """Sessions for one video, this worker's own, given back when it ends."""
        with self._lock:
            odometer = self.idle.pop() if self.idle else None
        odometer = odometer or self._load()
        try:
            yield odometer
        finally:
            with self._lock:
                self.idle.append(odometer)


def _run_on_worker(job: Job, options: RunOptions, fingerprint: dict[str, Any]) -> VideoResult:
    with get_worker().plugins[PLUGIN_NAME].odometer() as odometer:
        return run_video(job, options, odometer, fingerprint=fingerprint)


def run_batch(
    jobs: Sequence[Job],
    options: RunOptions,
    *,
    fingerprint: dict[str, Any],
    workers: int,
    threads: int,
    address: str | None = None,
) -> Iterator[VideoResult]:
    """Yield each job's result as it finishes, on a local cluster of ``workers`` processes or at ``address``.

    ``threads`` is each worker's onnxruntime and OpenCV threads. The cluster is shut down when the
    generator is closed, also part way (Ctrl-C).
    """
    plugin = OdometerPlugin(model_dir=options.model_dir, provider=options.track.provider, threads=threads)
    with ExitStack() as stack:
        # For the whole batch: the nanny of a worker that died starts its replacement with them.
        local = LOCAL_CONFIG if address is None else {}
        stack.enter_context(
            dask.config.set({"distributed.scheduler.allowed-failures": ALLOWED_FAILURES} | local)
        )
        if address is None:
            # Each worker loads the model as it starts, before it joins: the cluster is up once all are ready.
            cluster = LocalCluster(
                n_workers=workers,
                threads_per_worker=1,
                processes=True,
                dashboard_address=None,
                silence_logs=logging.CRITICAL,  # a dead worker is its video's row, not Dask's log lines
                plugins={plugin},
            )
            stack.enter_context(cluster)
            client = stack.enter_context(Client(cluster))
        else:
            try:
                client = stack.enter_context(Client(address, timeout=CONNECT_TIMEOUT_S))
            except OSError as exc:
                raise InputError(f"--address {address}: no Dask scheduler answered ({exc})") from None
            client.register_plugin(plugin)
        yield from _results(client, jobs, options, fingerprint)


def _results(
    client: Client, jobs: Sequence[Job], options: RunOptions, fingerprint: dict[str, Any]
) -> Iterator[VideoResult]:
    token = uuid.uuid4().hex[:8]
    futures = {
        client.submit(
            _run_on_worker, job, options, fingerprint, key=f"{job.source.name}-{index}-{token}", pure=False
        ): job
        for index, job in enumerate(jobs)
    }
    for future in as_completed(futures):
        job = futures.pop(future)
        try:
            yield future.result()
        except KilledWorker:
            yield VideoResult.failed(
                job, f"the worker running it died {ALLOWED_FAILURES + 1} times (killed, or out of memory)"
            )
        except Exception as exc:  # a bug on one video: its row says so, and the batch goes on
            yield VideoResult.failed(job, f"{type(exc).__name__}: {exc}")
        future.release()
