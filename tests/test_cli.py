"""The installed entry point: an interrupted command exits 130 (SIGINT) or 143 (SIGTERM) with one line
saying what is kept, so that ``regrace-slam ... && next-step`` stops there."""

from __future__ import annotations

import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]


@pytest.mark.parametrize("sig, code", [(signal.SIGINT, 130), (signal.SIGTERM, 143)])
def test_interrupted_command_exits_with_the_signal_code(tmp_path, sig, code):
    proc = subprocess.Popen(
        [sys.executable, "-m", "apps.cli", "simulate", "--out", str(tmp_path), "--route", "tiny"],
        cwd=REPO,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        start_new_session=True,
        # A process started in the background of a shell without job control (as CI may run the
        # suite) inherits SIGINT ignored, and Python then installs no Ctrl-C handler: give the
        # command the disposition a terminal would.
        preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL),
    )
    deadline = time.time() + 120
    while time.time() < deadline and not (tmp_path / "sequences" / "00" / "velodyne").is_dir():
        time.sleep(0.2)
    time.sleep(1.0)
    assert proc.poll() is None, "the command finished before it could be interrupted"
    proc.send_signal(sig)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == code
    assert "Traceback" not in err
    last = err.strip().splitlines()[-1]
    assert last.startswith(f"interrupted ({sig.name})") and "--resume" in last
