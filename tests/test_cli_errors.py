"""Error boundaries of the command line and the campaign runner: one line, the right code, nothing written."""

from __future__ import annotations

import os
import re
import signal
import subprocess
import sys
from pathlib import Path

from terrainflight._util.jit import JIT_PREFIX, scratch_folder, sweep_stale_jit_folders
from terrainflight.campaign.spec import load_campaign

REPO = Path(__file__).resolve().parent.parent

MISSION = """\
terrain: {synthetic: {kind: flat, size_m: [60, 60], resolution_m: 2.0}}
waypoints: {crs: local, points: [[0, 0], [8, 8]]}
"""


def _cli(*args: str, cwd: Path, env: dict[str, str] | None = None) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "terrainflight", *args],
        cwd=cwd,
        capture_output=True,
        text=True,
        timeout=120,
        env={**os.environ, **(env or {})},
    )


def _campaign(tmp_path: Path) -> Path:
    (tmp_path / "hill.yaml").write_text(MISSION)
    path = tmp_path / "campaign.yaml"
    path.write_text(
        "samples: 2\nmissions: [{file: hill.yaml}]\nfactors: {mass_scale: {uniform: [0.9, 1.1]}}\n"
    )
    return path


def test_workers_zero_is_refused_before_anything_is_written(tmp_path: Path) -> None:
    _campaign(tmp_path)
    r = _cli("campaign", "campaign.yaml", "--out", "out", "--workers", "0", cwd=tmp_path)
    assert r.returncode == 2
    assert r.stderr.strip().splitlines() == ["terrainflight: error: --workers: need at least 1 worker, got 0"]
    assert not (tmp_path / "out").exists()  # so the corrected command is not refused as "holds a campaign"


def test_an_unreachable_scheduler_leaves_no_campaign_folder(tmp_path: Path) -> None:
    _campaign(tmp_path)
    r = _cli("campaign", "campaign.yaml", "--out", "out", "--scheduler", "tcp://127.0.0.1:9", cwd=tmp_path)
    assert r.returncode == 2, r.stderr
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("terrainflight: error: --scheduler: cannot reach")
    assert not (tmp_path / "out" / "campaign_spec.json").exists()


def test_an_unnamed_mission_is_labelled_by_its_file(tmp_path: Path) -> None:
    spec = load_campaign(_campaign(tmp_path))
    assert [name for name, _ in spec.missions] == ["hill"]
    named = tmp_path / "named.yaml"
    named.write_text("name: north-slope\n" + MISSION)
    (tmp_path / "two.yaml").write_text(
        "samples: 1\nmissions: [{file: named.yaml}, {file: hill.yaml}, demo-short]\n"
    )
    spec = load_campaign(tmp_path / "two.yaml")
    labels = [name for name, _ in spec.missions]
    assert labels[:2] == ["north-slope", "hill"] and labels[2] != "mission"


def test_the_documented_campaign_error_is_the_real_one(tmp_path: Path) -> None:
    doc = (REPO / "docs" / "campaign.md").read_text()
    shown = re.search(r"\(`(campaign\.yaml: factors\.mass_scale[^`]*)`\)", doc)
    assert shown is not None, "docs/campaign.md lost its example error"
    (tmp_path / "campaign.yaml").write_text(
        "samples: 4\nmissions: [demo-short]\nfactors:\n  mass_scale: {uniform: [1.2, 0.8]}\n"
    )
    r = _cli("campaign", "campaign.yaml", "--out", "out", cwd=tmp_path)
    assert r.returncode == 2
    assert r.stderr.strip() == f"terrainflight: error: {shown.group(1)}"
    assert not (tmp_path / "out").exists()


def test_the_catch_all_turns_an_unexpected_exception_into_one_line(tmp_path: Path) -> None:
    # a real defect injected through Python itself: the mission loader gets an argument it cannot take
    code = (
        "import sys, terrainflight.config as c\n"
        "def broken(*a, **k):\n    raise ZeroDivisionError('injected defect')\n"
        "c.load_mission = broken\n"
        "sys.argv = ['terrainflight', 'check', 'x.yaml']\n"
        "from terrainflight.app.cli import main\nmain()\n"
    )
    r = subprocess.run(
        [sys.executable, "-c", code], cwd=tmp_path, capture_output=True, text=True, timeout=120
    )
    assert r.returncode == 1
    assert r.stderr.strip().splitlines() == [
        "terrainflight: error: internal error (ZeroDivisionError: injected defect); "
        "set TERRAINFLIGHT_DEBUG=1 for the traceback"
    ]
    r = subprocess.run(
        [sys.executable, "-c", code],
        cwd=tmp_path,
        capture_output=True,
        text=True,
        timeout=120,
        env={**os.environ, "TERRAINFLIGHT_DEBUG": "1"},
    )
    assert r.returncode == 1 and "Traceback" in r.stderr and "injected defect" in r.stderr


def test_a_jit_folder_of_a_killed_process_is_swept_by_the_next_build() -> None:
    code = (
        "import time\nfrom terrainflight._util.jit import scratch_folder\n"
        "with scratch_folder() as folder:\n    print(folder, flush=True)\n    time.sleep(60)\n"
    )
    proc = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True)
    try:
        folder = Path(proc.stdout.readline().strip())  # type: ignore[union-attr]
        assert folder.is_dir() and folder.name.startswith(f"{JIT_PREFIX}{proc.pid}-")
    finally:
        proc.send_signal(signal.SIGKILL)  # killed mid-build: no finally block runs there
        proc.wait(timeout=30)
    assert folder.is_dir()  # left behind by the kill
    with scratch_folder() as own:
        assert not folder.exists()  # swept when the next build started
        assert own.is_dir() and own not in sweep_stale_jit_folders()  # a live process keeps its own
    assert not own.exists()
