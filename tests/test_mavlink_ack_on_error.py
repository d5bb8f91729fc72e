"""Regression: a command whose handling raised went un-ACKed (MAVSDK then retries and times
out); it is ACKed FAILED with the reason, and counted."""

from pymavlink.dialects.v20 import common as mavlink

from tests.mavlink_helpers import Rig


def test_command_that_raises_is_acked_failed(monkeypatch):
    rig = Rig()

    def boom(cmd, now):
        raise RuntimeError("simulated fault")

    monkeypatch.setattr(rig.cmd, "handle_command", boom)
    rig.client.command(mavlink.MAV_CMD_NAV_LAND)
    msgs = rig.step()
    assert (mavlink.MAV_CMD_NAV_LAND, mavlink.MAV_RESULT_FAILED) in rig.acks(msgs)
    assert rig.ep.rejected.counts.get("handler_error") == 1


def test_set_mode_with_nan_is_denied_over_mavlink():
    rig = Rig()
    rig.client.command(mavlink.MAV_CMD_DO_SET_MODE, float("nan"), 6.0, 0.0)
    msgs = rig.step()
    assert (mavlink.MAV_CMD_DO_SET_MODE, mavlink.MAV_RESULT_DENIED) in rig.acks(msgs)
