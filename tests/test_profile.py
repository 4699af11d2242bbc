"""The part profile (warpmask.sim.profile): exclusive times on a known clock, nothing outside a block."""

import pytest

from warpmask.sim import profile as profile_module
from warpmask.sim.profile import part, profile_parts


def test_nested_parts_are_timed_exclusively_and_add_up_to_the_total(monkeypatch):
    clock = iter([0.0, 1.0, 3.0, 7.0, 8.0, 10.0, 11.0, 20.0])  # the instants of the boundaries below [s]
    monkeypatch.setattr(profile_module.time, "perf_counter", lambda: next(clock))
    with profile_parts("cpu") as times:  # starts at 0
        with part("set-up"):  # 1 .. 8, with 3 .. 7 inside it
            with part("solve"):
                pass
        with part("solve"):  # 10 .. 11: another part of the same name at the top
            pass
    # (ends at 20)
    assert times.to_mapping() == {"set-up": 3.0, "set-up/solve": 4.0, "solve": 1.0, "other": 12.0, "total": 20.0}
    assert times.calls == {"set-up": 1, "set-up/solve": 1, "solve": 1}


def test_outside_a_profile_a_part_does_nothing_and_profiles_do_not_nest(monkeypatch):
    def no_sync(device):
        raise AssertionError("a part outside a profile synchronised the device")

    monkeypatch.setattr(profile_module.wp, "synchronize_device", no_sync)
    with part("solve"):
        pass
    monkeypatch.undo()
    with profile_parts("cpu"):
        with pytest.raises(RuntimeError, match="cannot nest"):
            with profile_parts("cpu"):
                pass
    with part("after"):  # the block closed: a part does nothing again
        pass
