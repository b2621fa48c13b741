"""scripts/system_deps.sh (run first by `make install`): installs the Debian package open3d needs as root,
otherwise stops with one line naming the package and the command. The system is stubbed on PATH."""

from __future__ import annotations

import os
import subprocess
from pathlib import Path

import pytest

SCRIPT = Path(__file__).resolve().parents[1] / "scripts" / "system_deps.sh"


def _stub(bin_dir: Path, name: str, body: str) -> None:
    path = bin_dir / name
    path.write_text("#!/bin/sh\n" + body + "\n")
    path.chmod(0o755)


def _run(tmp_path: Path, uid: int, have_lib: bool, apt: bool = True, **env) -> subprocess.CompletedProcess:
    """The script with `id -u`, ldconfig, dpkg and apt-get replaced; apt-get logs its arguments."""
    bin_dir = tmp_path / "bin"
    bin_dir.mkdir(exist_ok=True)
    _stub(bin_dir, "id", f"echo {uid}")
    _stub(bin_dir, "ldconfig", "echo '\tlibusb-1.0.so.0 (libc6,x86-64) => /lib/libusb-1.0.so.0'" if have_lib else "true")
    _stub(bin_dir, "dpkg", "exit 1")
    if apt:
        _stub(bin_dir, "apt-get", f"echo \"$@\" >> {tmp_path / 'apt.log'}")
    # a PATH of the stubs and the shell's own basics only, so that the real apt-get is never reached
    basics = tmp_path / "basics"
    basics.mkdir(exist_ok=True)
    for tool in ("grep", "sh", "cat"):
        real = subprocess.run(["sh", "-c", f"command -v {tool}"], capture_output=True, text=True).stdout.strip()
        if not (basics / tool).exists():
            (basics / tool).symlink_to(real)
    full_env = {"PATH": f"{bin_dir}:{basics}", **env}
    return subprocess.run(["sh", str(SCRIPT)], env=full_env, capture_output=True, text=True, timeout=60)


def test_library_present_does_nothing(tmp_path):
    out = _run(tmp_path, uid=0, have_lib=True)
    assert out.returncode == 0 and out.stderr == ""
    assert not (tmp_path / "apt.log").exists()


def test_root_with_apt_updates_once_then_installs(tmp_path):
    out = _run(tmp_path, uid=0, have_lib=False)
    assert out.returncode == 0, out.stderr
    calls = (tmp_path / "apt.log").read_text().splitlines()
    assert len(calls) == 2 and calls[0].split()[0] == "update"
    assert calls[1].split()[:2] == ["install", "-y"] and calls[1].split()[-1] == "libusb-1.0-0"


@pytest.mark.parametrize("apt", [True, False])
def test_not_root_is_one_line_naming_package_and_command(tmp_path, apt):
    out = _run(tmp_path, uid=1000, have_lib=False, apt=apt)
    assert out.returncode == 1
    lines = out.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: ")
    assert "libusb-1.0-0" in lines[0]
    assert ("sudo apt-get install -y libusb-1.0-0" in lines[0]) == apt
    assert not (tmp_path / "apt.log").exists()


def test_skip_goes_on_with_a_warning(tmp_path):
    out = _run(tmp_path, uid=1000, have_lib=False, SYSTEM_DEPS="skip")
    assert out.returncode == 0 and out.stderr.startswith("warning: ") and "PCD" in out.stderr
