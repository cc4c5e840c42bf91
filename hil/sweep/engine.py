"""The distributed engine: Dask's own ``LocalCluster`` by default, any Dask scheduler by address.

Nothing here schedules: cases are submitted to a ``distributed.Client`` (one task per case, its
key ``case-<campaign>-<case id>``, ``pure=False``) and collected with ``as_completed`` in the
order they finish. The same code path serves both clusters:

- local (default): ``LocalCluster(n_workers=N, threads_per_worker=1, processes=True)`` on
  127.0.0.1, one worker process per core (a lock-step run holds the GIL: threads would not run
  cases side by side), no dashboard;
- remote: ``--scheduler tcp://HOST:PORT`` of a cluster started with ``dask scheduler`` and
  ``dask worker`` (README "Validation campaigns"); its workers need this package installed.

Failures: a task whose worker dies is rescheduled by Dask on another worker (the scheduler's
``allowed-failures``, then ``KilledWorker``); ``retries`` re-runs a task that failed on its
worker. A case that *raises* is not a failed task: :func:`hil.runs.case.run_case_row` returns it
as a row with its traceback. Whatever still fails (a ``KilledWorker``) becomes an error row
here; the campaign goes on.

Dask's own log lines (worker start-up, an event loop busy with a lock-step run, shutdown) are
silenced: stderr is for the one line that says why a command failed.
"""

from __future__ import annotations

import logging
import os
import traceback
import warnings
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from typing import Any

from hil.errors import ConfigError

SCHEDULER_TIMEOUT_S = 10
RETRIES = 2
"""Re-runs of a task that failed on its worker (a case that raises is a row, not a failure)."""
_LOGGERS = ("distributed", "tornado", "bokeh", "asyncio")


def default_workers() -> int:
    """One worker per core this process may use."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # pragma: no cover - not Linux
        return os.cpu_count() or 1


def _quiet() -> None:
    import dask

    dask.config.set(
        {
            "distributed.admin.tick.limit": "1h",  # a case holds the GIL for seconds: no warning
            "distributed.scheduler.allowed-failures": 3,
            "distributed.admin.log-format": "%(message)s",
        }
    )
    import distributed  # noqa: F401 - its import configures its loggers: silence them after

    for name in _LOGGERS:
        logging.getLogger(name).setLevel(logging.CRITICAL + 1)


@contextmanager
def open_client(scheduler: str | None = None, workers: int | None = None) -> Iterator[Any]:
    """A ``distributed.Client``: on a new ``LocalCluster`` of ``workers`` processes (default:
    one per core), or connected to the scheduler at ``scheduler`` (``tcp://HOST:PORT``)."""
    _quiet()
    from distributed import Client, LocalCluster

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        if scheduler is not None:
            try:
                client = Client(scheduler, timeout=f"{SCHEDULER_TIMEOUT_S}s")
            except (OSError, TimeoutError, ValueError) as exc:
                raise ConfigError(
                    f"--scheduler {scheduler!r}: no Dask scheduler answered within "
                    f"{SCHEDULER_TIMEOUT_S} s ({type(exc).__name__}); start one with "
                    "`dask scheduler` and its workers with `dask worker ADDRESS`"
                ) from None
            try:
                yield client
            finally:
                client.close()
            return
        cluster = LocalCluster(
            n_workers=workers or default_workers(),
            threads_per_worker=1,
            processes=True,
            host="127.0.0.1",
            scheduler_port=0,
            dashboard_address="127.0.0.1:0",  # its HTTP routes on a free loopback port
            silence_logs=logging.CRITICAL + 1,
        )
        client = Client(cluster)
        try:
            yield client
        finally:
            client.close()
            cluster.close()


Row = dict[str, Any]


def in_worker(fn: Callable[[Any], Any], arg: Any) -> Any:
    """A task as the workers run it: ``fn(arg)`` with the package's log records (a trip's
    lifecycle transitions, at WARNING) kept off the worker's stderr, which on a local cluster is
    the user's: the row holds the trip's reason."""
    log = logging.getLogger("hil")
    if not log.handlers:
        log.addHandler(logging.NullHandler())
        log.propagate = False
    return fn(arg)


def failed_row(case_id: str, exc: BaseException, template: Callable[[str], Row]) -> Row:
    """The row of a task Dask gave up on (its worker died too often)."""
    row = template(case_id)
    row["error"] = "".join(traceback.format_exception(exc))
    row["trip_reason"] = f"{type(exc).__name__}: {exc}"
    return row


def run_tasks(
    client: Any,
    fn: Callable[..., Any],
    items: Sequence[tuple[str, Any]],
    on_done: Callable[[str, Any, BaseException | None], None],
    *,
    prefix: str = "case",
    retries: int = RETRIES,
    priorities: Sequence[int] | None = None,
) -> None:
    """Submit ``fn(arg)`` for every ``(key, arg)`` of ``items`` and call
    ``on_done(key, result, None)`` (or ``on_done(key, None, exc)`` for a task Dask gave up on) as
    each finishes. ``priorities``: Dask's task priorities (higher first; the sweep gives the
    longest cases the highest, so that a campaign does not end on one long case). On an
    interrupt the tasks still queued are cancelled."""
    from distributed import as_completed

    futures = {}
    for i, (key, arg) in enumerate(items):
        fut = client.submit(
            in_worker,
            fn,
            arg,
            key=f"{prefix}-{key}",
            pure=False,
            retries=retries,
            priority=0 if priorities is None else priorities[i],
        )
        futures[fut.key] = (key, fut)
    by_key = {fut.key: key for key, fut in futures.values()}
    try:
        for fut in as_completed([f for _, f in futures.values()]):
            key = by_key[fut.key]
            try:
                result = fut.result()
            except Exception as exc:  # KilledWorker, or a task that failed on every retry
                on_done(key, None, exc)
            else:
                on_done(key, result, None)
            fut.release()
    except BaseException:
        client.cancel([f for _, f in futures.values()])
        raise
