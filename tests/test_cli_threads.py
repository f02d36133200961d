"""The citrusmap command keeps OpenBLAS to one thread (its spinning threads cost the pipeline time,
docs/benchmarks.md) unless the user chose otherwise."""
import os
import subprocess
import sys

PROBE = "import os, pipeline.cli, numpy; print(os.environ['OPENBLAS_NUM_THREADS'])"


def _probe(env):
    out = subprocess.run([sys.executable, "-c", PROBE], env=env, capture_output=True, text=True, check=True)
    return out.stdout.strip()


def test_cli_sets_one_openblas_thread_before_numpy_loads():
    env = {k: v for k, v in os.environ.items() if k != "OPENBLAS_NUM_THREADS"}
    assert _probe(env) == "1"
    # set before NumPy is imported, or OpenBLAS would not read it
    out = subprocess.run([sys.executable, "-c", "import sys, pipeline.cli; print('numpy' in sys.modules)"],
                         env=env, capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"


def test_a_users_own_setting_wins():
    assert _probe({**os.environ, "OPENBLAS_NUM_THREADS": "2"}) == "2"
