"""The registry of open buses holds them weakly: a live bus is found, a dropped one collected."""

from __future__ import annotations

import gc
import logging
import uuid
import weakref

import pytest

from drivers.bus import InProcessNetwork, collected_unclosed, open_bus, unclosed_buses


@pytest.mark.allow_leaks("drops a bus unclosed on purpose: the registry must let it go")
def test_a_live_bus_is_found_and_a_dropped_one_is_collected(
    caplog: pytest.LogCaptureFixture,
) -> None:
    tag = uuid.uuid4().hex[:8]
    live = open_bus("virtual", f"{tag}-live")
    dropped = open_bus("virtual", f"{tag}-dropped")
    gone = weakref.ref(dropped)
    name = repr(dropped)
    try:
        assert unclosed_buses()[-2:] == [live, dropped]
        del dropped
        with caplog.at_level(logging.WARNING, logger="drivers.bus.base"):
            gc.collect()
        assert gone() is None, "the registry kept a dropped bus alive"
        assert unclosed_buses()[-1:] == [live]
        assert f"{name} was collected without close()" in caplog.messages
        assert collected_unclosed()[-1] == name
    finally:
        live.close()
    assert live not in unclosed_buses()


def test_a_bus_closed_and_collected_leaves_no_warning(caplog: pytest.LogCaptureFixture) -> None:
    net = InProcessNetwork()
    bus = net.open(f"{uuid.uuid4().hex[:8]}-leg")
    name = repr(bus)
    assert bus in unclosed_buses()
    gone = weakref.ref(bus)
    bus.close()
    del bus, net
    with caplog.at_level(logging.WARNING, logger="drivers.bus.base"):
        gc.collect()
    assert gone() is None
    assert caplog.messages == []
    assert name not in collected_unclosed()
