"""``hil sweep --scheduler``: a Dask cluster started as the README shows (``dask scheduler``, two
``dask worker`` processes) on 127.0.0.1, a small campaign through it; always torn down."""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

from hil.cli import main
from hil.sweep.results import read_table

ROOT = Path(__file__).resolve().parents[1]
CAMPAIGN = """
[campaign]
name = "cluster"
seed = 3
seeds = 2
duration_s = 0.2
table2_from_s = 0.1

[controllers.pid]
controller = "pid"

[axes]
noise = [0.0, 1.0]
"""


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _start(args: list[str], log: Path) -> subprocess.Popen[bytes]:
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    with log.open("wb") as out:
        return subprocess.Popen(
            args, cwd=ROOT, env=env, stdout=out, stderr=subprocess.STDOUT, start_new_session=True
        )


def _stop(proc: subprocess.Popen[bytes]) -> None:
    if proc.poll() is None:
        os.killpg(proc.pid, signal.SIGTERM)
        try:
            proc.wait(timeout=15)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait(timeout=15)


@pytest.fixture
def cluster(tmp_path: Path) -> Iterator[str]:
    """A scheduler and two single-threaded workers, as ``dask scheduler`` / ``dask worker``."""
    port = _free_port()
    address = f"tcp://127.0.0.1:{port}"
    procs: list[subprocess.Popen[bytes]] = []
    try:
        procs.append(
            _start(
                [sys.executable, "-m", "distributed.cli.dask_scheduler", "--host", "127.0.0.1",
                 "--port", str(port), "--no-dashboard"],
                tmp_path / "scheduler.log",
            )
        )  # fmt: skip
        for i in range(2):
            procs.append(
                _start(
                    [sys.executable, "-m", "distributed.cli.dask_worker", address,
                     "--host", "127.0.0.1", "--nthreads", "1", "--nworkers", "1",
                     "--no-dashboard", "--name", f"w{i}"],
                    tmp_path / f"worker{i}.log",
                )
            )  # fmt: skip
        from distributed import Client

        deadline = time.monotonic() + 60
        while True:  # the scheduler may not listen yet
            try:
                with Client(address, timeout="5s") as client:
                    client.wait_for_workers(2, timeout=60)
                break
            except OSError:
                if time.monotonic() > deadline:
                    raise
                time.sleep(0.5)
        yield address
    finally:
        for proc in reversed(procs):
            _stop(proc)


def test_a_campaign_runs_on_a_scheduler_and_two_workers_on_loopback(
    cluster: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    path = tmp_path / "c.toml"
    path.write_text(CAMPAIGN, encoding="utf-8")
    out = tmp_path / "out"
    assert main(["sweep", str(path), "--out", str(out), "--scheduler", cluster, "--quiet"]) == 0
    captured = capsys.readouterr()
    assert captured.err == ""
    rows = read_table(out / "results.parquet")
    assert [r["case_id"] for r in rows] == [
        "pid/noise=0/seed=0",
        "pid/noise=1/seed=0",
        "pid/noise=1/seed=1",
    ]
    assert all(r["status"] == "ok" and r["dq1"] > 0 for r in rows)
    from distributed import Client

    with Client(cluster, timeout="5s") as client:  # both workers were there to take them
        assert len(client.scheduler_info()["workers"]) == 2


def test_a_scheduler_that_does_not_answer_is_one_line(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    path = tmp_path / "c.toml"
    path.write_text(CAMPAIGN, encoding="utf-8")
    address = f"tcp://127.0.0.1:{_free_port()}"
    assert main(["sweep", str(path), "--out", str(tmp_path / "o"), "--scheduler", address]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "no Dask scheduler answered within 10 s" in err
    assert not (tmp_path / "o").exists()  # refused before anything was written
