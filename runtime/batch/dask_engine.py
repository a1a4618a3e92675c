"""vo-batch's jobs on Dask ``distributed``: a local cluster of worker processes, or a running scheduler.

One video is one task. Each worker loads the model once, when it joins (:class:`OdometerPlugin`,
a worker plugin, so a worker that replaces a dead one loads it too), and runs every video it is
given with those sessions. A worker that dies takes only its current video with it: the
scheduler hands that task to another worker once (``allowed-failures`` 1) and, if that one dies
too, the video is a failed row; the other videos carry on.

Imported only when a batch runs (the ``batch`` extra), never by the base install.
"""

from __future__ import annotations

import logging
import os
import uuid
from collections.abc import Iterator, Sequence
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
# Seconds to reach a scheduler at --address before giving up.
CONNECT_TIMEOUT_S = 30


class OdometerPlugin(WorkerPlugin):
    """Loads the model's sessions once per worker process and keeps them for all its videos."""

    name = PLUGIN_NAME

    def __init__(self, *, model_dir: Path, provider: str, threads: int) -> None:
        self.model_dir, self.provider, self.threads = model_dir, provider, threads
        self.odometer: VisualOdometer | None = None

    def setup(self, worker) -> None:
        import cv2

        # As in vo-run: FFmpeg's and OpenCV's own multi-line noise stays out of the batch's output, and
        # OpenCV keeps to this worker's share of the cores.
        os.environ.setdefault("OPENCV_FFMPEG_LOGLEVEL", "-8")
        cv2.utils.logging.setLogLevel(cv2.utils.logging.LOG_LEVEL_SILENT)
        cv2.setNumThreads(self.threads)
        self.odometer = VisualOdometer(model_dir=self.model_dir, provider=self.provider, threads=self.threads)


def _run_on_worker(job: Job, options: RunOptions, fingerprint: dict[str, Any]) -> VideoResult:
    plugin = get_worker().plugins[PLUGIN_NAME]
    return run_video(job, options, plugin.odometer, fingerprint=fingerprint)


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
    silent = logging.CRITICAL  # a dead worker is reported as its video's row, not as Dask's log lines
    cluster = None
    with dask.config.set({"distributed.scheduler.allowed-failures": ALLOWED_FAILURES}):
        if address is None:
            cluster = LocalCluster(
                n_workers=workers,
                threads_per_worker=1,
                processes=True,
                dashboard_address=None,
                silence_logs=silent,
            )
            client = Client(cluster)
        else:
            try:
                client = Client(address, timeout=CONNECT_TIMEOUT_S)
            except OSError as exc:
                raise InputError(f"--address {address}: no Dask scheduler answered ({exc})") from None
    try:
        client.register_plugin(
            OdometerPlugin(model_dir=options.model_dir, provider=options.provider, threads=threads)
        )
        token = uuid.uuid4().hex[:8]
        futures = {
            client.submit(
                _run_on_worker,
                job,
                options,
                fingerprint,
                key=f"{job.source.name}-{index}-{token}",
                pure=False,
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
    finally:
        client.close()
        if cluster is not None:
            cluster.close()
