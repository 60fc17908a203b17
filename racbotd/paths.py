"""Where the daemon's files are, by the daemon's own rules (light: racbotctl imports it)."""

from __future__ import annotations

import os

from racbotd.config import RacbotdConfig

__all__ = ["SYSTEMD_CONTROL_SOCKET", "control_socket_path", "sim_card_path"]

SYSTEMD_CONTROL_SOCKET = "/run/racbotd/control.sock"
"""The control socket of the installed service (systemd/racbotd.service, RuntimeDirectory)."""


def control_socket_path(config: RacbotdConfig, environ: dict[str, str] | None = None) -> str:
    """The control socket's path: the configured one, else a per-user runtime location."""
    env = os.environ if environ is None else environ
    configured = config.links.control_socket_path
    if configured:
        return configured
    if env.get("RUNTIME_DIRECTORY"):
        return os.path.join(env["RUNTIME_DIRECTORY"].split(":")[0], "control.sock")
    if env.get("XDG_RUNTIME_DIR"):
        return os.path.join(env["XDG_RUNTIME_DIR"], "racbotd.sock")
    return f"/tmp/racbotd-{os.getuid()}.sock"


def sim_card_path(config: RacbotdConfig) -> str:
    """The simulated card's file (fpga.backend = 'sim'): the configured one, else one per
    robot id on tmpfs."""
    return config.sim.card_path or f"/dev/shm/racbot-card-{config.robot.id}"
