"""Children never outlive their parent (offboard.cli.children, issue 17): a real parent process starts a real child
with `spawn` / `spawn_async`, is SIGKILLed, and the child is gone within two seconds. The control case without the
helper shows the child would otherwise live on."""
from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
CHILD = [sys.executable, "-c", "import time; time.sleep(60)"]
PARENTS = {
    "spawn": f"from offboard.cli.children import spawn\np = spawn({CHILD!r})\n",
    "spawn_async": f"import asyncio\nfrom offboard.cli.children import spawn_async\n"
                   f"p = asyncio.run(spawn_async({CHILD!r}))\n",
    "plain Popen": f"import subprocess\np = subprocess.Popen({CHILD!r})\n",
}


def alive(pid: int) -> bool:
    """Running or sleeping (a zombie waiting for its reaper has ended)."""
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except (FileNotFoundError, ProcessLookupError):
        return False
    return state != "Z"


def parent_with_child(kind: str) -> tuple[subprocess.Popen, int]:
    code = PARENTS[kind] + "print(p.pid, flush=True)\nimport time\ntime.sleep(60)\n"
    parent = subprocess.Popen([sys.executable, "-c", code], cwd=REPO, stdout=subprocess.PIPE, text=True)
    child = int(parent.stdout.readline())
    assert alive(child)
    return parent, child


def gone_within(pid: int, seconds: float) -> bool:
    deadline = time.monotonic() + seconds
    while time.monotonic() < deadline:
        if not alive(pid):
            return True
        time.sleep(0.02)
    return False


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="PR_SET_PDEATHSIG is Linux's")
@pytest.mark.parametrize("kind", ["spawn", "spawn_async"])
def test_a_child_dies_with_its_sigkilled_parent(kind):
    parent, child = parent_with_child(kind)
    parent.kill()
    parent.wait()
    assert gone_within(child, 2.0)


def test_without_the_helper_the_child_outlives_its_parent():
    parent, child = parent_with_child("plain Popen")
    try:
        parent.kill()
        parent.wait()
        assert not gone_within(child, 0.5)
    finally:
        os.kill(child, signal.SIGKILL)
