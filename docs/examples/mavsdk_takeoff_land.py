"""Fly `sitl vehicle` with MAVSDK over UDP, as a new user would.

    # terminal 1                      # terminal 2 (any environment with `pip install mavsdk`)
    sitl vehicle --no-camera          python docs/examples/mavsdk_takeoff_land.py

MAVSDK >= 4 (PyPI `mavsdk`, the native binding) listens on udpin://0.0.0.0:14540, where
the vehicle sends by default, discovers the autopilot and the gimbal, sets the take-off
altitude (parameter protocol), arms, takes off, holds, lands and sees the auto-disarm.
"""
import asyncio
from mavsdk.asyncio import Mavsdk, Configuration, ComponentType
from mavsdk.asyncio.plugins.action import ActionAsync
from mavsdk.asyncio.plugins.telemetry import TelemetryAsync
from mavsdk.plugins.telemetry import FlightMode  # flight_mode() gives its int value
async def first(gen):
    async for x in gen:
        return x
async def main():
    cfg = Configuration.create_with_component_type(ComponentType.GROUND_STATION)
    async with Mavsdk(cfg) as m:
        await m.add_any_connection("udpin://0.0.0.0:14540")
        sysm = await m.first_autopilot(timeout_s=15.0)
        print("system", sysm, await sysm.autopilot_type(), await sysm.vehicle_type())
        tel, act = TelemetryAsync(sysm), ActionAsync(sysm)
        print("flight mode", await tel.flight_mode(), "armed", await tel.armed())
        await act.set_takeoff_altitude(4.0)
        print("takeoff alt", await act.get_takeoff_altitude())
        await act.arm(); print("armed", await tel.armed())
        await act.takeoff()
        for _ in range(200):
            p = await tel.position(); mode = await tel.flight_mode()
            if p.relative_altitude_m > 3.85 and FlightMode(mode) == FlightMode.HOLD: break
            await asyncio.sleep(0.1)
        print("after takeoff: alt", round(p.relative_altitude_m, 2), "mode", mode, "in_air", await tel.in_air())
        await act.land()
        for _ in range(300):
            if not await tel.armed(): break
            await asyncio.sleep(0.1)
        p = await tel.position()
        print("after land: armed", await tel.armed(), "alt", round(p.relative_altitude_m, 2), "mode", await tel.flight_mode())
asyncio.run(main())
