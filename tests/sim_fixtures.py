"""Reusable helpers for end-to-end tests against sim_hil over real sockets.

Start a simulated vehicle on a free port in a thread, connect MAVSDK 4.x to it
with timeouts, and tear both down without the MAVSDK hangs described in
/work/shared/notes/mavsdk-4-and-can.md (``destroy()`` with a call still in
flight blocks forever; live subscriptions never end).

Typical use::

    from sim_fixtures import sim_endpoint, run_mavsdk   # tests/ is on sys.path under pytest

    with sim_endpoint(speed=10.0) as ep:           # vehicle on udpout:127.0.0.1:<free port>
        async def body(s):                          # s: MavsdkSession
            tel = s.telemetry
            await s.call(s.action.arm())            # every call bounded by a timeout
            pos = await s.first(tel.subscribe_position(), lambda p: True)
        run_mavsdk(ep.mavsdk_url, body, timeout_s=30)

Order matters: the MAVSDK session closes (waiting for its in-flight calls)
while the vehicle still answers; ``sim_endpoint`` stops the vehicle after.
"""
from __future__ import annotations

import asyncio
import contextlib
import socket
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from typing import Any, AsyncIterator, Awaitable, Callable

from sim_hil.hil.sitl import free_tcp_port, free_udp_port  # noqa: F401  (the tests import them from here)
from sim_hil.mavlink import MavlinkVehicle




def cloud_scenario(tmp_path, transmittance: float = 0.6) -> str:
    """demo-clouds with a thinner cloud, so that slowing down can keep P_non <= 1."""
    import pathlib
    src = (pathlib.Path(__file__).resolve().parents[1] / "sim_hil/scenarios/demo-clouds.toml").read_text()
    assert "transmittance = 0.25" in src
    p = tmp_path / "e2e-clouds.toml"
    p.write_text(src.replace("transmittance = 0.25", f"transmittance = {transmittance}"))
    return str(p)


def make_simulation(vehicle: str = "section7-sphere", scenario: str = "clear-sky", *, seed: int = 0,
                    model: str = "6dof"):
    """S's real Simulation for a shipped vehicle and scenario."""
    from flightsw.vehicle import load_vehicle
    from sim_hil.scenario import load_scenario
    from sim_hil.simulation import Simulation

    return Simulation(load_vehicle(vehicle), load_scenario(scenario), seed=seed, model=model)


@dataclass
class SimEndpoint:
    """A running simulated vehicle; ``mavsdk_url`` is what a MAVSDK client adds."""

    vehicle: MavlinkVehicle
    sim: Any
    port: int
    address: str
    mavsdk_url: str

    def stop(self) -> None:
        self.vehicle.close()


@contextlib.contextmanager
def sim_endpoint(vehicle: str = "section7-sphere", scenario: str = "clear-sky", *, seed: int = 0,
                 speed: float = 10.0, lockstep: bool = False, transport: str = "udp",
                 port: int | None = None, sim=None, model: str = "6dof", **vehicle_kwargs):
    """Run a MavlinkVehicle in a daemon thread; yields a :class:`SimEndpoint`.

    transport "udp": the vehicle sends to ``udpout:127.0.0.1:PORT`` and MAVSDK
    listens with ``udpin://127.0.0.1:PORT``; "tcp": the vehicle listens
    (``tcpin``) and MAVSDK connects with ``tcpout://``.  Extra keyword
    arguments go to :class:`MavlinkVehicle` (tlog_path, rates_hz, can_feed, ...).
    """
    sim = sim if sim is not None else make_simulation(vehicle, scenario, seed=seed, model=model)
    if transport == "udp":
        port = port or free_udp_port()
        address, url = f"udpout:127.0.0.1:{port}", f"udpin://127.0.0.1:{port}"
    elif transport == "tcp":
        port = port or free_tcp_port()
        address, url = f"tcpin:127.0.0.1:{port}", f"tcpout://127.0.0.1:{port}"
    else:
        raise ValueError(f"transport: 'udp' or 'tcp', got {transport!r}")
    mv = MavlinkVehicle(sim, address, speed=speed, lockstep=lockstep, **vehicle_kwargs)
    ep = SimEndpoint(mv, sim, port, address, url)
    mv.start()
    try:
        yield ep
    finally:
        ep.stop()
        assert mv.stats["loop_crashes"] == 0, "the sim loop died during the test"


class _TrackingExecutor(ThreadPoolExecutor):
    """Default executor that knows how many MAVSDK blocking calls are still running."""

    def __init__(self, max_workers: int = 32) -> None:
        super().__init__(max_workers=max_workers, thread_name_prefix="mavsdk-call")
        self._lock = threading.Lock()
        self._pending = 0

    def submit(self, fn, /, *args, **kwargs):
        with self._lock:
            self._pending += 1
        fut = super().submit(fn, *args, **kwargs)
        fut.add_done_callback(self._done)
        return fut

    def _done(self, _fut) -> None:
        with self._lock:
            self._pending -= 1

    @property
    def pending(self) -> int:
        with self._lock:
            return self._pending


def quiet_mavsdk_logs() -> None:
    """Route MAVSDK's colour log lines away from stdout (warnings and errors are kept)."""
    import mavsdk

    def _cb(level, message, file, line):
        return level.name.lower() not in ("warn", "warning", "error", "err")

    mavsdk.log_subscribe(_cb)


class MavsdkSession:
    """One MAVSDK instance connected to one autopilot, with the plugins built.

    ``call(aw, timeout_s)`` bounds an awaitable; ``spawn(coro)`` starts a task
    that is cancelled at close; ``first(agen, pred, timeout_s)`` returns the
    first streamed item satisfying ``pred`` and closes the subscription.
    """

    def __init__(self, mav, system, executor: _TrackingExecutor) -> None:
        from mavsdk.asyncio.plugins.action import ActionAsync
        from mavsdk.asyncio.plugins.mission_raw import MissionRawAsync
        from mavsdk.asyncio.plugins.offboard import OffboardAsync
        from mavsdk.asyncio.plugins.param import ParamAsync
        from mavsdk.asyncio.plugins.telemetry import TelemetryAsync

        self.mavsdk = mav
        self.system = system
        self.executor = executor
        self.telemetry = TelemetryAsync(system)
        self.param = ParamAsync(system)
        self.action = ActionAsync(system)
        self.offboard = OffboardAsync(system)
        self.mission_raw = MissionRawAsync(system)
        self._tasks: list[asyncio.Task] = []

    async def call(self, aw: Awaitable, timeout_s: float = 10.0):
        return await asyncio.wait_for(aw, timeout_s)

    def spawn(self, coro) -> asyncio.Task:
        t = asyncio.ensure_future(coro)
        self._tasks.append(t)
        return t

    async def first(self, agen: AsyncIterator, pred: Callable[[Any], bool] = lambda _x: True,
                    timeout_s: float = 10.0):
        async def _scan():
            try:
                async for x in agen:
                    if pred(x):
                        return x
            finally:
                await agen.aclose()

        return await asyncio.wait_for(_scan(), timeout_s)

    async def close(self, drain_timeout_s: float = 15.0) -> bool:
        """Cancel tasks, wait for in-flight blocking calls, then destroy().

        Returns False (and skips destroy, which would hang) when calls are still
        blocked after ``drain_timeout_s``.
        """
        for t in self._tasks:
            t.cancel()
        for t in self._tasks:
            with contextlib.suppress(BaseException):
                await t
        deadline = time.monotonic() + drain_timeout_s
        while self.executor.pending and time.monotonic() < deadline:
            await asyncio.sleep(0.02)
        if self.executor.pending:
            return False
        self.mavsdk.destroy()
        return True


@contextlib.asynccontextmanager
async def mavsdk_session(url: str, *, connect_timeout_s: float = 10.0):
    """Connect MAVSDK (as a ground station) to ``url`` and wait for the autopilot."""
    from mavsdk.asyncio import ComponentType, Configuration, Mavsdk

    loop = asyncio.get_running_loop()
    executor = getattr(loop, "_sim_fixtures_executor", None)
    if executor is None:
        executor = _TrackingExecutor()
        loop.set_default_executor(executor)
        loop._sim_fixtures_executor = executor  # type: ignore[attr-defined]
    mav = Mavsdk(Configuration.create_with_component_type(ComponentType.GROUND_STATION))
    session = None
    try:
        await asyncio.wait_for(mav.add_any_connection(url), connect_timeout_s)
        system = await mav.first_autopilot(connect_timeout_s)
        if system is None:
            raise TimeoutError(f"no autopilot heartbeat on {url} within {connect_timeout_s} s")
        session = MavsdkSession(mav, system, executor)
        yield session
    finally:
        if session is not None:
            await session.close()
        else:
            mav.destroy()


def run_mavsdk(url: str, body: Callable[[MavsdkSession], Awaitable[Any]], *, timeout_s: float = 40.0,
               connect_timeout_s: float = 10.0, quiet: bool = True):
    """Run ``await body(session)`` on a fresh event loop with an overall timeout."""
    if quiet:
        quiet_mavsdk_logs()

    async def _main():
        async with mavsdk_session(url, connect_timeout_s=connect_timeout_s) as s:
            return await asyncio.wait_for(body(s), timeout_s)

    return asyncio.run(_main())


def wait_until(pred: Callable[[], bool], timeout_s: float = 10.0, poll_s: float = 0.01) -> bool:
    """Poll ``pred`` (thread-side checks on the sim) until true or timeout."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if pred():
            return True
        time.sleep(poll_s)
    return pred()


class CutRelay:
    """Real UDP relay vehicle <-> MAVSDK that goes silent both ways on cue (a link drop).

    The vehicle sends to ``vehicle_port`` (its ``udpout``); the relay forwards to
    MAVSDK's ``udpin`` port and MAVSDK's replies back.  ``cut_after(msgid, n)``:
    once the n-th further message with that MAVLink id has been forwarded to
    the vehicle (so the vehicle acts on it), nothing passes for ``cut_s``.
    """

    def __init__(self, mavsdk_port: int, cut_s: float = 4.0):
        import socket
        import threading

        self.vehicle_side = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.vehicle_side.bind(("127.0.0.1", 0))
        self.vehicle_port = self.vehicle_side.getsockname()[1]
        self.mavsdk_side = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.mavsdk_side.bind(("127.0.0.1", 0))
        self.mavsdk_addr = ("127.0.0.1", mavsdk_port)
        self.vehicle_addr = None
        self.cut_s = cut_s
        self.cut_until = 0.0
        self.cuts = 0
        self._armed: tuple[int, int] | None = None  # (msgid, messages left before the cut)
        self._stop = threading.Event()
        self._t = threading.Thread(target=self._run, daemon=True)
        self._t.start()

    def cut_after(self, msgid: int, n: int) -> None:
        self._armed = (msgid, n)

    @staticmethod
    def msgid(data: bytes) -> int | None:
        if len(data) >= 10 and data[0] == 0xFD:
            return data[7] | (data[8] << 8) | (data[9] << 16)
        if len(data) >= 6 and data[0] == 0xFE:
            return data[5]
        return None

    def _run(self) -> None:
        import select

        socks = [self.vehicle_side, self.mavsdk_side]
        while not self._stop.is_set():
            r, _, _ = select.select(socks, [], [], 0.05)
            for s in r:
                data, addr = s.recvfrom(65535)
                silent = time.monotonic() < self.cut_until
                if s is self.vehicle_side:
                    self.vehicle_addr = addr
                    if not silent:
                        self.mavsdk_side.sendto(data, self.mavsdk_addr)
                elif self.vehicle_addr is not None and not silent:
                    self.vehicle_side.sendto(data, self.vehicle_addr)
                    armed = self._armed
                    if armed is not None and self.msgid(data) == armed[0]:
                        left = armed[1] - 1
                        self._armed = (armed[0], left) if left > 0 else None
                        if left <= 0:
                            self.cut_until = time.monotonic() + self.cut_s
                            self.cuts += 1

    def close(self) -> None:
        self._stop.set()
        self._t.join(2)
        self.vehicle_side.close()
        self.mavsdk_side.close()
