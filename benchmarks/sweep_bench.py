"""Sweep benchmark: campaign throughput on Dask's LocalCluster with 1 and 2 workers, the engine's
overhead per case, memory per worker.

Run: ``make bench-sweep`` (``python -m benchmarks.sweep_bench [--cases N] [--duration-s S]``).
Prints figures, asserts nothing (the machine is shared: README "Validation campaigns" has the
figures measured with it).

- throughput: ``N`` identical-length lock-step cases (pid on the paper's trajectory, seeded
  noise so that each is its own run) through :func:`hil.sweep.engine.run_tasks`, timed from the
  first submit to the last row, after one warm-up case per worker (imports, compiled kernels);
  the speed-up of 2 workers over 1;
- overhead per case: 200 no-op tasks through the same engine on one worker (submit, schedule,
  run, return, collect), and per real case: workers x elapsed - the cases' own wall time, over N;
- memory per worker: the resident set of each worker process after its cases.
"""

from __future__ import annotations

import argparse
import time
from typing import Any

from hil.runs.case import CaseSpec, run_case_row
from hil.sweep.engine import open_client, run_tasks


def _specs(n: int, duration_s: float, tag: str) -> list[tuple[str, CaseSpec]]:
    return [
        (
            f"{tag}-{i}",
            CaseSpec(
                f"{tag}-{i}",
                "pid",
                duration_s=duration_s,
                noise=1.0,
                noise_seed=i,
                table2_from_s=0.0,
            ),
        )
        for i in range(n)
    ]


def _noop(x: Any) -> Any:
    return x


def _rss() -> int:
    import psutil

    return int(psutil.Process().memory_info().rss)


def throughput(workers: int, cases: int, duration_s: float) -> dict[str, float]:
    rows: list[dict[str, Any]] = []
    with open_client(None, workers) as client:
        warm = _specs(workers, 0.05, f"warm{workers}")
        run_tasks(client, run_case_row, warm, lambda k, r, e: None, prefix="bench")
        t0 = time.perf_counter()
        run_tasks(
            client,
            run_case_row,
            _specs(cases, duration_s, f"w{workers}"),
            lambda k, r, e: rows.append(r),
            prefix="bench",
        )
        elapsed = time.perf_counter() - t0
        t1 = time.perf_counter()
        if workers == 1:
            noop = [(f"noop-{i}", i) for i in range(200)]
            run_tasks(client, _noop, noop, lambda k, r, e: None, prefix="bench")
        noop_s = (time.perf_counter() - t1) / 200
        memory = list(client.run(_rss).values())
    own = sum(r["wall_s"] for r in rows)
    return {
        "elapsed_s": elapsed,
        "cases_per_s": cases / elapsed,
        "case_wall_s": own / cases,
        "overhead_per_case_s": (workers * elapsed - own) / cases,
        "noop_task_s": noop_s,
        "rss_mib_max": max(memory) / 2**20,
    }


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--cases", type=int, default=8)
    parser.add_argument("--duration-s", type=float, default=1.0)
    args = parser.parse_args(argv)
    print(
        f"sweep benchmark: {args.cases} cases of pid, {args.duration_s:g} s at 1 kHz each, "
        "Dask LocalCluster (one process per worker, one thread each)"
    )
    one = throughput(1, args.cases, args.duration_s)
    two = throughput(2, args.cases, args.duration_s)
    for name, r in (("1 worker", one), ("2 workers", two)):
        print(
            f"  {name}: {r['cases_per_s']:.3f} cases/s ({r['elapsed_s']:.1f} s for "
            f"{args.cases}; a case {r['case_wall_s']:.2f} s of its own), engine overhead "
            f"{1000 * r['overhead_per_case_s']:.0f} ms per case, worker RSS up to "
            f"{r['rss_mib_max']:.0f} MiB"
        )
    print(f"  speed-up with 2 workers: {two['cases_per_s'] / one['cases_per_s']:.2f}x")
    print(
        "  engine time per no-op task (200 submitted at once, 1 worker): "
        f"{1000 * one['noop_task_s']:.1f} ms"
    )


if __name__ == "__main__":
    main()
