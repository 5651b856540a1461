"""Pinning the process to CPU cores (core/cpu_cores.py): specs, every thread moved, and the
refusal once JAX has sized its thread pool. The test process itself is pinned to one core
(conftest.py), so CORES here is that one core; the refusal is checked in a process given
back every core the run had."""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap

import pytest
from pydantic import ValidationError

from core.cpu_cores import available_cores, parse_cores
from server.settings import Settings
from tests.conftest import ALL_CORES

CORES = sorted(available_cores())


def run_with_every_core(script: str) -> None:
    """Run `script` (indented as it likes) in a fresh Python given back every core the test
    run had, not conftest's one; it must exit 0."""
    widen = f"import os\nos.sched_setaffinity(0, {ALL_CORES})\n"
    done = subprocess.run([sys.executable, "-c", widen + textwrap.dedent(script)],
                          capture_output=True, text=True, timeout=120,
                          env={**os.environ, "JAX_PLATFORMS": "cpu"})
    assert done.returncode == 0, done.stderr[-2000:]


def test_specs_name_the_cores_taskset_would():
    assert parse_cores("") == parse_cores("  ") == frozenset(CORES)
    first = CORES[0]
    assert parse_cores(str(first)) == parse_cores(f"{first}-{first}") == {first}
    if len(CORES) > 1 and CORES[1] == first + 1:
        assert parse_cores(f"{first}-{first + 1}") == parse_cores(f"{first + 1},{first}") \
            == {first, first + 1}
    for bad in ("x", "0-", "1-0", "-1", "0,,1"):
        with pytest.raises(ValueError, match="bad core"):
            parse_cores(bad)
    with pytest.raises(ValueError, match="not available"):
        parse_cores(str(max(CORES) + 1000))


def test_the_server_refuses_cores_it_cannot_run_on():
    assert Settings(cpu_cores=str(CORES[0])).cpu_cores == str(CORES[0])
    with pytest.raises(ValidationError, match="not available"):
        Settings(cpu_cores=str(max(CORES) + 1000))


def test_pinning_moves_every_thread_and_jax_computes_on_it():
    """In a fresh process: threads started before the pin (here one sleeping) and after it
    (XLA's) all end up on the one core, and the pool still computes."""
    run_with_every_core(f"""
        import threading, time
        from pathlib import Path
        from core.cpu_cores import jax_started, pin_to_cores
        early = threading.Thread(target=time.sleep, args=(5,), daemon=True)
        early.start()
        assert not jax_started()
        assert pin_to_cores([{ALL_CORES[-1]}]) == {{{ALL_CORES[-1]}}}
        import jax.numpy as jnp
        assert float(jnp.arange(10.0).sum()) == 45.0
        masks = {{frozenset(os.sched_getaffinity(int(t.name)))
                 for t in Path("/proc/self/task").iterdir()}}
        print(len(list(Path("/proc/self/task").iterdir())), masks)
        assert masks == {{frozenset({{{ALL_CORES[-1]}}})}}, masks
    """)


def test_pinning_after_jax_started_is_refused_but_a_no_op_is_not():
    """In a fresh process given every core the test run had (conftest pins this one to a
    single core): once JAX has started, pinning to the cores it has is a no-op and to
    fewer is refused, the affinity untouched."""
    if len(ALL_CORES) == 1:
        pytest.skip("one core: nothing else to pin to")
    run_with_every_core(f"""
        import pytest
        from core.cpu_cores import available_cores, pin_to_cores
        import jax.numpy as jnp
        float(jnp.ones(2).sum())  # JAX has started, its pool sized for {len(ALL_CORES)} cores
        assert pin_to_cores({ALL_CORES}) == frozenset({ALL_CORES})
        with pytest.raises(RuntimeError, match="before the first JAX computation"):
            pin_to_cores({ALL_CORES[:1]})
        assert available_cores() == frozenset({ALL_CORES})
        with pytest.raises(ValueError, match="no cores"):
            pin_to_cores([])
    """)


def test_the_entry_points_leave_jax_unstarted_until_they_pin():
    """A module-level JAX array anywhere under these imports would start JAX, and pinning
    would then be refused (core/skills/balance.py's UP once did)."""
    run_with_every_core("import bench.tracker, bench.serving, core.skills.train, server.__main__\n"
                        "from core.cpu_cores import jax_started\n"
                        "assert not jax_started()\n")
