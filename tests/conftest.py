"""Shared fixtures: an isolated ROS 2 environment per test process and an rclpy context."""
from __future__ import annotations

import os
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parent.parent
PYTHON = str(REPO / ".venv" / "bin" / "python")


@pytest.fixture
def ros_env(monkeypatch) -> dict[str, str]:
    """Environment for this process and its children: a domain id unique to this test process,
    discovery on localhost only, and the project's Fast DDS profile. Returns a copy of os.environ."""
    monkeypatch.setenv("ROS_DOMAIN_ID", str(os.getpid() % 200 + 20))
    monkeypatch.setenv("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    monkeypatch.setenv("FASTRTPS_DEFAULT_PROFILES_FILE", str(REPO / "config" / "fastdds.xml"))
    monkeypatch.setenv("PYTHONUNBUFFERED", "1")
    return dict(os.environ)


@pytest.fixture
def rclpy_context(ros_env):
    """An initialised rclpy context of its own, shut down after the test."""
    import rclpy
    from rclpy.context import Context

    context = Context()
    rclpy.init(context=context)
    yield context
    rclpy.try_shutdown(context=context)
