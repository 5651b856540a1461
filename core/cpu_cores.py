"""Which CPU cores this process computes on.

XLA sizes its CPU thread pool from the cores the process may run on, once, when its client
is created (the first JAX computation), and runs independent operations of one program
concurrently on that pool. One character's control step is a long chain of small
operations: on the 2-core development CPU, spreading it over two threads costs more than it
gains. Tracking 1 s of motion took 0.136-0.150 s on one core against 0.217-0.288 s on both,
and a training iteration 7.7 s against 10.7 s (docs/tracker.md, session 27); XLA's threading
flags did not do the same. So the server, the tracker bench and training can be pinned:

    pin_to_cores(parse_cores("0"))   # before the first JAX computation

A spec is what `taskset -c` takes: "0", "0,1", "0-3", "" (every core the process has).
"""

from __future__ import annotations

import argparse
import contextlib
import os
from collections.abc import Iterable
from pathlib import Path


def available_cores() -> frozenset[int]:
    """The cores this process may run on now (its affinity, not the machine's count)."""
    return frozenset(os.sched_getaffinity(0))


def parse_cores(spec: str) -> frozenset[int]:
    """Cores named by `spec` ("0", "0,2", "0-3", mixed; "" = available_cores()).
    ValueError for malformed specs or cores this process may not run on."""
    spec = spec.strip()
    if not spec:
        return available_cores()
    cores: set[int] = set()
    for part in spec.split(","):
        first, dash, last = part.strip().partition("-")
        try:
            low, high = int(first), int(last) if dash else int(first)
        except ValueError:
            raise ValueError(f"bad core list {spec!r}: expected e.g. '0', '0,1' or '0-3'") from None
        if low < 0 or high < low:
            raise ValueError(f"bad core range {part.strip()!r} in {spec!r}")
        cores.update(range(low, high + 1))
    missing = cores - available_cores()
    if missing:
        raise ValueError(f"cores {sorted(missing)} are not available to this process "
                         f"(it may run on {sorted(available_cores())})")
    return frozenset(cores)


def jax_started() -> bool:
    """Whether JAX has created its backends (and XLA sized its thread pool) already."""
    from jax._src import xla_bridge  # the public API has no such question

    return xla_bridge.backends_are_initialized()


def pin_to_cores(cores: Iterable[int]) -> frozenset[int]:
    """Restrict every thread of this process to `cores` (threads started later inherit it)
    and return them. RuntimeError once JAX has started: its thread pool would keep the
    size it was made with, for cores it may no longer use."""
    cores = frozenset(cores)
    if not cores:
        raise ValueError("no cores to pin to")
    if cores == available_cores():
        return cores
    if jax_started():
        raise RuntimeError("pin to cores before the first JAX computation: XLA has sized "
                           "its thread pool for the cores it had")
    # sched_setaffinity(0) moves only the calling thread; libraries (OpenBLAS, tqdm's
    # monitor) may have started others already.
    for task in Path("/proc/self/task").iterdir():
        with contextlib.suppress(ProcessLookupError):  # a thread that ended meanwhile
            os.sched_setaffinity(int(task.name), cores)
    return available_cores()


def add_cpu_cores_option(parser: argparse.ArgumentParser) -> None:
    """`--cpu-cores SPEC` (default "": every core); pin with
    `pin_to_cores(parse_cores(args.cpu_cores))` before the first JAX computation."""
    parser.add_argument("--cpu-cores", default="",
                        help="compute on these CPU cores, as taskset -c names them (e.g. 0; "
                             "default: all; core/cpu_cores.py)")
