"""Test-wide set-up: loopback DDS on a domain id of this run's own, and rclpy helpers.

Every test that uses rclpy gets the stack's DDS settings (NOTES.md section 2) with a ROS_DOMAIN_ID
that no running demo uses, so tests never talk to anything else on the machine.
"""
from __future__ import annotations

import os
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / 'tests'))
for pkg in sorted((REPO / 'src').iterdir()):
    if (pkg / 'setup.py').exists() and str(pkg) not in sys.path:
        sys.path.insert(0, str(pkg))

from i2d_common.dds import apply_to_process, free_domain_id  # noqa: E402

TEST_DOMAIN_ID = free_domain_id()
apply_to_process(TEST_DOMAIN_ID)
os.environ.setdefault('XDG_RUNTIME_DIR', f'/tmp/i2d-runtime-{os.getuid()}')
os.makedirs(os.environ['XDG_RUNTIME_DIR'], mode=0o700, exist_ok=True)
os.environ.setdefault('PYGAME_HIDE_SUPPORT_PROMPT', '1')


@pytest.fixture
def ros_context():
    """A fresh rclpy Context per test (STYLE.md), shut down afterwards."""
    import rclpy
    from rclpy.context import Context

    ctx = Context()
    rclpy.init(context=ctx)
    try:
        yield ctx
    finally:
        rclpy.shutdown(context=ctx)


@pytest.fixture
def domain_id():
    return TEST_DOMAIN_ID
