"""Keep DDS on loopback: the environment every rclpy process of the stack runs with.

NOTES.md section 2: ``ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST`` keeps discovery on this host, and
the Fast DDS profile shipped beside this module binds every participant to 127.0.0.1 and shared
memory. Entry scripts pass :func:`ros_environment` to the processes they start; in-process users
(tests) call :func:`apply_to_process` before ``rclpy.init``.
"""
from __future__ import annotations

import os
import socket
from pathlib import Path
from typing import Mapping, MutableMapping

PROFILE_PATH = Path(__file__).resolve().with_name('fastdds_loopback.xml')

#: Domain ids 0..232 are valid for Fast DDS with the default port mapping.
MAX_DOMAIN_ID = 232


def ros_environment(domain_id: int | None = None,
                    base: Mapping[str, str] | None = None) -> dict[str, str]:
    """Return a copy of ``base`` (default ``os.environ``) with the stack's DDS settings applied."""
    env = dict(os.environ if base is None else base)
    env['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
    env['FASTRTPS_DEFAULT_PROFILES_FILE'] = str(PROFILE_PATH)
    env['FASTDDS_DEFAULT_PROFILES_FILE'] = str(PROFILE_PATH)
    env['RMW_IMPLEMENTATION'] = 'rmw_fastrtps_cpp'
    env.pop('ROS_STATIC_PEERS', None)
    if domain_id is not None:
        env['ROS_DOMAIN_ID'] = str(check_domain_id(domain_id))
    return env


def apply_to_process(domain_id: int | None = None,
                     environ: MutableMapping[str, str] | None = None) -> None:
    """Apply the DDS settings to this process' environment (call before ``rclpy.init``)."""
    target = os.environ if environ is None else environ
    new = ros_environment(domain_id, base=target)
    target.clear()
    target.update(new)


def check_domain_id(domain_id: int) -> int:
    if not 0 <= int(domain_id) <= MAX_DOMAIN_ID:
        raise ValueError(f'ROS_DOMAIN_ID must be in 0..{MAX_DOMAIN_ID}, got {domain_id}')
    return int(domain_id)


def _domain_ports(domain_id: int) -> tuple[int, int]:
    # RTPS well-known ports: PB=7400, DG=250; discovery multicast d0=0, first unicast d1=10.
    base = 7400 + 250 * domain_id
    return base, base + 10


def free_domain_id(start: int | None = None) -> int:
    """Pick a domain id whose discovery ports on 127.0.0.1 are free right now.

    Tests and demos each take their own, so a test run never talks to a demo that is running.
    The search starts from a value derived from the process id to spread concurrent runs.
    """
    first = (os.getpid() % 100) + 100 if start is None else start
    for offset in range(MAX_DOMAIN_ID + 1):
        domain = (first + offset) % (MAX_DOMAIN_ID + 1)
        if domain == 0:
            continue
        if all(_udp_port_free(p) for p in _domain_ports(domain)):
            return domain
    raise RuntimeError('no free ROS domain id found on 127.0.0.1')


def _udp_port_free(port: int) -> bool:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
        try:
            sock.bind(('127.0.0.1', port))
        except OSError:
            return False
    return True
