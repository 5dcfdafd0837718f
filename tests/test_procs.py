"""The loopback tests' processes never outlive their test: a test that fails stops what it started
(tests/procs.py), and a test process killed outright (a CI timeout) takes its children with it."""

import os
import subprocess
import sys
import time

import pytest

from .procs import Procs

# a child as ours are: it holds its lifeline first thing (mpf_outer.lifeline, as every CLI of ours does)
SLEEPER = ["-c", "from mpf_outer import lifeline; lifeline.hold(); import time; print('up', flush=True); "
                 "time.sleep(600)"]


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    with open(f"/proc/{pid}/stat") as fh:                # a zombie is not running
        return fh.read().split()[2] != "Z"


def test_a_failing_test_stops_every_process_it_started():
    pids = []
    with pytest.raises(AssertionError):
        with Procs() as procs:
            for name in ("a", "b"):
                pids.append(procs.start(name, SLEEPER).pid)
                assert procs.readline(name) == "up\n"
            assert False, "the test fails here"
    assert not any(_alive(p) for p in pids)


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="PR_SET_PDEATHSIG is Linux's")
def test_a_test_process_killed_outright_takes_its_children_with_it(tmp_path):
    script = tmp_path / "victim.py"
    script.write_text("import sys, time\n"
                      f"sys.path.insert(0, {os.getcwd()!r})\n"
                      "from tests.procs import Procs\n"
                      "with Procs() as procs:\n"
                      f"    p = procs.start('child', {SLEEPER!r})\n"
                      "    print(p.pid, flush=True)\n"
                      "    time.sleep(600)\n")
    victim = subprocess.Popen([sys.executable, str(script)], stdout=subprocess.PIPE, text=True)
    try:
        child = int(victim.stdout.readline())
        assert _alive(child)
        victim.kill()                                      # SIGKILL: no __exit__, no finally
        victim.wait()
        deadline = time.monotonic() + 10
        while _alive(child) and time.monotonic() < deadline:
            time.sleep(0.05)
        assert not _alive(child)
    finally:
        victim.kill()
        victim.stdout.close()
