"""Shared fixtures: an isolated ROS 2 environment per test process and an rclpy context."""
from __future__ import annotations

import contextlib
import os

import pytest

from helpers import REPO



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


@pytest.fixture
def executor(rclpy_context):
    """A single-threaded executor on the test's context; its nodes are destroyed afterwards."""
    from rclpy.executors import SingleThreadedExecutor

    executor = SingleThreadedExecutor(context=rclpy_context)
    yield executor
    for node in list(executor.get_nodes()):
        executor.remove_node(node)
        node.destroy_node()
    executor.shutdown()


@contextlib.contextmanager
def _torch_threads(count: int):
    import torch

    threads = torch.get_num_threads()
    torch.set_num_threads(count)
    try:
        yield
    finally:
        torch.set_num_threads(threads)


@pytest.fixture
def one_torch_thread():
    """Run a test with one torch thread (small tensors: threads only add overhead and noise; and
    float sums then round the same way on every machine). A whole module: pytestmark =
    pytest.mark.usefixtures("one_torch_thread")."""
    with _torch_threads(1):
        yield


@pytest.fixture(scope="module")
def one_torch_thread_for_the_module():
    """one_torch_thread for module-scoped fixtures (e.g. a checkpoint trained once per module)."""
    with _torch_threads(1):
        yield
