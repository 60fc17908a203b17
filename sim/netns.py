"""The team on other hosts, on one machine: two network namespaces joined by a veth pair.

The *field* namespace holds the brain and the vision, the *robot* namespace racbotd and its
simulated card (:func:`namespace_pair` makes and removes them). Every process of an exchange
is started inside one of them (``ip netns exec``), so the traffic between their private
addresses (10.233.N.1 and .2) and their multicast group never leaves the pair. Needs root
(CAP_NET_ADMIN); :func:`namespaces_available` says why not otherwise (a skip reason).

:func:`run_team_stack` starts the four processes (card, vision, racbotd, brain) with the
links across the pair (or all on loopback, for the comparison), authenticated, waits for
the brain's scenario to end and returns the brain's summary (its command round trips
included) and the daemon's Status. The test of the network issue and ``racbot-sim bench``
(phase ``network``) both run it.
"""

from __future__ import annotations

import contextlib
import json
import os
import signal
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import tomli_w

COMMAND_TIMEOUT_S = 10.0


def _ip(*args: str, namespace: str | None = None) -> None:
    command = ["ip", *args] if namespace is None else ["ip", "-n", namespace, *args]
    subprocess.run(command, check=True, capture_output=True, timeout=COMMAND_TIMEOUT_S)


def namespaces_available() -> str | None:
    """None when this process may create namespaces, else the reason it may not."""
    if os.geteuid() != 0:
        return "network namespaces need root (CAP_NET_ADMIN)"
    probe = f"racbot-probe-{os.getpid()}"
    try:
        _ip("netns", "add", probe)
    except (OSError, subprocess.SubprocessError) as exc:
        return f"cannot create a network namespace here: {exc}"
    with contextlib.suppress(OSError, subprocess.SubprocessError):
        _ip("netns", "del", probe)
    return None


@dataclass(frozen=True)
class NamespacePair:
    """The two namespaces, their veth addresses, and how to run a command in each."""

    field: str
    robot: str
    field_address: str
    robot_address: str

    def command(self, namespace: str, *argv: str) -> list[str]:
        """``argv`` run inside ``namespace``."""
        return ["ip", "netns", "exec", namespace, *argv]


@contextlib.contextmanager
def namespace_pair(tag: str) -> Iterator[NamespacePair]:
    """Create the pair (addresses 10.233.N.1 field, .2 robot, /24; lo up; multicast routed
    over the veth), yield it, then delete both namespaces (their links go with them)."""
    suffix = f"{os.getpid() % 100000}-{tag}"
    field, robot = f"rbfield-{suffix}", f"rbrobot-{suffix}"
    subnet = 10 + os.getpid() % 200
    field_address, robot_address = f"10.233.{subnet}.1", f"10.233.{subnet}.2"
    created: list[str] = []
    try:
        for name in (field, robot):
            _ip("netns", "add", name)
            created.append(name)
            _ip("link", "set", "lo", "up", namespace=name)
        _ip(
            "link",
            "add",
            "vfield",
            "netns",
            field,
            "type",
            "veth",
            "peer",
            "name",
            "vrobot",
            "netns",
            robot,
        )
        for name, device, address in (
            (field, "vfield", field_address),
            (robot, "vrobot", robot_address),
        ):
            _ip("addr", "add", f"{address}/24", "dev", device, namespace=name)
            _ip("link", "set", device, "up", namespace=name)
            _ip("route", "add", "224.0.0.0/4", "dev", device, namespace=name)
        yield NamespacePair(field, robot, field_address, robot_address)
    finally:
        for name in created:
            with contextlib.suppress(OSError, subprocess.SubprocessError):
                _ip("netns", "del", name)


@contextlib.contextmanager
def loopback_namespace(tag: str) -> Iterator[str]:
    """One fresh namespace (loopback up, multicast routed on it) for a run whose every
    process is started inside it (``racbot-sim team``), deleted on exit; yields its name."""
    name = f"rb{tag}-{os.getpid() % 100000}"
    _ip("netns", "add", name)
    try:
        _ip("link", "set", "lo", "up", namespace=name)
        _ip("link", "set", "lo", "multicast", "on", namespace=name)
        _ip("route", "add", "224.0.0.0/4", "dev", "lo", namespace=name)
        yield name
    finally:
        with contextlib.suppress(OSError, subprocess.SubprocessError):
            _ip("netns", "del", name)


# --- the team's processes across the pair -----------------------------------------------------

GROUP = "239.255.74.11"
"""The vision's multicast group inside the pair (administratively scoped)."""
BRAIN_PORT, VISION_PORT, TRUTH_PORT = 7410, 7411, 7412
START_TIMEOUT_S = 60.0
"""Bound on each start-up wait (the card running, the daemon localised; a loaded machine)."""
STOP_TIMEOUT_S = 15.0
_BIN = Path(sys.executable).parent


class StackError(RuntimeError):
    """A process of the stack exited early or a start-up wait ran out; the message says which,
    with the end of its log."""


@dataclass(frozen=True)
class Hosts:
    """Where each side of the stack runs: namespaces and addresses, or loopback."""

    field_address: str
    robot_address: str
    field_namespace: str | None = None
    robot_namespace: str | None = None
    vision_interface: tuple[str, str] | None = None
    """(field, robot) interfaces of the multicast group; None: vision over UDP unicast."""

    @classmethod
    def of(cls, pair: NamespacePair) -> Hosts:
        return cls(
            pair.field_address, pair.robot_address, pair.field, pair.robot, ("vfield", "vrobot")
        )

    @classmethod
    def loopback(cls) -> Hosts:
        return cls("127.0.0.1", "127.0.0.1")

    def in_field(self, *argv: str) -> list[str]:
        return _inside(self.field_namespace, argv)

    def in_robot(self, *argv: str) -> list[str]:
        return _inside(self.robot_namespace, argv)


def _inside(namespace: str | None, argv: tuple[str, ...]) -> list[str]:
    return list(argv) if namespace is None else ["ip", "netns", "exec", namespace, *argv]


SSL_GROUP, SSL_PORT = "224.5.23.2", 10006
"""SSL-Vision's own multicast group and detection port."""


def stack_config(
    tmp: Path, hosts: Hosts, *, authenticated: bool, ssl_vision: bool = False
) -> dict[str, Any]:
    """racbotd's configuration for the stack in ``tmp`` (key file ``tmp/team.key``); with
    ``ssl_vision`` the vision is SSL-Vision's multicast (never authenticated: plaintext
    allowed for it, the brain still authenticated)."""
    if ssl_vision:
        if hosts.vision_interface is None:
            raise ValueError("SSL-Vision is multicast: it needs the namespace pair")
        vision = {
            "vision_url": f"udp://{SSL_GROUP}:{SSL_PORT}",
            "vision_format": "ssl_vision",
            "vision_multicast_interface": hosts.vision_interface[1],
        }
    elif hosts.vision_interface is not None:
        vision = {
            "vision_url": f"udp://{GROUP}:{VISION_PORT}",
            "vision_multicast_interface": hosts.vision_interface[1],
        }
    else:
        vision = {"vision_url": f"udp://{hosts.field_address}:{VISION_PORT}"}
    config: dict[str, Any] = {
        "robot": {"id": 0},
        "links": {
            "brain_url": f"tcp://{hosts.field_address}:{BRAIN_PORT}",
            **vision,
            "control_socket_path": str(tmp / "control.sock"),
            "reconnect_max_s": 0.5,
        },
        "sim": {
            "truth_url": f"tcp://{hosts.robot_address}:{TRUTH_PORT}",
            "card_path": str(tmp / "card"),
        },
        "recorder": {"directory": str(tmp / "recordings")},
    }
    if authenticated:
        config["auth"] = {"key_file": str(tmp / "team.key"), "brain": True, "vision": True}
        if ssl_vision:
            config["auth"].update(vision=False, allow_plaintext_network=True)
        config["robot"]["team_color"] = "blue"
    return config


class _Processes:
    """Processes of the stack; stderr to ``tmp/NAME.log``; all stopped (SIGTERM, SIGKILL)."""

    def __init__(self, tmp: Path) -> None:
        self.tmp = tmp
        self.started: dict[str, subprocess.Popen[str]] = {}

    def start(self, name: str, argv: list[str]) -> subprocess.Popen[str]:
        log = open(self.tmp / f"{name}.log", "w")  # noqa: SIM115 (closed with the process)
        try:
            process = subprocess.Popen(
                argv,
                stdout=subprocess.PIPE,
                stderr=log,
                text=True,
                env={**os.environ, "PYTHONUNBUFFERED": "1"},
            )
        finally:
            log.close()
        self.started[name] = process
        return process

    def stop(self, name: str) -> tuple[int, str]:
        process = self.started.pop(name)
        if process.poll() is None:
            process.send_signal(signal.SIGTERM)
        try:
            out, _ = process.communicate(timeout=STOP_TIMEOUT_S)
        except subprocess.TimeoutExpired:
            process.kill()
            out, _ = process.communicate(timeout=STOP_TIMEOUT_S)
        return process.returncode, out

    def stop_all(self) -> dict[str, int]:
        return {name: self.stop(name)[0] for name in list(self.started)[::-1]}

    def log(self, name: str) -> str:
        return (self.tmp / f"{name}.log").read_text(errors="replace")[-3000:]

    def check_alive(self) -> None:
        for name, process in self.started.items():
            if process.poll() is not None:
                raise StackError(f"{name} exited ({process.returncode}):\n{self.log(name)}")

    def wait(self, predicate: Callable[[], bool], what: str) -> None:
        deadline = time.monotonic() + START_TIMEOUT_S
        while not predicate():
            self.check_alive()
            if time.monotonic() > deadline:
                raise StackError(f"no {what} within {START_TIMEOUT_S:g} s")
            time.sleep(0.2)


def daemon_status(socket_path: Path) -> dict[str, Any] | None:
    """``racbotctl status --json`` on the daemon's control socket (None: no answer)."""
    try:
        result = subprocess.run(
            [str(_BIN / "racbotctl"), "--socket", str(socket_path), "status", "--json"],
            capture_output=True,
            text=True,
            timeout=20.0,
        )
    except subprocess.TimeoutExpired:
        return None
    return json.loads(result.stdout) if result.returncode == 0 else None


def _localised(socket_path: Path) -> bool:
    status = daemon_status(socket_path) if socket_path.exists() else None
    return bool(((status or {}).get("telemetry") or {}).get("localised"))


@dataclass
class TeamStack:
    """A running stack (:func:`team_stack`): its processes, files and the brain's command."""

    tmp: Path
    hosts: Hosts
    procs: _Processes
    brain_argv: list[str]
    exit_codes: dict[str, int] = field(default_factory=dict)

    @property
    def control_socket(self) -> Path:
        return self.tmp / "control.sock"

    def status(self) -> dict[str, Any] | None:
        """The daemon's ``racbotctl status --json`` (None: no answer)."""
        return daemon_status(self.control_socket)

    def start_brain(self, duration_s: float) -> subprocess.Popen[str]:
        """The brain, playing the stack's scenario for ``duration_s`` then printing its JSON."""
        return self.procs.start("brain", [*self.brain_argv, "--duration", f"{duration_s:g}"])

    def brain_summary(self, timeout_s: float) -> dict[str, Any]:
        """Wait for the brain to end; its JSON summary (StackError if none)."""
        brain = self.procs.started["brain"]
        try:
            out, _ = brain.communicate(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            raise StackError(f"the brain did not end:\n{self.procs.log('brain')}") from None
        self.procs.started.pop("brain")
        summaries = [json.loads(line) for line in out.splitlines() if '"summary"' in line]
        if not summaries:
            raise StackError(f"the brain printed no summary:\n{self.procs.log('brain')}")
        return summaries[-1]


@contextlib.contextmanager
def team_stack(
    tmp: Path, hosts: Hosts, scenario_text: str, *, ssl_vision: bool = False
) -> Iterator[TeamStack]:
    """Card, vision and racbotd running and localised (the brain is the caller's to start);
    authenticated with a fresh key in ``tmp`` (``ssl_vision``: the vision publishes
    SSL-Vision packets, blue team, to SSL-Vision's group, unauthenticated). Every process is
    stopped on exit; ``exit_codes`` of the stack's processes are then in ``stack.exit_codes``."""
    from protocol import write_key_file

    key = tmp / "team.key"
    write_key_file(key)
    scenario = tmp / "scenario.toml"
    scenario.write_text(scenario_text)
    config = tmp / "racbotd.toml"
    config.write_text(
        tomli_w.dumps(stack_config(tmp, hosts, authenticated=True, ssl_vision=ssl_vision))
    )
    sim = str(_BIN / "racbot-sim")
    vision_args = ["--no-tcp", "--udp-port", str(VISION_PORT), "--key-file", str(key)]
    if ssl_vision:
        assert hosts.vision_interface is not None
        vision_args = [
            "--no-tcp", "--udp-port", str(SSL_PORT), "--multicast", SSL_GROUP,
            "--multicast-interface", hosts.vision_interface[0], "--format", "ssl_vision",
            "--team-color", "blue",
        ]  # fmt: skip
    elif hosts.vision_interface is not None:
        vision_args += ["--multicast", GROUP, "--multicast-interface", hosts.vision_interface[0]]
    brain_argv = hosts.in_field(
        sim, "brain", "--host", hosts.field_address, "--port", str(BRAIN_PORT),
        "--key-file", str(key), "--scenario", str(scenario), "--json",
    )  # fmt: skip
    procs = _Processes(tmp)
    stack = TeamStack(tmp, hosts, procs, brain_argv)
    try:
        procs.start("card", hosts.in_robot(sim, "card", "--config", str(config)))
        procs.wait(lambda: "card running" in procs.log("card"), "running card")
        procs.start(
            "vision",
            hosts.in_field(
                sim, "vision", "--host", hosts.field_address, *vision_args,
                "--truth", f"tcp://{hosts.robot_address}:{TRUTH_PORT}", "--robots", "0",
            ),
        )  # fmt: skip
        procs.start("racbotd", hosts.in_robot(str(_BIN / "racbotd"), "--config", str(config)))
        procs.wait(lambda: _localised(stack.control_socket), "localised daemon")
        yield stack
    finally:
        stack.exit_codes = procs.stop_all()


def run_team_stack(
    tmp: Path,
    hosts: Hosts,
    scenario_text: str,
    brain_duration_s: float,
    *,
    ssl_vision: bool = False,
) -> dict[str, Any]:
    """The stack of :func:`team_stack` with the brain playing ``scenario_text`` for the
    duration. Returns ``brain`` (its summary), ``status`` (the daemon's, after the brain
    ended) and ``exit_codes``; raises StackError."""
    with team_stack(tmp, hosts, scenario_text, ssl_vision=ssl_vision) as stack:
        stack.start_brain(brain_duration_s)
        brain = stack.brain_summary(brain_duration_s + START_TIMEOUT_S)
        status = stack.status()
    return {"brain": brain, "status": status, "exit_codes": stack.exit_codes}


# --- the benchmark's network phase ------------------------------------------------------------

_ACK_SCENARIO = """\
description = "the bench's command round trips: setVelocity streamed at 50 Hz, then a Halt"

[[command]]
at_s = 0.3
every_s = 0.02
until_s = {until_s}
type = "SetVelocity"
angle_rad = 0.0
speed_mps = 0.2

[[command]]
at_s = {until_s}
type = "Halt"
"""


def measure_network(
    seconds: float = 6.0,
    rounds: int = 1,
    progress: Callable[[str], None] | None = None,
    across_namespaces: bool = True,
) -> dict[str, Any]:
    """Command -> Ack round trips seen by the brain [ms], the whole daemon in between,
    authenticated: on loopback and across the namespace pair, ``rounds`` times each,
    alternating, so both see the same machine (``racbot-sim bench``, phase ``network``).
    Each figure is the median over the rounds of each run's percentile (``max``: the largest);
    ``command_ack_runs`` has every run. Without namespaces (or ``across_namespaces``
    False): loopback only, and ``network_skipped`` says why."""
    import statistics
    import tempfile

    say = progress or (lambda _text: None)
    scenario = _ACK_SCENARIO.format(until_s=0.3 + seconds)
    out: dict[str, Any] = {}
    names = ["loopback"]
    reason = (
        namespaces_available()
        if across_namespaces
        else "not asked for (--smoke: tests/net runs the stack across namespaces)"
    )
    if reason is None:
        names.append("netns")
    else:
        out["network_skipped"] = reason
    runs: list[dict[str, Any]] = []
    for round_index in range(rounds):
        for name in names:
            say(f"network: command -> Ack, {name} (round {round_index + 1} of {rounds}), "
                f"{seconds:g} s of setVelocity at 50 Hz ...")  # fmt: skip
            with tempfile.TemporaryDirectory(prefix=f"racbot-net-{name}-") as tmp:
                if name == "netns":
                    with namespace_pair("bench") as pair:
                        run = run_team_stack(Path(tmp), Hosts.of(pair), scenario, seconds + 1.5)
                else:
                    run = run_team_stack(Path(tmp), Hosts.loopback(), scenario, seconds + 1.5)
            brain = run["brain"]
            runs.append({"hosts": name, **brain["reply_ms"], "unanswered": brain["unanswered"]})
    for name in names:
        mine = [run for run in runs if run["hosts"] == name]
        out[f"command_ack_{name}_ms"] = {
            "p50": statistics.median(run["p50"] for run in mine),
            "p99": statistics.median(run["p99"] for run in mine),
            "max": max(run["max"] for run in mine),
        }
        out[f"command_ack_{name}_samples"] = sum(run["count"] for run in mine)
        out[f"command_ack_{name}_unanswered"] = sum(run["unanswered"] for run in mine)
    out["command_ack_runs"] = runs
    return out
