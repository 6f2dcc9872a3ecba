"""The studies on a real Dask cluster (studies/cluster.py, issue #16 part 3): a ``dask scheduler``
and two ``dask worker`` processes on 127.0.0.1, started here and killed after; the same results as
in this process, a worker killed mid-study losing no sample, the LocalCluster path, the errors.

Opens TCP ports on loopback: run it in a private network namespace
(``unshare -n bash -c 'ip link set lo up; python -m pytest -q tests/test_cluster.py'``).
Small batches and short flights, so the file takes seconds of flying; most of its time is the
cluster's start.
"""

from __future__ import annotations

import contextlib
import json
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

pytest.importorskip("distributed", reason="dask[distributed] is not installed (pip install -e '.[cluster]')")

import dask  # noqa: E402
import distributed  # noqa: E402

from mavquad.cli import main  # noqa: E402
from studies.basin import basin_study  # noqa: E402
from studies.cluster import ClusterError, run_tasks  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
DASK = Path(sys.executable).with_name("dask")  # the venv's CLI: its workers import this checkout
START_TIMEOUT_S = 120.0  # the cluster's start on a loaded 2-core machine
#: Design III, 12 sets of the thesis distribution, 2 s flights: a few seconds of flying in all.
STUDY = dict(design=3, samples=12, seed=5, duration_s=2.0, settle_window_s=0.5, distribution="thesis",
             integration="sampled")


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _spawn(*args: str) -> subprocess.Popen:
    return subprocess.Popen([str(DASK), *args], cwd=REPO, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                            start_new_session=True)


def _worker(address: str, name: str) -> subprocess.Popen:
    # No nanny: the process is the worker, so SIGKILL to it is a worker lost mid-task.
    return _spawn("worker", address, "--nthreads", "1", "--no-nanny", "--no-dashboard", "--host", "127.0.0.1",
                  "--name", name, "--death-timeout", "60")


def _stop(procs) -> None:
    for p in procs:
        if p.poll() is None:
            p.kill()
    for p in procs:
        with contextlib.suppress(subprocess.TimeoutExpired):
            p.wait(timeout=10)


def _wait_for_workers(address: str, n: int) -> None:
    with distributed.Client(address, timeout=START_TIMEOUT_S, set_as_default=False) as c:
        c.wait_for_workers(n, timeout=START_TIMEOUT_S)


@pytest.fixture(scope="module")
def cluster():
    """``(address, [scheduler, worker, worker])``: a real scheduler and two single-threaded workers."""
    address = f"tcp://127.0.0.1:{_free_port()}"
    procs = [_spawn("scheduler", "--host", "127.0.0.1", "--port", address.rsplit(":", 1)[1], "--no-dashboard",
                    "--dashboard-address", "127.0.0.1:0")]
    try:
        procs += [_worker(address, f"w{i}") for i in range(2)]
        _wait_for_workers(address, 2)
        yield address, procs
    finally:
        _stop(procs)


@pytest.fixture(scope="module")
def in_process():
    return basin_study(**STUDY)


def _without_runtime(result: dict) -> str:
    r = dict(result)
    r.pop("runtime_s")
    return json.dumps(r, sort_keys=True)


def test_basin_on_the_cluster_is_the_in_process_run(cluster, in_process):
    address, _ = cluster
    on_cluster = basin_study(**STUDY, batch_size=5, scheduler=address)  # 3 tasks per mode: 5 + 5 + 2
    assert on_cluster["runtime_s"]["tasks"] == 6 and in_process["runtime_s"]["tasks"] == 2
    assert _without_runtime(on_cluster) == _without_runtime(in_process)
    # Not vacuous: the study has flights of more than one outcome to get wrong.
    assert len({o for o in in_process["per_sample"]["adaptive"]["outcome"]}) > 1 or \
        in_process["per_sample"]["fixed"]["outcome"] != in_process["per_sample"]["adaptive"]["outcome"]


def test_a_worker_killed_mid_study_loses_no_sample(cluster, in_process):
    address, _ = cluster
    victim = _worker(address, "victim")
    killed = threading.Event()
    try:
        _wait_for_workers(address, 3)

        def kill_when_busy() -> None:
            # SIGKILL the victim while it is flying a task (its share is then rerun elsewhere).
            with distributed.Client(address, timeout=30, set_as_default=False) as c:
                deadline = time.monotonic() + START_TIMEOUT_S
                while time.monotonic() < deadline:
                    addr = [a for a, w in c.scheduler_info()["workers"].items() if w.get("name") == "victim"]
                    if addr and c.processing(workers=addr).get(addr[0]):
                        os.kill(victim.pid, signal.SIGKILL)
                        killed.set()
                        return
                    time.sleep(0.05)

        killer = threading.Thread(target=kill_when_busy, daemon=True)
        killer.start()
        # One sample a task: 24 tasks of about a second, so the victim has some when it dies.
        result = basin_study(**STUDY, batch_size=1, scheduler=address)
        killer.join(timeout=30)
    finally:
        _stop([victim])
    assert killed.is_set(), "the victim worker never got a task"
    assert victim.returncode == -signal.SIGKILL
    assert result["runtime_s"]["tasks"] == 24
    assert _without_runtime(result) == _without_runtime(in_process)


def test_local_cluster_is_the_in_process_run(in_process):
    local = basin_study(**STUDY, batch_size=4, workers=2)
    assert _without_runtime(local) == _without_runtime(in_process)


def test_reproduce_on_the_cluster_is_the_in_process_run(cluster):
    from studies.reproduce_adaptive import reproduce_adaptive

    address, _ = cluster
    # One thesis run (Design III Case 1, fixed PD, 60 s), continuous and sampled: two tasks.
    here = reproduce_adaptive("design3", None, scenarios=("D3-1-0",), jobs=1)
    there = reproduce_adaptive("design3", None, scenarios=("D3-1-0",), scheduler=address)
    for r in (here, there):
        r.pop("runtime_s", None)
    assert here["scenarios"]["D3-1-0"]["final_error_m"] is not None
    assert json.dumps(there, sort_keys=True, default=str) == json.dumps(here, sort_keys=True, default=str)


def test_tune_on_the_cluster_is_the_in_process_study(cluster, capsys, tmp_path):
    """``mavquad tune --scheduler``: the trials of each batch flown by the cluster's workers over one
    connection for the whole study; the same study as flown here (batches of 2 told in order)."""
    pytest.importorskip("optuna")
    from mavquad.cli import main

    address, _ = cluster
    short = ["--scenario", "none:3", "--scenario", "case2:2", "--settle-time", "1"]
    reports = []
    for where in (["--batch", "2"], ["--batch", "2", "--scheduler", address]):
        out = tmp_path / str(len(reports))
        assert main(["tune", "missions/thesis/smc_wind_case2.toml", "--trials", "4", *short, *where,
                     "--out", str(out), "--json"]) == 0
        capsys.readouterr()
        reports.append(json.loads((out / "report.json").read_text()))
    assert reports[0]["all"] == reports[1]["all"] and len(reports[0]["all"]) == 4


def test_run_tasks_keeps_the_order_and_raises_the_tasks_error(cluster):
    address, _ = cluster
    assert run_tasks(abs, [-3, 2, -1, 0], scheduler=address) == [3, 2, 1, 0]
    seen = []
    assert run_tasks(abs, [-1, -2], progress=lambda done, total: seen.append((done, total))) == [1, 2]
    assert seen == [(1, 2), (2, 2)]
    with pytest.raises(TypeError):
        run_tasks(abs, ["not a number"], scheduler=address, retries=0)


def test_no_scheduler_at_the_address_is_a_one_line_error(capsys):
    address = f"tcp://127.0.0.1:{_free_port()}"  # nothing listens there
    with dask.config.set({"distributed.comm.timeouts.connect": "1s"}):
        with pytest.raises(ClusterError, match=f"no Dask scheduler reachable at {address}"):
            run_tasks(abs, [1], scheduler=address)
        code = main(["study", "basin", "--design", "3", "--samples", "2", "--duration", "1", "--settle-window",
                     "0.5", "--scheduler", address])
    err = capsys.readouterr().err
    assert code == 2
    assert err.startswith(f"mavquad: error: no Dask scheduler reachable at {address}") and err.count("\n") == 1


def test_bad_cluster_arguments_are_one_line_errors(capsys):
    assert main(["study", "basin", "--design", "3", "--samples", "2", "--workers", "2", "--scheduler",
                 "tcp://127.0.0.1:1"]) == 2
    assert "exclude each other" in capsys.readouterr().err
    assert main(["study", "basin", "--design", "3", "--samples", "2", "--workers", "0"]) == 2
    assert "--workers must be >= 1" in capsys.readouterr().err
    with pytest.raises(ValueError, match="workers must be a positive integer"):
        run_tasks(abs, [1], workers=0)
    with pytest.raises(ValueError, match="not both"):
        run_tasks(abs, [1], workers=2, scheduler="tcp://127.0.0.1:1")


def test_without_dask_a_one_line_error_and_in_process_runs_never_import_it(monkeypatch):
    monkeypatch.setitem(sys.modules, "distributed", None)  # as if not installed
    with pytest.raises(ClusterError, match=r"dask\[distributed\] is not installed, needed for 2 workers"):
        run_tasks(abs, [1], workers=2)
    code = ("import sys\n"
            "from studies.cluster import run_tasks\n"
            "from studies.basin import basin_study\n"
            "assert run_tasks(abs, [-1], workers=1) == [1]\n"
            "basin_study(3, 2, duration_s=0.2, settle_window_s=0.1)\n"
            "print(sorted(m for m in sys.modules if m.split('.')[0] in ('dask', 'distributed')))\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=REPO, timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "[]"


def _pair(x):
    return x, x * x


def test_reproduce_default_without_dask_runs_in_process_with_a_note(monkeypatch, capsys):
    import studies.cluster
    from studies.reproduce import run_jobs

    monkeypatch.setattr(studies.cluster, "dask_available", lambda: False)
    monkeypatch.setattr(os, "cpu_count", lambda: 2)
    monkeypatch.setitem(sys.modules, "distributed", None)  # any Dask import would fail
    assert run_jobs(_pair, [1, 2, 3]) == {1: 1, 2: 4, 3: 9}
    assert "dask[distributed] is not installed, running in this process" in capsys.readouterr().err
    with pytest.raises(ClusterError, match="not installed"):
        run_jobs(_pair, [1, 2], jobs=2)  # asked for: an error, not a fallback
