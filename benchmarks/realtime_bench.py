"""Realtime benchmark: the paper's demo in wall-clock time, at 1000, 500 and 250 Hz, idle and
under load. Prints figures, asserts nothing.

Run: ``make bench-realtime`` (``python -m benchmarks.realtime_bench``). Options:

* ``--rates 1000,500,250`` the control rates;
* ``--load`` also each rate with one CPU kept busy by a background process
  (``python3 -c 'while True: pass'``, started by the benchmark, ``--load-procs N`` of them);
* ``--rt-priority N`` / ``--cpu LIST``: the runs' SCHED_FIFO priority and affinity;
* ``--emulator thread|process``: where the emulator runs (``hil demo --realtime --emulator``);
* ``--wakeup S``: first, the host's own wake-up latency: a loop that does nothing but sleep to
  absolute deadlines at the first rate for S seconds (SCHED_FIFO when ``--rt-priority`` is
  given), with idle CPUs free to halt and with ``/dev/cpu_dma_latency`` held at 0; a wake-up
  later than two periods is what trips the drives' SYNC watchdog whatever the loop does;
* ``--levers``: at the first rate, idle, the run with each hygiene lever switched off in turn
  (GC control, warm-up, the deferred MCAP writer, the plant's integration in slack, sleeping
  instead of spinning before the SYNC), against all levers on.

Each run is the demo's workload exactly (:func:`hil.runs.demo.run_demo` with ``realtime``: fafs, the
paper's trajectory for 6 s, the default FD profile, MCAP recording, no figures) in a fresh
subprocess, so that one run's interpreter state (frozen objects, scheduling policy) never
carries into the next. For each: whether it ended normally or the trip and its reason; cycles
run, skipped and overruns; deadline misses; SYNC interval jitter and SYNC-to-last-command
latency p50/p99/max; the controller's compute per cycle and the emulator's per SYNC and per
plant integration; the largest ratio of a Table 2 row to the lock-step run's at the same rate.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

LEVERS = (
    "gc_control",
    "warm_up",
    "deferred_recording",
    "advance_in_slack",
    "sleep_wait",
)
LOAD_CODE = "while True: pass"


def _one(rate: float, out: Path, opts: dict[str, Any], off: str | None) -> dict[str, Any]:
    """One realtime demo run in this process (the child side)."""
    from hil.runs.demo import run_demo
    from hil.runs.lockstep import LoopConfig
    from hil.runs.realtime import RealtimeOptions

    if off == "sleep_wait":
        import hil.runs.realtime as realtime

        def spin_last_ms(deadline: float) -> None:  # what the loop did before issue 11
            now = time.monotonic()
            if now < deadline - 0.002:
                time.sleep(deadline - now - 0.001)
            while time.monotonic() < deadline:
                pass

        realtime.wait_until = spin_last_ms
    options = RealtimeOptions(
        rt_priority=opts.get("rt_priority"),
        cpus=tuple(opts["cpus"]) if opts.get("cpus") else None,
        gc_control=off != "gc_control",
        warm_up=off != "warm_up",
        defer_recording=off != "deferred_recording",
        integrate_in_slack=off != "advance_in_slack",
        mlock=True,  # as `hil demo --realtime`
    )
    import contextlib
    import io

    with contextlib.redirect_stdout(io.StringIO()):
        result = run_demo(
            LoopConfig(rate_hz=rate),
            out,
            plots=False,
            realtime=options,
            emulator=opts.get("emulator", "thread"),
        )
    return {"table": result["table"], "stats": result["stats"]}


def _lockstep_table(rate: float) -> dict[str, float]:
    from hil.runs.lockstep import LoopConfig, run_lockstep

    return run_lockstep(LoopConfig(rate_hz=rate)).log.table2()


def _wakeup(rate: float, seconds: float, opts: dict[str, Any]) -> dict[str, Any]:
    """The host's wake-up latency: sleep to absolute deadlines, do nothing else (the child)."""
    from hil.runs.realtime import RealtimeOptions, prepare_process, wait_until
    from hil.runs.rt_stats import Histogram

    options = RealtimeOptions(
        rt_priority=opts.get("rt_priority"),
        cpus=tuple(opts["cpus"]) if opts.get("cpus") else None,
        mlock=True,
        cpu_latency=bool(opts.get("cpu_latency")),
    )
    applied = prepare_process(options, lambda line: print(line, file=sys.stderr))
    period = 1.0 / rate
    late = Histogram()
    n = int(seconds * rate)
    over = [0, 0, 0]  # later than 0.5, 1 and 2 periods
    t0 = time.monotonic() + period
    for k in range(n):
        deadline = t0 + k * period
        wait_until(deadline)
        lag = time.monotonic() - deadline
        late.add(lag * 1e6)
        for i, f in enumerate((0.5, 1.0, 2.0)):
            over[i] += lag > f * period
    return {"late": late.summary(), "over": over, "n": n, "applied": applied}


def _wakeup_report(label: str, run: dict[str, Any]) -> str:
    if "error" in run:
        return f"{label:24} probe failed: {run['error']}"
    n, (half, one, two) = run["n"], run["over"]
    return (
        f"{label:24} wake-up lateness {_fmt(run['late'])} us (p50/p99/max); later than "
        f"0.5 / 1 / 2 periods: {half} / {one} / {two} of {n} ({100 * two / n:.3f} % > 2)"
    )


def _child(args: argparse.Namespace) -> None:
    opts = json.loads(args.child_opts)
    if args.child == "wakeup":
        print(json.dumps(_wakeup(args.child_rate, float(opts["seconds"]), opts)))
        return
    with tempfile.TemporaryDirectory() as tmp:
        if args.child == "lockstep":
            print(json.dumps({"table": _lockstep_table(args.child_rate)}))
            return
        off = None if args.child == "all" else args.child
        print(json.dumps(_one(args.child_rate, Path(tmp), opts, off), default=str))


def _spawn(kind: str, rate: float, opts: dict[str, Any]) -> dict[str, Any]:
    cmd = [
        sys.executable,
        "-m",
        "benchmarks.realtime_bench",
        "--child",
        kind,
        "--child-rate",
        str(rate),
        "--child-opts",
        json.dumps(opts),
    ]
    done = subprocess.run(cmd, capture_output=True, text=True, timeout=600, check=False)
    lines = [ln for ln in done.stdout.splitlines() if ln.startswith("{")]
    if done.returncode != 0 or not lines:
        tail = (done.stderr.strip().splitlines() or ["no output"])[-1]
        return {"error": f"exit {done.returncode}: {tail}"}
    return json.loads(lines[-1])  # type: ignore[no-any-return]


def _fmt(d: dict[str, Any] | None) -> str:
    if not d or not d.get("n"):
        return "-"
    return f"{d['p50']:.0f}/{d['p99']:.0f}/{d['max']:.0f}"


def _ratio(table: dict[str, float], ref: dict[str, float]) -> str:
    if not table or not ref:
        return "-"
    worst = max((table[k] / ref[k] for k in ref if k in table and ref[k]), default=math.nan)
    return f"{worst:.3f}"


def _report(label: str, run: dict[str, Any], ref: dict[str, float]) -> str:
    if "error" in run:
        return f"{label:24} run failed: {run['error']}"
    s = run["stats"]
    rt = s["realtime"]
    emu = s.get("emulator_realtime") or {}
    lat = rt.get("latency", {})
    ended = "normal end" if s.get("phase") == "inactive" else f"TRIP: {s['monitor_trips'][:1]}"
    return (
        f"{label:24} {ended}\n"
        f"{'':24} cycles run {rt['cycles_run']}, skipped {rt['cycles_skipped']} "
        f"({rt['overruns']} overruns), deadline misses {rt['deadline_misses']} "
        f"({100 * rt['deadline_miss_fraction']:.3f} %)\n"
        f"{'':24} SYNC interval jitter {_fmt(rt['interval_jitter_us'])} us, SYNC lateness "
        f"{_fmt(rt['sync_lateness_us'])} us, SYNC -> last command "
        f"{_fmt(lat.get('sync_to_last_command_us'))} us (p50/p99/max)\n"
        f"{'':24} compute: controller {_fmt(rt['compute_us'])} us per cycle, emulator "
        f"{_fmt(emu.get('compute_per_sync_us'))} per SYNC + "
        f"{_fmt(emu.get('compute_per_advance_us'))} per integration\n"
        f"{'':24} Table 2: worst row / lock-step {_ratio(run['table'], ref)} (target <= 1.25)"
    )


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(prog="python -m benchmarks.realtime_bench")
    parser.add_argument("--rates", default="1000,500,250")
    parser.add_argument("--load", action="store_true", help="also under a background load")
    parser.add_argument("--load-procs", type=int, default=1)
    parser.add_argument("--rt-priority", type=int, default=None)
    parser.add_argument("--cpu", default=None)
    parser.add_argument("--levers", action="store_true")
    parser.add_argument("--wakeup", type=float, default=0.0, metavar="S")
    parser.add_argument("--emulator", choices=("thread", "process"), default="thread")
    parser.add_argument("--child", default=None, help=argparse.SUPPRESS)
    parser.add_argument("--child-rate", type=float, default=None, help=argparse.SUPPRESS)
    parser.add_argument("--child-opts", default="{}", help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.child:
        _child(args)
        return
    from hil.runs.realtime import parse_cpu_list

    rates = [float(r) for r in args.rates.split(",")]
    opts: dict[str, Any] = {"rt_priority": args.rt_priority, "emulator": args.emulator}
    if args.cpu:
        opts["cpus"] = list(parse_cpu_list(args.cpu))
    print(
        f"Realtime demo (fafs, paper trajectory 6 s, fd-1M-8M, MCAP recorded), {os.cpu_count()} "
        f"CPUs, rt-priority {args.rt_priority}, cpu {args.cpu or 'any'}, emulator in a "
        f"{args.emulator}"
    )
    if args.wakeup > 0:
        print(f"\nHost wake-up latency at {rates[0]:g} Hz, {args.wakeup:g} s, idle (sleep only)")
        for qos in (False, True):
            probe = {**opts, "seconds": args.wakeup, "cpu_latency": qos}
            label = "cpu_dma_latency 0" if qos else "idle CPUs may halt"
            print(_wakeup_report(label, _spawn("wakeup", rates[0], probe)))
            sys.stdout.flush()
        print()
    refs = {rate: _spawn("lockstep", rate, opts).get("table", {}) for rate in rates}
    conditions = [("idle", 0)]
    if args.load:
        conditions.append((f"load x{args.load_procs}", args.load_procs))
    for name, procs in conditions:
        load = [subprocess.Popen([sys.executable, "-c", LOAD_CODE]) for _ in range(procs)]
        try:
            time.sleep(0.5 if load else 0)
            for rate in rates:
                print(_report(f"{rate:g} Hz, {name}", _spawn("all", rate, opts), refs[rate]))
                sys.stdout.flush()
        finally:
            for p in load:
                p.kill()
                p.wait()
    if args.levers:
        rate = rates[0]
        print(f"\nLevers at {rate:g} Hz, idle: each switched off in turn")
        print(_report("all on", _spawn("all", rate, opts), refs[rate]))
        for lever in LEVERS:
            print(_report(f"{lever} off", _spawn(lever, rate, opts), refs[rate]))
            sys.stdout.flush()


if __name__ == "__main__":
    main()
