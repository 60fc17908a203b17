"""The files in systemd/: the unit verifies, the example config validates, they agree."""

from __future__ import annotations

import shlex
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from racbotd.config_file import load_config

SYSTEMD_DIR = Path(__file__).resolve().parents[2] / "systemd"
UNIT = SYSTEMD_DIR / "racbotd.service"
EXAMPLE_CONFIG = SYSTEMD_DIR / "racbotd.toml"
SYSUSERS = SYSTEMD_DIR / "racbotd.sysusers"
UDEV_RULE = SYSTEMD_DIR / "99-racbot-fpga.rules"

INSTALLED_BINARY = "/usr/local/bin/racbotd"


def parse_unit(text: str) -> dict[str, list[tuple[str, str]]]:
    """Sections of a unit file as (key, value) lists in file order (keys may repeat)."""
    sections: dict[str, list[tuple[str, str]]] = {}
    current: list[tuple[str, str]] | None = None
    for raw in text.splitlines():
        line = raw.strip()
        if not line or line.startswith(("#", ";")):
            continue
        if line.startswith("[") and line.endswith("]"):
            current = sections.setdefault(line[1:-1], [])
            continue
        assert current is not None, f"assignment outside a section: {raw!r}"
        assert "=" in line and not line.endswith("\\"), f"unexpected line: {raw!r}"
        key, value = line.split("=", 1)
        current.append((key.strip(), value.strip()))
    return sections


def last(section: list[tuple[str, str]], key: str) -> str | None:
    """The effective value of a single-valued key (systemd: the last assignment wins)."""
    values = [value for k, value in section if k == key]
    return values[-1] if values else None


@pytest.fixture(scope="module")
def unit() -> dict[str, list[tuple[str, str]]]:
    return parse_unit(UNIT.read_text(encoding="utf-8"))


def _real_racbotd() -> list[str]:
    """The racbotd command of this environment: the console script, else python -m."""
    script = shutil.which("racbotd")
    if script:
        return [str(Path(script).resolve())]
    return [sys.executable, "-m", "racbotd.cli"]


def test_systemd_analyze_verify(tmp_path):
    """`systemd-analyze verify` accepts the unit without a single warning about it.

    verify exits 0 even for unknown keys or unparsable values (it only warns), so the test
    fails on any output line naming the unit. It also insists that ExecStart=/ExecStartPre=
    binaries exist, and /usr/local/bin/racbotd exists only on the robot: the temp copy
    verified here differs from the shipped file only in that executable, replaced by this
    environment's real racbotd (the console script, or ``python -m racbotd.cli``). Every
    other line, including all sandboxing options, is verified as shipped.
    """
    analyze = shutil.which("systemd-analyze")
    if analyze is None:
        pytest.skip("systemd-analyze not installed (apt-get install systemd to run this check)")
    text = UNIT.read_text(encoding="utf-8")
    replacement = shlex.join(_real_racbotd())
    lines = []
    replaced = 0
    for line in text.splitlines(keepends=True):
        if line.startswith(("ExecStart=", "ExecStartPre=")):
            assert INSTALLED_BINARY in line
            line = line.replace(INSTALLED_BINARY, replacement, 1)
            replaced += 1
        lines.append(line)
    assert replaced == 2
    copy = tmp_path / "racbotd.service"
    copy.write_text("".join(lines), encoding="utf-8")
    result = subprocess.run(
        [analyze, "verify", str(copy)],
        capture_output=True,
        text=True,
        timeout=60,
        check=False,
    )
    output = result.stdout + result.stderr
    about_unit = [line for line in output.splitlines() if "racbotd.service" in line]
    assert result.returncode == 0, output
    assert about_unit == [], output


def test_example_config_validates():
    config = load_config(EXAMPLE_CONFIG)
    assert config.fpga.backend == "hostmot4"
    assert config.fpga.device_path.startswith("/sys/bus/pci/devices/")
    assert config.scheduler.rate_hz == 1000
    assert config.links.control_socket_mode == 0o660
    for url in (config.links.brain_url, config.links.vision_url):
        assert "//127.0.0.1:" in url


def test_exec_start_pre_checks_the_config_exec_start_uses(unit):
    service = unit["Service"]
    start = shlex.split(last(service, "ExecStart") or "")
    pre = shlex.split(last(service, "ExecStartPre") or "")
    assert start[0] == pre[0] == INSTALLED_BINARY
    assert start[1] == "--config"
    assert pre[1] == "check-config"
    assert pre[2] == start[2] == "/etc/racbotd/racbotd.toml"


def _seconds(value: str | None) -> float:
    assert value is not None and value.endswith("s"), value
    return float(value[:-1])


def test_systemd_supervises_the_daemon_the_way_it_notifies_and_stops(unit):
    """racbotd sends READY=1 and WATCHDOG=1 from its main process, exits 1 when its control
    loop dies (restart it), and stops cleanly on SIGTERM, stopping its loop itself."""
    from racbotd.daemon.hard import STOP_TIMEOUT_S

    service = unit["Service"]
    assert last(service, "Type") == "notify" and last(service, "NotifyAccess") == "main"
    assert _seconds(last(service, "WatchdogSec")) >= 1.0  # pinged every half of it
    assert last(service, "Restart") == "on-failure" and _seconds(last(service, "RestartSec")) > 0
    assert last(service, "KillSignal") == "SIGTERM" and last(service, "KillMode") == "mixed"
    # The loop gets STOP_TIMEOUT_S to stop before the daemon kills it; systemd waits longer.
    assert _seconds(last(service, "TimeoutStopSec")) > STOP_TIMEOUT_S


def test_the_control_loop_may_lock_its_memory_without_root(unit):
    from racbotd.config import RacbotdConfig

    assert RacbotdConfig().scheduler.lock_memory
    assert last(unit["Service"], "LimitMEMLOCK") == "infinity"


def test_the_service_runs_unprivileged_in_a_sandbox(unit):
    """No capability, its own user, the card through a group; the rest of the system read-only
    and out of reach. The few holes are what the daemon needs, each said below."""
    service = unit["Service"]
    sandbox = {
        "User": "racbotd",
        "Group": "racbotd",
        "SupplementaryGroups": "racbot-fpga",  # the card's resource file (udev rule)
        "CapabilityBoundingSet": "",
        "NoNewPrivileges": "yes",
        "RuntimeDirectory": "racbotd",  # the control socket
        "RuntimeDirectoryMode": "0750",
        "ProtectSystem": "strict",
        "ProtectHome": "yes",
        "PrivateTmp": "yes",
        "PrivateDevices": "no",  # would deny /dev/mem (the unit says why)
        "ProtectKernelTunables": "no",  # would make the card's resource file under /sys ro
        "ProtectKernelModules": "yes",
        "ProtectControlGroups": "yes",
        "RestrictAddressFamilies": "AF_UNIX AF_INET AF_INET6",  # control socket, links
        "RestrictNamespaces": "yes",
        "LockPersonality": "yes",
        "MemoryDenyWriteExecute": "no",  # not verified with the robot's numpy/uvloop builds
        "SystemCallArchitectures": "native",
    }
    assert {key: last(service, key) for key in sandbox} == sandbox


def test_only_the_control_loop_is_real_time(unit):
    """The loop sets SCHED_FIFO on itself (the unit grants the limit); a unit-wide policy
    would make the soft side real-time too, so none is set; its priority fits the limit."""
    for key in ("CPUSchedulingPolicy", "CPUSchedulingPriority", "Nice"):
        assert last(unit["Service"], key) is None
    from racbotd.config import RacbotdConfig

    assert RacbotdConfig().scheduler.realtime_priority <= int(last(unit["Service"], "LimitRTPRIO"))


def test_installs_into_multi_user_target(unit):
    assert last(unit["Install"], "WantedBy") == "multi-user.target"


def test_control_socket_lives_in_the_runtime_directory(unit):
    config = load_config(EXAMPLE_CONFIG)
    runtime = last(unit["Service"], "RuntimeDirectory")
    assert config.links.control_socket_path == f"/run/{runtime}/control.sock"


def test_sysusers_and_udev_rule_create_what_the_unit_uses(unit):
    service = unit["Service"]
    entries = [
        line.split()[:2]
        for line in SYSUSERS.read_text(encoding="utf-8").splitlines()
        if line.strip() and not line.startswith("#")
    ]
    assert ["u", last(service, "User")] in entries  # `u` also creates the same-named group
    assert last(service, "Group") == last(service, "User")
    assert ["g", last(service, "SupplementaryGroups")] in entries
    rule = UDEV_RULE.read_text(encoding="utf-8")
    assert f"chgrp {last(service, 'SupplementaryGroups')} /sys%p/resource5" in rule
    assert 'ATTR{vendor}=="0x10b5"' in rule and 'ATTR{device}=="0x9030"' in rule
    config = load_config(EXAMPLE_CONFIG)
    assert config.fpga.device_path.endswith("/resource5")
