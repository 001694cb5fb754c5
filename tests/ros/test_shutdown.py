"""A signal that shuts the ROS context down mid-spin is a clean end, not an error exit."""

from __future__ import annotations

import pytest

pytestmark = pytest.mark.ros


@pytest.fixture
def context(ros_env, monkeypatch):
    import rclpy

    for key, value in ros_env.items():
        monkeypatch.setenv(key, value)
    ctx = rclpy.Context()
    rclpy.init(context=ctx)
    try:
        yield ctx
    finally:
        rclpy.try_shutdown(context=ctx)


def test_error_after_shutdown_is_a_clean_end(context):
    import rclpy

    from scalecomm_ros.common import ends_on_shutdown

    rclpy.shutdown(context=context)
    with ends_on_shutdown(context):  # what a wait set built after SIGINT raises
        raise RuntimeError("failed to initialize wait set: the given context is not valid")


def test_error_while_running_propagates(context):
    from scalecomm_ros.common import ends_on_shutdown

    with pytest.raises(RuntimeError, match="real"), ends_on_shutdown(context):
        raise RuntimeError("a real error")


def test_shutdown_exceptions_end_quietly(context):
    from rclpy.executors import ExternalShutdownException

    from scalecomm_ros.common import ends_on_shutdown

    for exc in (KeyboardInterrupt, ExternalShutdownException):
        with ends_on_shutdown(context):
            raise exc()
