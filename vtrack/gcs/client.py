"""The ground station's link to one vehicle and its companion: what ``gcs`` and ``sitl run``
use.  Vehicle commands are MAVLink (COMMAND_LONG → COMMAND_ACK, as QGroundControl and
MAVSDK send them); companion commands are zenoh queries on
``<fleet>/vehicle/<sysid>/companion/command`` (JSON request, uploaded file as the
attachment, JSON reply ``{"ok", "reason", ...}``: the records of
:mod:`vtrack.wire.records`, which the companion uses too).  Every failure is a
:class:`GcsError` whose message is the reason to show the user.
"""

from __future__ import annotations

import math
import os
import time
from pathlib import Path

from vtrack.wire import keys
from vtrack.wire.client import LinkTimeout, VehicleLink
from vtrack.wire.mav import PX4, mavlink
from vtrack.wire.records import (CommandError, CompanionCommand, CompanionReply, CompanionState,
                                 px4_mode_name)

__all__ = ["GcsError", "GroundStation", "upload_reference_args", "mode_name"]

mode_name = px4_mode_name  # PX4's name of a HEARTBEAT custom_mode


class GcsError(Exception):
    pass


class GroundStation:
    def __init__(self, connect=(), sysid: int = 1, fleet: str = keys.DEFAULT_FLEET,
                 udp: tuple | None = None, timeout: float = 5.0, session=None,
                 zenoh_config: str | None = None):
        """Raises SessionError (a bad config file, endpoint) or GcsError (a UDP port in
        use)."""
        from vtrack.wire.session import open_session

        self.sysid, self.fleet, self.timeout = sysid, fleet, timeout
        # lockstep, set by a ground station that holds the clock (sitl run): the tick its
        # companion commands are issued at (served after the companion computed it)
        self.lockstep_step: int | None = None
        self._own_session = session is None and (udp is None or bool(connect))
        self.session = session
        if self._own_session:
            self.session = open_session(connect=list(connect) or [
                f"tcp/127.0.0.1:{7447 + sysid - 1}"], config_file=zenoh_config)
        if udp is not None:
            try:
                self.link = VehicleLink.udp(sysid, bind=udp)
            except OSError as e:
                if self._own_session:
                    self.session.close()
                raise GcsError(f"--udp {udp[0]}:{udp[1]}: {e.strerror or e}") from None
        else:
            self.link = VehicleLink.zenoh(sysid, session=self.session, fleet=fleet)
        self.statustexts: list = []

    def close(self):
        try:
            self.link.close()
        finally:
            if self._own_session and self.session is not None:
                self.session.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    # ------------------------------------------------------------------ vehicle
    def wait_vehicle(self, timeout: float | None = None):
        t = self.timeout if timeout is None else timeout
        hb = self.link.latest.get("HEARTBEAT")
        if self.lockstep_step is not None and hb is not None:
            # a lockstep holder: the clock stands still while it waits, so no fresh
            # HEARTBEAT comes; the vehicle ticks, it is there (sitl run's [[run.steps]])
            return hb
        try:
            return self.link.wait_heartbeat(t)
        except LinkTimeout:
            raise GcsError(f"no vehicle with system id {self.sysid} (no heartbeat within "
                           f"{t:g} s)") from None

    def command(self, name: str, cmd: int, *params, timeout: float | None = None,
                target_component: int = 1):
        """COMMAND_LONG; raises GcsError with the result (and the vehicle's STATUSTEXT
        reasons) unless it is ACCEPTED."""
        self.wait_vehicle()
        p = list(params) + [0.0] * (7 - len(params))
        t = self.timeout if timeout is None else timeout
        self.link.drain()
        try:
            self.link.send(mavlink.MAVLink_command_long_message(
                self.sysid, target_component, cmd, 0, *p))
            deadline = time.monotonic() + t
            texts = []
            while True:
                m = self.link.recv(("COMMAND_ACK", "STATUSTEXT"),
                                   max(0.01, deadline - time.monotonic()))
                if m.get_type() == "STATUSTEXT":
                    texts.append(m.text)
                    continue
                if m.command == cmd:
                    break
        except LinkTimeout:
            raise GcsError(f"{name}: no acknowledgement from vehicle {self.sysid} within "
                           f"{t:g} s") from None
        if m.result != mavlink.MAV_RESULT_ACCEPTED:
            res = mavlink.enums["MAV_RESULT"][m.result].name if m.result in \
                mavlink.enums["MAV_RESULT"] else str(m.result)
            why = "; ".join(texts[-3:])
            raise GcsError(f"{name}: {res.replace('MAV_RESULT_', 'denied: ').lower()}"
                           + (f" ({why})" if why else ""))
        return m

    def arm(self, arm: bool = True):
        return self.command("arm" if arm else "disarm", mavlink.MAV_CMD_COMPONENT_ARM_DISARM,
                            1.0 if arm else 0.0)

    def takeoff(self, alt: float | None = None):
        if alt is not None and not (math.isfinite(alt) and 0.0 < alt <= 10000.0):
            raise GcsError(f"takeoff: altitude {alt!r} refused (a finite number of metres "
                           "in (0, 10000])")
        if alt is not None:
            self.wait_vehicle()
            try:
                v = self.link.set_param("MIS_TAKEOFF_ALT", float(alt), self.timeout)
            except LinkTimeout:
                raise GcsError("takeoff: MIS_TAKEOFF_ALT not acknowledged") from None
            if abs(v - float(alt)) > 1e-3:
                raise GcsError(f"takeoff: altitude {alt:g} m refused (MIS_TAKEOFF_ALT "
                               f"stays {v:g})")
        return self.command("takeoff", mavlink.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, math.nan,
                            math.nan, math.nan, math.nan)

    def hold(self):
        return self.command("hold", mavlink.MAV_CMD_DO_SET_MODE,
                            mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, PX4.MAIN_AUTO,
                            PX4.AUTO_LOITER)

    def land(self):
        return self.command("land", mavlink.MAV_CMD_NAV_LAND, 0, 0, 0, math.nan, math.nan,
                            math.nan, math.nan)

    def vehicle_status(self, window: float = 0.6) -> dict:
        hb = self.wait_vehicle()
        deadline = time.monotonic() + window
        while time.monotonic() < deadline:
            self.link.pump()
            time.sleep(0.01)
        L = self.link.latest
        d = {"sysid": self.sysid, "mode": mode_name(hb.custom_mode),
             "armed": VehicleLink.armed_of(hb)}
        if "ODOMETRY" in L:
            o = L["ODOMETRY"]
            d["position_ned_m"] = [round(o.x, 3), round(o.y, 3), round(o.z, 3)]
            d["time_s"] = o.time_usec * 1e-6
        if "ATTITUDE" in L:
            a = L["ATTITUDE"]
            d["attitude_rpy_rad"] = [round(a.roll, 4), round(a.pitch, 4), round(a.yaw, 4)]
        if "GIMBAL_DEVICE_ATTITUDE_STATUS" in L:
            from vtrack.companion.commands import pan_tilt_from_status
            p, t, _, _ = pan_tilt_from_status(L["GIMBAL_DEVICE_ATTITUDE_STATUS"])
            d["gimbal_pan_tilt_rad"] = [round(p, 4), round(t, 4)]
        if "SYS_STATUS" in L:
            d["battery_remaining_pct"] = L["SYS_STATUS"].battery_remaining
        if "STATUSTEXT" in L:
            d["last_statustext"] = L["STATUSTEXT"].text
        return d

    # ------------------------------------------------------------------ companion
    def companion(self, cmd: str, args: dict | None = None, blob: bytes | None = None,
                  timeout: float | None = None) -> CompanionReply:
        """A companion command; returns its reply, raises GcsError unless ``ok``."""
        if self.session is None:
            raise GcsError(f"{cmd}: the companion is reached over zenoh (give --connect)")
        try:
            request = CompanionCommand(cmd, args or {}, blob, self.lockstep_step)
        except CommandError as e:
            raise GcsError(str(e)) from None
        t = self.timeout if timeout is None else timeout
        key = keys.key("companion/command", self.sysid, self.fleet)
        deadline = time.monotonic() + t
        while True:
            # a fresh session may not see the companion's queryable yet: then the query
            # ends at once with no reply, and is asked again until the timeout
            left = max(0.05, deadline - time.monotonic())
            t_ask = time.monotonic()
            replies = list(self.session.get(key, payload=request.payload(),
                                            attachment=blob, timeout=left))
            waited = time.monotonic() - t_ask
            for r in replies:
                if r.ok is None:
                    raise GcsError(f"{cmd}: companion error: {r.err.payload.to_string()}")
                try:
                    rep = CompanionReply.from_json(r.ok.payload.to_bytes())
                except CommandError as e:
                    raise GcsError(f"{cmd}: {e}") from None
                if not rep.ok:
                    raise GcsError(f"{cmd}: {rep.reason or 'refused'}")
                return rep
            if time.monotonic() >= deadline or waited > 0.5 * left:
                # it waited: the query may have reached a busy companion, do not repeat it
                raise GcsError(f"{cmd}: no companion answered for vehicle {self.sysid} "
                               f"within {t:g} s")
            time.sleep(0.1)

    def companion_state(self) -> CompanionState | None:
        try:
            return CompanionState.from_dict(
                self.companion("state", timeout=min(self.timeout, 2.0))["state"])
        except (GcsError, KeyError, TypeError):
            return None


def upload_reference_args(image: str, intrinsics: str | None):
    """(args, blob) for ``reference.load``, checked here first: the file exists, is not
    huge, is a PNG or JPEG of the intrinsics' size, and shows the pattern."""
    import cv2

    from vtrack.companion.vision.reference import load_intrinsics
    from vtrack.companion.vision.result import VisionError

    p = Path(image)
    if not p.is_file():
        raise GcsError(f"reference load: {image}: no such file")
    size = p.stat().st_size
    if size == 0 or size > 64 * 2 ** 20:
        raise GcsError(f"reference load: {image}: {size} bytes (expected a PNG or JPEG "
                       "under 64 MiB)")
    blob = p.read_bytes()
    if not (blob[:8] == b"\x89PNG\r\n\x1a\n" or blob[:2] == b"\xff\xd8"):
        raise GcsError(f"reference load: {image}: not a PNG or JPEG file")
    from vtrack.wire import images
    try:  # before anything decodes it: a small file may decode to gigabytes
        images.check(blob, what=image)
    except images.ImageRejected as e:
        raise GcsError(f"reference load: {e}") from None
    if intrinsics is None:
        for cand in (p.with_suffix(".yaml"), p.with_suffix(".yml"), p.with_suffix(".json"),
                     p.parent / "intrinsics.yaml"):
            if cand.is_file():
                intrinsics = str(cand)
                break
        else:
            raise GcsError(f"reference load: no intrinsics for {image} (give --intrinsics "
                           "FILE, an OpenCV calibration YAML/JSON)")
    try:
        _A, _d, (w, h) = load_intrinsics(intrinsics)
    except VisionError as e:
        raise GcsError(f"reference load: {e}") from None
    except (SystemError, cv2.error):  # OpenCV's parser on a garbage file
        raise GcsError(f"reference load: {intrinsics}: not an OpenCV calibration file "
                       "(YAML/JSON)") from None
    img = cv2.imdecode(__import__("numpy").frombuffer(blob, "uint8"), cv2.IMREAD_GRAYSCALE)
    if img is None:
        raise GcsError(f"reference load: {image}: the image cannot be decoded")
    if (img.shape[1], img.shape[0]) != (w, h):
        raise GcsError(f"reference load: {image} is {img.shape[1]}×{img.shape[0]}, its "
                       f"intrinsics say {w}×{h}")
    try:
        text = Path(intrinsics).read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as e:
        raise GcsError(f"reference load: {intrinsics}: unreadable ({type(e).__name__})") \
            from None
    return {"image_name": os.path.basename(image), "intrinsics": text,
            "intrinsics_name": os.path.basename(intrinsics)}, blob
