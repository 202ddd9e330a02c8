"""The official xArm Python SDK (PyPI `xarm-python-sdk`) drives the controller twin exactly as it
drives a real xArm: connect, enable motion, position mode, run state, move, read back the pose.

The SDK is installed (without dependencies: it needs none for this) into a cached test-only folder,
`.cache/test-packages/`, never into the project's environment.
"""

from __future__ import annotations

import importlib
import os

import pytest

from fowm import LocalTwin
from packages import install

SDK = "xarm-python-sdk==1.18.4"


def install_sdk():
    install("xarm-python-sdk-1.18.4", [SDK])
    return importlib.import_module("xarm.wrapper")


@pytest.fixture(scope="module")
def twin_and_sdk():
    wrapper = install_sdk()
    from xarm.core.config.x_config import XCONF

    # The SDK knows the report streams by their ports (30001, 30002): the twin takes those, and the
    # controller's command port 502 where this user may bind it (else a free one, patched in).
    command_port = "502" if os.geteuid() == 0 else "0"
    args = ["--port", command_port, "--report-port", "30001", "--rich-port", "30002", "--side-port", "0"]
    with LocalTwin(scene="pick", speed=4.0, free_ports=False, args=args) as twin:
        XCONF.SocketConf.TCP_CONTROL_PORT = twin.command_port
        # A controller on this machine would be reached through this Unix socket instead.
        for port in (twin.command_port, twin.rich_port):
            assert not os.path.exists(f"/tmp/xarmcontroller_uds_{port}")
        yield twin, wrapper


def test_the_official_sdk_moves_the_twin_and_reads_back_the_pose_it_reached(twin_and_sdk):
    twin, wrapper = twin_and_sdk
    arm = wrapper.XArmAPI("127.0.0.1")
    try:
        assert arm.connected
        assert arm.version_number == (2, 0, 0)
        assert arm.motion_enable(enable=True) == 0
        assert arm.set_mode(0) == 0
        assert arm.set_state(state=0) == 0
        target = [480.0, -40.0, 90.0, 180.0, 0.0, 0.0]
        assert arm.set_position(*target, speed=150, wait=True, timeout=20) == 0
        code, pose = arm.get_position()
        assert code == 0
        for axis in range(3):
            assert abs(pose[axis] - target[axis]) < 5.0, pose
        assert abs(abs(pose[3]) - 180.0) < 3.0 and abs(pose[4]) < 3.0, pose
        code, angles = arm.get_servo_angle()
        assert code == 0 and len(angles) == 7
        assert arm.state == 2 and arm.error_code == 0
    finally:
        arm.disconnect()


def test_the_official_sdk_drives_the_gripper_and_stops_the_arm(twin_and_sdk):
    twin, wrapper = twin_and_sdk
    arm = wrapper.XArmAPI("127.0.0.1")
    try:
        arm.motion_enable(enable=True)
        arm.set_mode(0)
        arm.set_state(state=0)
        assert arm.set_gripper_enable(True) == 0
        assert arm.set_gripper_position(200) == 0
        for _ in range(50):
            code, position = arm.get_gripper_position()
            if abs(position - 200) < 30:
                break
            import time
            time.sleep(0.1)
        assert code == 0 and abs(position - 200) < 30, position
        arm.emergency_stop()
        code, state = arm.get_state()
        assert code == 0 and state == 4
    finally:
        arm.disconnect()
