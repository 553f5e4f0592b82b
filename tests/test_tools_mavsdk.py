"""MAVSDK (PyPI ``mavsdk`` >= 4, its own native core, no network) flies ``sitl vehicle``
over loopback UDP exactly as MAVSDK's examples do: take-off and land, offboard attitude
rate started right after the first setpoint, the gimbal (take_control, set_angles,
angular rates), a mission uploaded, flown and finished, RTL, a geofence breach.

The vehicle runs at ``--speed 3``; every wait polls with a generous wall-clock deadline
and nothing asserts a wall time."""

import asyncio
import gc
import math
import time

import pytest

from vehicle_helpers import VehicleProcess, free_port

mavsdk = pytest.importorskip("mavsdk")
from mavsdk.asyncio import ComponentType, Configuration, Mavsdk  # noqa: E402
from mavsdk.asyncio.plugins.action import ActionAsync  # noqa: E402
from mavsdk.asyncio.plugins.telemetry import TelemetryAsync  # noqa: E402

pytestmark = pytest.mark.slow
SPEED = 3.0
EARTH_R = 6378137.0


def run_with_drone(body, *params, timeout=240.0):
    """Start a vehicle (its MAVLink to a free loopback UDP port), connect MAVSDK there
    as its examples do, run ``await body(system)``."""
    port = free_port(__import__("socket").SOCK_DGRAM)
    args = ["--no-camera", "--mavlink-udp", f"127.0.0.1:{port}", "--speed", str(SPEED)]
    for p in params:
        args += ["--param", p]

    async def main():
        cfg = Configuration.create_with_component_type(ComponentType.GROUND_STATION)
        async with Mavsdk(cfg) as m:
            try:
                await m.add_any_connection(f"udpin://127.0.0.1:{port}")
                system = await m.first_autopilot(timeout_s=30.0)
                assert system is not None, "MAVSDK found no autopilot"
                await body(system)
            finally:
                # MAVSDK 4.1's async plugins destroy their native plugin in __del__, which
                # can run on an executor thread (its last job held the plugin) while
                # Mavsdk.destroy runs here: the native core aborted the whole test
                # process once (CI, turn 7).  Their jobs end, and they go, first.
                await asyncio.get_running_loop().shutdown_default_executor()
                gc.collect()

    with VehicleProcess(*args) as v:
        try:
            asyncio.run(asyncio.wait_for(main(), timeout))
        except BaseException:
            v.stop()
            print(v.stderr[-3000:])
            raise


async def until(fn, timeout=60.0, what="condition", every=0.1):
    deadline = time.monotonic() + timeout
    last = None
    while time.monotonic() < deadline:
        last = await fn()
        if last:
            return last
        await asyncio.sleep(every)
    raise AssertionError(f"timed out waiting for {what} (last {last!r})")


def mode_name(v) -> str:
    """MAVSDK 4's flight_mode() gives the enum's int value."""
    from mavsdk.plugins.telemetry import FlightMode
    try:
        return FlightMode(int(v)).name
    except (ValueError, TypeError):
        return str(v).rsplit(".", 1)[-1]


def mode_is(tel, name):
    async def f():
        return mode_name(await tel.flight_mode()) == name
    return f


def offset(lat, lon, n, e):
    return (lat + math.degrees(n / EARTH_R),
            lon + math.degrees(e / (EARTH_R * math.cos(math.radians(lat)))))


def dist_m(lat1, lon1, lat2, lon2):
    n = math.radians(lat2 - lat1) * EARTH_R
    e = math.radians(lon2 - lon1) * EARTH_R * math.cos(math.radians(lat1))
    return math.hypot(n, e)


async def home_of(tel):
    """The home position, once MAVSDK has one (before HOME_POSITION it reads NaN)."""
    async def f():
        h = await tel.home()
        return h if math.isfinite(h.latitude_deg) and math.isfinite(h.longitude_deg) else None
    return await until(f, 60, "home position")


async def takeoff(act, tel, alt=3.0):
    await act.set_takeoff_altitude(alt)
    await act.arm()
    await act.takeoff()

    async def up():
        p = await tel.position()
        return p.relative_altitude_m > alt - 0.2 and mode_name(await tel.flight_mode()) == "HOLD"
    await until(up, 90, "take-off to hold")


async def land_and_disarm(act, tel):
    await act.land()

    async def down():
        return not await tel.armed()
    await until(down, 120, "landed and disarmed")


def test_mavsdk_takeoff_and_land():
    async def body(system):
        tel, act = TelemetryAsync(system), ActionAsync(system)
        assert not await tel.armed()
        await takeoff(act, tel, 4.0)
        assert await tel.in_air()
        p = await tel.position()
        assert abs(p.relative_altitude_m - 4.0) < 0.4
        await land_and_disarm(act, tel)
        assert not await tel.in_air()
    run_with_drone(body)


def test_mavsdk_offboard_attitude_rate_right_after_first_setpoint():
    from mavsdk.asyncio.plugins.offboard import OffboardAsync
    from mavsdk.asyncio.plugins.param import ParamAsync
    from mavsdk.plugins.offboard import AttitudeRate

    async def body(system):
        tel, act = TelemetryAsync(system), ActionAsync(system)
        off, par = OffboardAsync(system), ParamAsync(system)
        hover = await par.get_param_float("MPC_THR_HOVER")
        assert 0.05 < hover < 0.95
        await takeoff(act, tel, 3.0)
        yaw0 = (await tel.heading()).heading_deg
        alt0 = (await tel.position()).relative_altitude_m
        # as MAVSDK's offboard_attitude_rate example: one setpoint, then start()
        await off.set_attitude_rate(AttitudeRate(0.0, 0.0, 30.0, hover))
        await off.start()  # PX4 accepts on a recent setpoint: no DENIED here
        await until(mode_is(tel, "OFFBOARD"), 10, "OFFBOARD")

        async def turned():
            d = ((await tel.heading()).heading_deg - yaw0) % 360
            return 45 < d < 300
        await until(turned, 60, "a yaw turn")
        await off.set_attitude_rate(AttitudeRate(0.0, 0.0, 0.0, hover))
        alt1 = (await tel.position()).relative_altitude_m
        assert abs(alt1 - alt0) < 1.5  # hover thrust held the altitude (no position loop)
        await off.stop()
        await until(mode_is(tel, "HOLD"), 20, "HOLD after offboard.stop()")
        await land_and_disarm(act, tel)
    run_with_drone(body)


def test_mavsdk_gimbal_take_control_angles_and_rates():
    from mavsdk.asyncio.plugins.gimbal import GimbalAsync
    from mavsdk.plugins.gimbal import ControlMode, GimbalMode, SendMode

    async def body(system):
        gim = GimbalAsync(system)

        async def listed():
            gl = await gim.gimbal_list()
            return gl.gimbals if gl and gl.gimbals else None
        gimbals = await until(listed, 60, "the gimbal list")
        gid = gimbals[0].gimbal_id
        await gim.take_control(gid, ControlMode.PRIMARY)  # DO_GIMBAL_MANAGER_CONFIGURE

        async def primary():
            st = await gim.get_control_status(gid)
            return st.control_mode == ControlMode.PRIMARY
        assert await until(primary, 30, "primary control in GIMBAL_MANAGER_STATUS")
        await gim.set_angles(gid, 0.0, -45.0, 0.0, GimbalMode.YAW_FOLLOW, SendMode.ONCE)

        async def at_minus_45():
            a = await gim.get_attitude(gid)
            return abs(a.euler_angle_forward.pitch_deg + 45.0) < 3.0
        assert await until(at_minus_45, 30, "gimbal pitch -45 deg")
        p0 = (await gim.get_attitude(gid)).euler_angle_forward.pitch_deg

        async def rate_moves():
            await gim.set_angular_rates(gid, 0.0, 10.0, 0.0, GimbalMode.YAW_FOLLOW,
                                        SendMode.ONCE)
            a = await gim.get_attitude(gid)
            return a.euler_angle_forward.pitch_deg > p0 + 5.0
        assert await until(rate_moves, 30, "gimbal pitching up at 10 deg/s")
        await gim.release_control(gid)

        async def released():
            st = await gim.get_control_status(gid)
            return st.control_mode == ControlMode.NONE
        assert await until(released, 30, "control released")
    run_with_drone(body)


def test_mavsdk_mission_uploaded_flown_and_finished_then_rtl():
    from mavsdk.asyncio.plugins.mission import MissionAsync
    from mavsdk.plugins.mission import MissionItem, MissionPlan

    async def body(system):
        tel, act, mis = TelemetryAsync(system), ActionAsync(system), MissionAsync(system)
        home = await home_of(tel)
        lat0, lon0 = home.latitude_deg, home.longitude_deg

        def item(n, e, alt):
            lat, lon = offset(lat0, lon0, n, e)
            return MissionItem(latitude_deg=lat, longitude_deg=lon, relative_altitude_m=alt,
                               speed_m_s=3.0, is_fly_through=True,
                               acceptance_radius_m=1.0)
        plan = MissionPlan([item(8, 0, 4), item(8, 8, 5), item(0, 8, 4)])
        await mis.set_return_to_launch_after_mission(True)
        await mis.upload_mission(plan)
        downloaded = await mis.download_mission()
        assert len(downloaded.mission_items) == 3
        await act.arm()
        await mis.start_mission()
        await until(mode_is(tel, "MISSION"), 20, "MISSION mode")
        await until(mis.is_mission_finished, 180, "mission finished")
        prog = await mis.mission_progress()
        assert prog.total == 3
        await until(mode_is(tel, "RETURN_TO_LAUNCH"), 30, "RTL after the mission")

        async def home_and_disarmed():
            return not await tel.armed()
        await until(home_and_disarmed, 180, "landed at home, disarmed")
        p = await tel.position()
        assert dist_m(lat0, lon0, p.latitude_deg, p.longitude_deg) < 1.5
    run_with_drone(body, "RTL_RETURN_ALT=6", "COM_DISARM_LAND=1")


def test_mavsdk_goto_then_rtl():
    async def body(system):
        tel, act = TelemetryAsync(system), ActionAsync(system)
        await takeoff(act, tel, 3.0)
        home = await home_of(tel)
        lat, lon = offset(home.latitude_deg, home.longitude_deg, 10.0, 5.0)
        amsl = home.absolute_altitude_m + 4.0
        await act.goto_location(lat, lon, amsl, float("nan"))  # DO_REPOSITION

        async def there():
            p = await tel.position()
            return dist_m(lat, lon, p.latitude_deg, p.longitude_deg) < 0.8
        await until(there, 90, "at the goto location")
        await act.return_to_launch()
        await until(mode_is(tel, "RETURN_TO_LAUNCH"), 20, "RTL mode")

        async def climbed():
            return (await tel.position()).relative_altitude_m > 5.7
        await until(climbed, 60, "RTL climb to RTL_RETURN_ALT")

        async def disarmed():
            return not await tel.armed()
        await until(disarmed, 180, "landed and disarmed")
        p = await tel.position()
        assert dist_m(home.latitude_deg, home.longitude_deg, p.latitude_deg,
                      p.longitude_deg) < 1.5
    run_with_drone(body, "RTL_RETURN_ALT=6", "COM_DISARM_LAND=1")


def test_mavsdk_geofence_breach_returns():
    from mavsdk.asyncio.plugins.geofence import GeofenceAsync
    from mavsdk.plugins.geofence import Circle, FenceType, GeofenceData, Point

    async def body(system):
        tel, act = TelemetryAsync(system), ActionAsync(system)
        geo = GeofenceAsync(system)
        home = await home_of(tel)
        circle = Circle(Point(home.latitude_deg, home.longitude_deg), 8.0, FenceType.INCLUSION)
        await geo.upload_geofence(GeofenceData([], [circle]))
        await takeoff(act, tel, 3.0)
        lat, lon = offset(home.latitude_deg, home.longitude_deg, 25.0, 0.0)
        await act.goto_location(lat, lon, home.absolute_altitude_m + 3.0, float("nan"))
        await until(mode_is(tel, "RETURN_TO_LAUNCH"), 60, "RTL on the geofence breach")
        p = await tel.position()
        assert dist_m(home.latitude_deg, home.longitude_deg, p.latitude_deg,
                      p.longitude_deg) < 14.0  # turned back near the boundary, not at 25 m
    run_with_drone(body, "GF_ACTION=3", "RTL_RETURN_ALT=4")
