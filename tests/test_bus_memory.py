"""The router's memory: the newest pilot command and profile for late joiners, every fault for
`exo status`, through real Zenoh queries between real sessions."""

from __future__ import annotations

from conftest import wait_for

from exo.bus_memory import BusMemory, remembered_faults
from shared import keys
from shared.node import Node


def test_a_late_joiner_gets_the_newest_command_and_profile_and_a_later_one_replaces_it(router, cfg):
    BusMemory(router)
    with Node("pilot", cfg) as pilot:
        command, profile = pilot.publisher(keys.PILOT_COMMAND), pilot.publisher(keys.PILOT_PROFILE)
        assert command.wait_matched(5) and profile.wait_matched(5)
        command.put(mode="walk", speed_m_s=0.4)
        profile.put(age_years=30.0, sex="F", height_m=1.7, mass_kg=62.0)
        command.put(mode="stand", speed_m_s=0.4)
        with Node("late", cfg) as late:
            assert wait_for(lambda: len(late.latest(keys.ALL_PILOT)) == 2, timeout=5)
            got = dict(late.latest(keys.ALL_PILOT))
            assert got[keys.PILOT_COMMAND].mode == "stand" and got[keys.PILOT_COMMAND].source == "pilot"
            assert got[keys.PILOT_PROFILE].sex == "F"
            assert [k for k, _m in late.latest(keys.PILOT_COMMAND)] == [keys.PILOT_COMMAND]


def test_a_service_that_starts_late_takes_the_newest_period_from_the_router(router, cfg):
    """The period comes at 1 Hz: a (re)started trajectory takes the newest from the router at once
    instead of holding until the next, and an offline re-run hands its core the same one."""
    from shared.service import _latched

    BusMemory(router)
    with Node("period", cfg) as period:
        pub = period.publisher(keys.GAIT_PERIOD)
        assert pub.wait_matched(5)
        for p in (1.2, 1.05):
            pub.put(period_s=p, std_s=0.02, prior_s=1.1, prior_std_s=0.05, speed_m_s=1.0)

        class Consumer:
            inputs = (keys.PILOT_COMMAND, keys.GAIT_PERIOD)

        with Node("late", cfg) as late:
            assert wait_for(lambda: len(late.latest(keys.GAIT_PERIOD)) == 1, timeout=5)
            taken = _latched(late, Consumer())
            assert [(k, m.period_s) for k, m in taken] == [(keys.GAIT_PERIOD, 1.05)]
            assert keys.GAIT_PERIOD not in dict(late.latest(keys.ALL_PILOT))  # the pilot's keys alone


def test_faults_are_remembered_per_code_so_a_stop_is_not_hidden_by_a_later_warning(router, cfg):
    BusMemory(router)
    with Node("bridge", cfg) as bridge:
        bridge._fault_pub.wait_matched(5)
        bridge.fault("estop", "e-stop latched", severity="stop")
        for i in range(5):
            bridge.fault("setpoint_step_limited", f"step {i}", severity="warning", leg="left", joint="knee_flexion")
        with Node("status", cfg) as status:
            assert wait_for(lambda: len(remembered_faults(status.session)) == 2, timeout=5)
            faults = remembered_faults(status.session)
            assert [f.code for f in faults] == ["estop", "setpoint_step_limited"]  # oldest first
            assert faults[0].severity == "stop" and faults[1].message == "step 4"
