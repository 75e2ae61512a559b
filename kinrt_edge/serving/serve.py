"""``kinrt-edge serve [BUNDLE]``: a bundle's policy behind openpi's websocket protocol or the DIYRobot's TCP one."""

from __future__ import annotations

import ipaddress
from dataclasses import dataclass
from pathlib import Path

from rich.console import Console
from rich.markup import escape

from firmware_bridge.motor_table import MotorTable
from kinrt_edge.core.api_key import API_KEY_ENV, check_api_key
from kinrt_edge.core.errors import ConfigError
from kinrt_edge.runtime.bundle import resolve_bundle
from kinrt_edge.runtime.policy import Policy
from kinrt_edge.serving.read_budget import DEFAULT_MAX_MESSAGE_BYTES, DEFAULT_READ_BYTES_PER_S, ReadLimits
from kinrt_edge.serving.server_loop import serve_forever
from kinrt_edge.serving.service import PolicyService
from kinrt_edge.serving.tcp_server import TcpPolicyServer
from kinrt_edge.serving.websocket_server import WebsocketPolicyServer

PROTOCOLS = {"openpi": WebsocketPolicyServer, "diyrobot-tcp": TcpPolicyServer}


@dataclass(frozen=True)
class ServeOptions:
    host: str = "127.0.0.1"  # this machine only; 0.0.0.0 every interface
    port: int = 8000
    protocol: str = "openpi"
    units: str = "rad"  # the client's (kinrt_edge/core/units.py); the bundle's own are converted to and from them
    motors: Path | None = None  # the motor table whose gripper scale maps travel <-> motor angle (None: the shipped one)
    threads: int | None = None
    max_message_bytes: int = DEFAULT_MAX_MESSAGE_BYTES  # larger messages are refused at their header (read_budget.py)
    read_bytes_per_s: float = DEFAULT_READ_BYTES_PER_S  # what one connection may make the server read
    api_key: str | None = None  # clients must give it (kinrt_edge/core/api_key.py); None: anyone who reaches the port


def is_loopback(host: str) -> bool:
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False  # a host name: it may well name an interface others reach


def make_server(policy, options: ServeOptions):
    if options.protocol not in PROTOCOLS:
        raise ConfigError(f"--protocol {options.protocol}: choose {' or '.join(PROTOCOLS)}")
    table = None if options.motors is None else MotorTable.load(options.motors)  # only its gripper scales are read
    api_key = check_api_key(options.api_key)
    service = PolicyService(policy, options.units, table)
    return PROTOCOLS[options.protocol](service, ReadLimits(options.max_message_bytes, options.read_bytes_per_s), api_key)


def serve(bundle: Path | None, options: ServeOptions, console: Console) -> None:
    """Load and verify the bundle, then serve until Ctrl-C."""
    bundle_dir = resolve_bundle(bundle)
    policy = Policy.load(bundle_dir, threads=options.threads)
    server = make_server(policy, options)
    m = policy.manifest
    scheme = "ws" if options.protocol == "openpi" else "tcp"
    keyed = ", API key required" if options.api_key is not None else ""
    if options.api_key is None and not is_loopback(options.host):
        console.print(
            f"[bold yellow]warning:[/] serving on {escape(options.host)} without an API key: anyone who reaches this port "
            f"can drive the policy; give --api-key KEY (or set ${API_KEY_ENV})"
        )

    def ready(port: int) -> None:
        console.print(
            f"serving {escape(str(bundle_dir))} ({m.num_experts} experts, H={m.horizon}, {m.control_hz:g} Hz, bundle units {m.state_units}, client units {options.units}) "
            f"on {scheme}://{escape(options.host)}:{port} ({options.protocol}{keyed}); Ctrl-C stops"
        )

    try:
        serve_forever(server, options.host, options.port, ready)
    except KeyboardInterrupt:
        console.print("stopped (Ctrl-C)")
    except OSError as err:  # the port is taken, the address is not this machine's, ...
        raise ConfigError(
            f"cannot listen on {options.host}:{options.port} ({err.strerror or err}); choose another --port or --host"
        ) from None
    finally:
        server.service.close()
