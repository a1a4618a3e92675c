"""onnxruntime threads on a shared machine: 1 thread against 2, with and without spinning worker threads.

onnxruntime's intra-op worker threads spin after each parallel node before they sleep (session
config ``session.intra_op.allow_spinning``), as libgomp's do under its default wait policy. On a
machine whose cores other work also wants, a spinning thread holds a core the thread it waits for
needs. This times the raft_small flow graph (640x192, 6 iterations, the one flow graph of an unsplit export) and the
DIS model's head (640x192, hidden 128) in three sessions each, taking turns, the order rotating
every round: 1 thread; 2 threads spinning (onnxruntime's default); 2 threads not spinning
(``VisualOdometer``'s default). Random weights; medians; the load is recorded.

Each round runs twice, on the idle machine and on a busy one: ``--busy-procs`` processes that each
keep a core busy (a pure-Python loop, the default priority) are resumed for the busy half and
stopped for the idle half, so both conditions alternate within one run.

    python bench/threads.py --out bench/results/threads.json
"""

from __future__ import annotations

import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Annotated

import numpy as np
import onnxruntime as ort
import typer
from common import (
    OtherWork,
    command_line,
    describe,
    export_random_model,
    machine,
    machine_load,
    median,
    write_report,
)

from deepvo.runtime.cli.common import make_app, reports_errors
from deepvo.runtime.model.contract import FLOW_INPUTS, HEAD_INPUTS
from deepvo.training.config import build_model_config, load_preset

app = make_app(__doc__)
DEFAULT_WORKDIR = Path(tempfile.gettempdir()) / "deepvo-bench-threads"
# name: (threads, allow spinning)
SESSIONS = {"1 thread": (1, True), "2 threads, spinning": (2, True), "2 threads, no spinning": (2, False)}


CONDITIONS = ("idle", "busy")


class BusyLoad:
    """``count`` processes that each spin a core when resumed; stopped (no load) until then."""

    def __init__(self, count: int) -> None:
        self.processes = [subprocess.Popen([sys.executable, "-c", "while True: pass"]) for _ in range(count)]
        self.set(busy=False)

    def set(self, *, busy: bool) -> None:
        for process in self.processes:
            process.send_signal(signal.SIGCONT if busy else signal.SIGSTOP)
        time.sleep(0.2)  # the scheduler sees the change

    def close(self) -> None:
        for process in self.processes:
            process.kill()
            process.wait()


def session(path: Path, threads: int, spin: bool) -> ort.InferenceSession:
    options = ort.SessionOptions()
    options.intra_op_num_threads = threads
    options.add_session_config_entry("session.intra_op.allow_spinning", "1" if spin else "0")
    return ort.InferenceSession(str(path), options, providers=["CPUExecutionProvider"])


@app.command()
@reports_errors("bench/threads.py")
def command(
    out: Annotated[Path, typer.Option(help="JSON report to write.")],
    workdir: Annotated[Path, typer.Option(help="Exports.")] = DEFAULT_WORKDIR,
    rounds: Annotated[int, typer.Option(help="Timed rounds per graph.")] = 9,
    busy_procs: Annotated[int, typer.Option(help="Processes that spin a core each in the busy half.")] = 2,
) -> None:
    load_start = machine_load()
    started = time.perf_counter()
    rng = np.random.default_rng(0)
    graphs = {}
    raft = build_model_config(load_preset("edge")["model"], {"width": 640, "height": 192, "weights": "none"})
    # The one flow graph: a pair's whole flow in one session, as the recorded results before the split.
    _, raft_dir = export_random_model(raft, workdir / "raft_small", split_flow=False)
    images = [rng.uniform(-1, 1, (1, 3, 192, 640)).astype(np.float32) for _ in FLOW_INPUTS]
    graphs["raft_small flow"] = (raft_dir / "flow.onnx", dict(zip(FLOW_INPUTS, images)))
    dis = build_model_config(load_preset("dis")["model"], {"width": 640, "height": 192})
    _, dis_dir = export_random_model(dis, workdir / "dis")
    state = np.zeros((dis.num_layers, 1, dis.hidden_size), np.float32)
    flow = rng.normal(0, 3, (1, 2, 192, 640)).astype(np.float32)
    graphs["dis head (hidden 128)"] = (dis_dir / "head.onnx", dict(zip(HEAD_INPUTS, (flow, state, state))))
    results = {}
    other = OtherWork()
    load = BusyLoad(busy_procs)
    try:
        for graph, (path, feeds) in graphs.items():
            sessions = {name: session(path, *setting) for name, setting in SESSIONS.items()}
            times = {c: {name: [] for name in sessions} for c in CONDITIONS}
            names = list(sessions)
            with other.paused(graph):
                for r in range(rounds + 1):  # round 0 warms up
                    for condition in CONDITIONS if r % 2 == 0 else CONDITIONS[::-1]:
                        load.set(busy=condition == "busy")
                        for name in names[r % len(names) :] + names[: r % len(names)]:
                            time.sleep(0.02)  # the previous session's threads settle
                            start = time.perf_counter()
                            sessions[name].run(None, feeds)
                            if r:
                                times[condition][name].append(time.perf_counter() - start)
                    load.set(busy=False)
            results[graph] = {
                c: {name: describe(values) for name, values in times[c].items()} for c in CONDITIONS
            }
            for c in CONDITIONS:
                print(
                    f"{graph} ({c}): "
                    + ", ".join(f"{n} {1000 * median(v):.1f} ms" for n, v in times[c].items()),
                    flush=True,
                )
    finally:
        load.close()
    write_report(
        out,
        {
            "bench": "threads",
            "command": command_line(),
            "machine": machine(),
            "load": {"start": load_start, "end": machine_load()},
            "other_work": other.record(),
            "busy": f"{busy_procs} processes spinning a core each (pure Python loop, nice 0)",
            "sessions": {name: {"threads": t, "allow_spinning": s} for name, (t, s) in SESSIONS.items()},
            "seconds": time.perf_counter() - started,
            "results": results,
        },
    )


if __name__ == "__main__":
    app()
