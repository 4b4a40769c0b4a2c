"""Exit codes of ``python -m torchtrack`` in a subprocess (README: 0 success, 1 an error the message
explains, 2 bad usage): the module entry point, argparse and the error handler of ``cli.main``."""

import os
import subprocess
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]


def _run(*argv, cwd) -> subprocess.CompletedProcess:
    env = dict(os.environ, OMP_NUM_THREADS="1", PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    return subprocess.run([sys.executable, "-m", "torchtrack", *argv], cwd=cwd, env=env, capture_output=True,
                          text=True, timeout=300)


def test_usage_errors_exit_2(tmp_path):
    none = _run(cwd=tmp_path)  # no command: the help, and exit 2
    assert none.returncode == 2 and "usage: torchtrack" in none.stdout
    missing = _run("calibrate", cwd=tmp_path)  # argparse: a required argument missing
    assert missing.returncode == 2 and "required" in missing.stderr
    bad = _run("convert", str(tmp_path / "a.npy"), str(tmp_path / "o"), "--frames", "0", cwd=tmp_path)  # UsageError
    assert bad.returncode == 2 and "usage error" in bad.stderr and "--frames must be >= 1" in bad.stderr
    assert "Traceback" not in bad.stderr + missing.stderr


def test_explained_errors_exit_1_and_name_the_file(tmp_path):
    front = tmp_path / "front.npy"
    np.save(front, np.zeros((4, 4), dtype=np.uint16))
    r = _run("calibrate", str(front), str(tmp_path / "missing_back.npy"), "--out", str(tmp_path / "o"),
             "--fx", "580", "--fy", "580", "--cx", "1.5", "--cy", "1.5", "--width", "4", "--height", "4", cwd=tmp_path)
    assert r.returncode == 1, (r.stdout, r.stderr)
    assert "error:" in r.stderr and "Traceback" not in r.stderr
    assert "front.npy" in r.stderr and "no depth at all" in r.stderr  # an all-zero frame, named

