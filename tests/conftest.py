"""Fixtures shared by more than one test file."""

import subprocess
import sys

import pytest


@pytest.fixture
def spin_core():
    """``spin(seconds, outside=False)`` starts a process that keeps one core busy for ``seconds``: a child of this
    process (returned, to wait for), or with ``outside`` one that descends from no process of the test (the shell
    that started it has exited), so this process counts its CPU time as another's."""
    def spin(seconds: float, outside: bool = False):
        code = f"import time\nend = time.time() + {seconds}\nwhile time.time() < end: pass"
        if outside:
            subprocess.run(["sh", "-c", f'"{sys.executable}" -c "$0" &', code], check=True)
            return None
        return subprocess.Popen([sys.executable, "-c", code])
    return spin
