"""``world_cases.py`` (the loop in a non-ideal world against an independent Pinocchio
loop, its gradients, sweeps and tuning in a world) in a pytest process of its own.

In the full suite's long-lived ``-n 2`` workers, XLA's CPU runtime crashed three times in
a row while compiling or serialising one of these programs into the persistent
compilation cache (a segmentation fault or an abort inside ``backend_compile_and_load``
or ``put_executable_and_time``), and never in a process of their own (eight runs);
docs/design/tests.md. Here they run as a user's script would, in a fresh interpreter with
a compilation cache of their own, and a failure of any of them fails this test with
pytest's report of it. They run in two such processes (``GROUPS``), one per ``-n 2``
worker: the loop against Pinocchio and its gradients, and the rest.
"""

import os
import pathlib
import subprocess
import sys
import tempfile

import pytest

HERE = pathlib.Path(__file__).resolve().parent
TIMEOUT_S = 900
LOOP_CASES = "independent_pinocchio_loop or central_differences"
GROUPS = {"loop": LOOP_CASES, "rest": f"not ({LOOP_CASES})"}


@pytest.mark.parametrize("group", sorted(GROUPS))
def test_the_world_cases_pass_in_a_process_of_their_own(group):
  with tempfile.TemporaryDirectory(prefix="asmc_world_cache_") as cache:
    env = dict(os.environ, ASMC_TEST_CACHE_DIR=cache)
    proc = subprocess.run(
        [sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider",
         str(HERE / "world_cases.py"), "-k", GROUPS[group]],
        cwd=HERE.parent, env=env, capture_output=True, text=True, timeout=TIMEOUT_S,
        check=False)
  assert proc.returncode == 0, (proc.stdout + proc.stderr)[-6000:]
  assert " passed" in proc.stdout and " failed" not in proc.stdout, proc.stdout[-2000:]
