"""Command/acknowledgement machinery without sockets: an in-memory vehicle answers."""

from __future__ import annotations

import asyncio
import itertools
from types import SimpleNamespace

import pytest
from pymavlink.dialects.v20 import ardupilotmega as mav

from swarmgcs.link.commands import (
    CommandError,
    CommandTimeout,
    Expectations,
    MavResult,
    command_name,
    decode_param_value,
    encode_param_value,
    run_command,
)

TAKEOFF = mav.MAV_CMD_NAV_TAKEOFF


def ack(result: int):
    return SimpleNamespace(result=result, command=TAKEOFF)


def run(coro):
    return asyncio.run(asyncio.wait_for(coro, 10))


def test_an_answer_that_comes_during_send_is_not_missed():
    async def main():
        ex = Expectations()
        sent = []

        def send(attempt):  # the reply arrives before send() even returns
            sent.append(attempt)
            ex.fulfil(("ack", 1, TAKEOFF), ack(0))

        loop = asyncio.get_running_loop()
        got = await run_command(ex, send, 1, TAKEOFF, timeout=0.5, retries=3, clock=loop.time)
        assert got.result == 0 and sent == [0] and len(ex) == 0

    run(main())


def test_retries_then_timeout_on_the_injected_clock():
    async def main():
        ex = Expectations()
        sent = []
        loop = asyncio.get_running_loop()
        t0 = loop.time()
        with pytest.raises(CommandTimeout) as err:
            await run_command(ex, sent.append, 4, TAKEOFF, timeout=0.1, retries=2, clock=loop.time)
        assert sent == [0, 1, 2]
        assert 0.29 <= loop.time() - t0 < 0.6
        assert (err.value.sysid, err.value.attempts) == (4, 3)
        assert "NAV_TAKEOFF" in str(err.value) and isinstance(err.value, TimeoutError)
        assert len(ex) == 0

    run(main())


def test_answer_to_a_retry_is_accepted():
    async def main():
        ex = Expectations()
        loop = asyncio.get_running_loop()

        def send(attempt):
            if attempt == 2:
                loop.call_later(0.01, ex.fulfil, ("ack", 1, TAKEOFF), ack(0))

        got = await run_command(ex, send, 1, TAKEOFF, timeout=0.05, retries=5, clock=loop.time)
        assert got.result == 0

    run(main())


@pytest.mark.parametrize("result", [1, 2, 3, 4, 6, 42])
def test_refusal_raises_with_the_result(result):
    async def main():
        ex = Expectations()
        loop = asyncio.get_running_loop()

        def send(attempt):
            loop.call_soon(ex.fulfil, ("ack", 9, TAKEOFF), ack(result))

        with pytest.raises(CommandError) as err:
            await run_command(ex, send, 9, TAKEOFF, timeout=0.5, retries=0, clock=loop.time)
        assert int(err.value.result) == result and err.value.sysid == 9
        assert isinstance(err.value.result, MavResult)
        assert err.value.result.name in str(err.value)

    run(main())


def test_in_progress_stops_resends_and_waits_for_the_final_answer():
    async def main():
        ex = Expectations()
        loop = asyncio.get_running_loop()
        sent = []

        def send(attempt):
            sent.append(attempt)
            key = ("ack", 2, TAKEOFF)
            loop.call_later(0.01, ex.fulfil, key, ack(MavResult.IN_PROGRESS))
            loop.call_later(0.15, ex.fulfil, key, ack(MavResult.IN_PROGRESS))
            loop.call_later(0.30, ex.fulfil, key, ack(MavResult.ACCEPTED))

        got = await run_command(
            ex, send, 2, TAKEOFF, timeout=0.1, retries=3, clock=loop.time, progress_timeout=0.2
        )
        assert got.result == 0 and sent == [0]

    run(main())


def test_two_commands_of_one_kind_to_one_vehicle_are_serialised():
    async def main():
        ex = Expectations()
        loop = asyncio.get_running_loop()
        order = []

        def send(attempt):
            order.append(("send", loop.time()))
            loop.call_later(0.05, ex.fulfil, ("ack", 1, TAKEOFF), ack(0))

        kw = {"timeout": 0.5, "retries": 0, "clock": loop.time}
        await asyncio.gather(
            run_command(ex, send, 1, TAKEOFF, **kw), run_command(ex, send, 1, TAKEOFF, **kw)
        )
        assert len(order) == 2 and order[1][1] - order[0][1] >= 0.04

    run(main())


def test_param_value_encodings():
    assert command_name(mav.MAV_CMD_COMPONENT_ARM_DISARM) == "COMPONENT_ARM_DISARM"
    assert command_name(60000) == "60000"
    i32 = mav.MAV_PARAM_TYPE_INT32
    # ArduPilot: plain cast; PX4: the integer's bytes in the float
    assert encode_param_value(7, i32, bytewise=False) == 7.0
    wire = encode_param_value(7, i32, bytewise=True)
    assert wire != 7.0 and decode_param_value(wire, i32, bytewise=True) == 7
    assert decode_param_value(3.0, mav.MAV_PARAM_TYPE_UINT8, bytewise=False) == 3
    assert decode_param_value(0.25, mav.MAV_PARAM_TYPE_REAL32, bytewise=True) == 0.25
    neg = encode_param_value(-5, mav.MAV_PARAM_TYPE_INT16, bytewise=True)
    assert decode_param_value(neg, mav.MAV_PARAM_TYPE_INT16, bytewise=True) == -5


# ------------------------------------------------------------------ commands under loss
def test_a_lost_ack_is_made_good_by_the_vehicles_state():
    """The ACK never comes, but the state (HEARTBEAT mode, armed bit, the climb) shows
    the command took: it is Confirmed after the state shows it, not timed out."""
    from swarmgcs.link.commands import Confirmed

    async def main():
        ex = Expectations()
        loop = asyncio.get_running_loop()
        t0 = loop.time()
        state = {"climbing": False}
        sent = []

        def send(attempt):  # the vehicle takes the first copy; every ACK is lost
            sent.append(attempt)
            if attempt == 0:
                loop.call_later(0.3, lambda: state.update(climbing=True))

        got = await run_command(ex, send, 5, TAKEOFF, timeout=1.0, retries=5, clock=loop.time,
                                done=lambda: state["climbing"], poll=0.02)
        assert isinstance(got, Confirmed) and got.result is None and got.sysid == 5
        assert sent == [0] and 0.3 <= loop.time() - t0 < 0.45

    run(main())


def test_a_resent_copy_refused_because_the_first_worked_counts_as_done():
    """ArduPilot answers a take-off while already flying with FAILED: when the first copy's
    ACK was lost and the re-sent copy is refused while the vehicle climbs, it is done."""
    from swarmgcs.link.commands import Confirmed

    async def main():
        ex = Expectations()
        loop = asyncio.get_running_loop()
        state = {"climbing": False}

        def send(attempt):
            if attempt == 0:  # taken, ACK lost; the climb is reported a moment later
                loop.call_later(0.12, lambda: state.update(climbing=True))
            else:  # the copy is refused at once, before the next position report
                loop.call_later(0.01, ex.fulfil, ("ack", 2, TAKEOFF), ack(MavResult.FAILED))
                loop.call_later(0.005, lambda: state.update(climbing=True))

        got = await run_command(ex, send, 2, TAKEOFF, timeout=0.1, retries=5, clock=loop.time,
                                done=lambda: state["climbing"], poll=0.5)
        assert isinstance(got, Confirmed) and got.result is MavResult.FAILED

    run(main())


def test_a_refusal_without_the_state_is_still_an_error():
    async def main():
        ex = Expectations()
        loop = asyncio.get_running_loop()

        def send(attempt):
            loop.call_later(0.01, ex.fulfil, ("ack", 3, TAKEOFF), ack(MavResult.DENIED))

        with pytest.raises(CommandError) as err:
            await run_command(ex, send, 3, TAKEOFF, timeout=0.2, retries=5, clock=loop.time,
                              done=lambda: False)
        assert err.value.result is MavResult.DENIED

    run(main())


def test_resends_back_off_fill_confirmation_and_stop_at_the_budget():
    async def main():
        ex = Expectations()
        loop = asyncio.get_running_loop()
        times: list[tuple[int, float]] = []
        t0 = loop.time()

        def send(attempt):
            times.append((attempt, loop.time() - t0))

        with pytest.raises(CommandTimeout) as err:
            await run_command(ex, send, 4, TAKEOFF, timeout=0.1, retries=50, clock=loop.time,
                              backoff=2.0, max_timeout=0.4, budget=1.3)
        gaps = [b[1] - a[1] for a, b in itertools.pairwise(times)]
        assert [a for a, _ in times] == list(range(len(times)))  # confirmation 0, 1, 2, ...
        # 0.1, 0.2, 0.4, then capped at 0.4 until the 1.3 s budget is spent
        assert gaps[:3] == pytest.approx([0.1, 0.2, 0.4], abs=0.04)
        assert all(g == pytest.approx(0.4, abs=0.04) for g in gaps[3:])
        assert len(times) == 5 and 1.25 <= loop.time() - t0 < 1.45
        assert err.value.attempts == 5 and "in 1.3 s" in str(err.value)

    run(main())


def test_the_round_trip_sets_the_wait_and_only_first_answers_are_measured():
    from swarmgcs.link.commands import RoundTrip

    rtt = RoundTrip()
    assert rtt.timeout(1.0, 0.2, 3.0) == 1.0  # nothing measured: the default
    for x in (0.1, 0.1, 0.1, 0.1, 0.1, 0.1, 0.1, 0.1, 0.1, 0.1, 0.1, 0.1):
        rtt.add(x)
    assert rtt.srtt == pytest.approx(0.1) and rtt.timeout(1.0, 0.2, 3.0) == 0.2  # the floor
    for _ in range(60):
        rtt.add(1.0)
    assert rtt.timeout(1.0, 0.2, 3.0) == pytest.approx(1.0, abs=0.05)
    rtt.add(10.0)
    assert rtt.timeout(1.0, 0.2, 3.0) == 3.0  # ceiling

    async def main():
        ex = Expectations()
        loop = asyncio.get_running_loop()
        rt = RoundTrip()

        def send(attempt):
            if attempt == 1:  # the first copy lost: this answer is not a round-trip sample
                loop.call_later(0.05, ex.fulfil, ("ack", 1, TAKEOFF), ack(0))

        await run_command(ex, send, 1, TAKEOFF, timeout=0.1, retries=3, clock=loop.time, rtt=rt)
        assert rt.samples == 0

        def send2(attempt):
            loop.call_later(0.05, ex.fulfil, ("ack", 1, TAKEOFF), ack(0))

        await run_command(ex, send2, 1, TAKEOFF, timeout=0.1, retries=3, clock=loop.time, rtt=rt)
        assert rt.samples == 1 and rt.srtt == pytest.approx(0.05, abs=0.02)

    run(main())
