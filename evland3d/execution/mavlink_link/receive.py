"""The receiving half of :class:`~evland3d.execution.mavlink_link.MavlinkLink`: decoding and filtering
what arrives, the telemetry handlers, and the autopilot-boot-time -> caller-clock mapping."""

from __future__ import annotations

import logging
import math
from bisect import bisect_left
from collections import deque

import numpy as np
from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from evland3d.execution.mavlink_link.connection import library_output_to_debug
from evland3d.execution.mavlink_link.telemetry import Ack, Attitude, LocalPosition, RangeReading, command_name
from evland3d.geometry.frames import wrap_pi

logger = logging.getLogger(__name__)
#: arrivals a telemetry stream's rate is measured over (``MavlinkLink.telemetry_rate_hz``)
TELEMETRY_RATE_SAMPLES = 8

_REBOOT_JUMP_S = 1.0  # time_boot_ms going back by more than this = the autopilot rebooted
_CLOCK_WINDOW_S = 5.0  # window of the boot-time -> local-clock offset estimate
_MAX_MESSAGES_PER_POLL = 2000
#: the commands the link sends (their ACKs are logged each under its own rate limit; others share one)
_OWN_COMMANDS = frozenset(
    {
        mavlink2.MAV_CMD_DO_SET_MODE,
        mavlink2.MAVLINK_MSG_ID_SET_MODE,
        mavlink2.MAV_CMD_COMPONENT_ARM_DISARM,
        mavlink2.MAV_CMD_SET_MESSAGE_INTERVAL,
    }
)


def _statustext(msg) -> str:
    """A STATUSTEXT's text as it came (``_warn`` shows its control characters escaped)."""
    text = msg.text if isinstance(msg.text, str) else bytes(msg.text).decode("ascii", "replace")
    return text.rstrip("\x00")


class TelemetryReceiver:
    """Receive methods of :class:`~evland3d.execution.mavlink_link.MavlinkLink` (a mixin: they use the
    link's connection, ids, ``stats`` and telemetry state). ``_handle`` dispatches a message to
    ``_on_<message name>``; HEARTBEAT's handler is the link's own (it decides the dialect)."""

    def _receive(self):
        """Yield the decoded messages pending on the connection (bounded per call)."""
        conn = self._conn
        n = 0
        while n < _MAX_MESSAGES_PER_POLL:
            try:
                if self._datagrams:
                    with library_output_to_debug():
                        data = conn.recv()
                    if not data:
                        return
                    msgs = self._parse_datagram(data)
                else:
                    with library_output_to_debug():
                        m = conn.recv_msg()
                    if m is None:
                        return
                    msgs = [m]
            except Exception as exc:  # noqa: BLE001 - a dead port must not kill the control loop
                self.stats["rx_errors"] += 1
                self._warn("receive error", "MAVLink receive error on %s: %s", self.url, exc)
                return
            for m in msgs:
                n += 1
                yield m

    def _parse_datagram(self, data: bytes) -> list:
        """Parse one UDP datagram on its own, so a truncated frame cannot swallow the next datagram."""
        mav = self._conn.mav
        mav.buf = bytearray()
        mav.buf_index = 0
        mav.expected_length = mavlink2.HEADER_LEN_V1 + 2
        out = []
        try:
            m = mav.parse_char(data)
            while m is not None:
                out.append(m)
                m = mav.parse_char(b"")
        except Exception:  # noqa: BLE001 - robust parsing should not raise; be sure
            out.append(mavlink2.MAVLink_bad_data(bytearray(data), "unparseable"))
        if mav.buf_len() > 0:
            out.append(mavlink2.MAVLink_bad_data(mav.buf[mav.buf_index :], "truncated frame"))
        mav.buf = bytearray()
        mav.buf_index = 0
        mav.expected_length = mavlink2.HEADER_LEN_V1 + 2
        return out

    def _handle(self, msg, now_s: float) -> int:
        kind = msg.get_type()
        if kind == "BAD_DATA":
            self.stats["bad"] += 1
            if "signature" in str(getattr(msg, "reason", "")).lower():
                self.stats["bad_signature"] += 1
                self._warn("bad signature", "MAVLink: rejected a message with a missing or bad signature")
            return 0
        if kind.startswith("UNKNOWN") or msg.get_msgId() < 0:
            self.stats["unknown"] += 1
            return 0
        src_system, src_component = msg.get_srcSystem(), msg.get_srcComponent()
        if src_system != self.target_system:
            self.stats["foreign"] += 1
            return 0
        if src_component != self.target_component:
            self.stats["other_component"] += 1
            if kind == "STATUSTEXT":
                text = _statustext(msg)
                self._warn(
                    "other statustext", "MAVLink %d/%d: %s", src_system, src_component, text, level=logging.DEBUG
                )
            return 0
        try:
            handler = getattr(self, "_on_" + kind.lower(), None)
            if handler is not None and handler(msg, now_s) is False:
                return 0  # counted by the handler, not taken
        except Exception as exc:  # noqa: BLE001 - a malformed field must not kill the control loop
            self.stats["bad"] += 1
            if "handler error" not in self._warned:  # the first one's traceback, for a bug report (-vv)
                logger.debug("MAVLink: error handling %s", kind, exc_info=True)
            self._warn("handler error", "MAVLink: error handling %s: %s", kind, exc, level=logging.ERROR)
            return 0
        self.stats["rx"] += 1
        return 1

    def _local_time(self, time_boot_ms: int, now_s: float) -> float:
        """Autopilot boot time -> caller's clock: ``boot + min(rx - boot)`` over a sliding window.

        The minimum over recent messages is the least-delayed arrival, so the mapping does not carry
        the jitter of when ``poll`` happened to run.
        """
        boot_s = float(time_boot_ms) * 1e-3
        if self._last_boot_s is not None and boot_s < self._last_boot_s - _REBOOT_JUMP_S:
            self._warn(
                "boot time back",
                "autopilot time_boot_ms went back %.1f s: reboot? attitude history cleared",
                self._last_boot_s - boot_s,
            )
            self._offsets.clear()
            self._attitudes.clear()
        self._last_boot_s = boot_s
        cand = now_s - boot_s
        while self._offsets and self._offsets[-1][1] >= cand:
            self._offsets.pop()
        self._offsets.append((now_s, cand))
        while self._offsets[0][0] < now_s - _CLOCK_WINDOW_S:
            self._offsets.popleft()
        return boot_s + self._offsets[0][1]

    def _note_telemetry(self, name: str, now_s: float) -> None:
        """A telemetry message ``name`` arrived at ``now_s`` (link clock): its last arrivals, for its rate."""
        self._telemetry_arrivals.setdefault(name, deque(maxlen=TELEMETRY_RATE_SAMPLES)).append(now_s)

    def _on_attitude(self, msg, now_s: float) -> None:
        t = self._local_time(msg.time_boot_ms, now_s)
        a = Attitude(t, float(msg.roll), float(msg.pitch), float(msg.yaw))
        if not all(math.isfinite(v) for v in (a.roll_rad, a.pitch_rad, a.yaw_rad)):
            return
        self.attitude = a
        self._note_telemetry("ATTITUDE", now_s)
        if self._attitudes and t <= self._attitudes[-1].time_s:
            return  # out of order (UDP): keep the buffer sorted
        self._attitudes.append(a)
        while self._attitudes and self._attitudes[0].time_s < t - self.attitude_buffer_s:
            self._attitudes.popleft()

    def _on_local_position_ned(self, msg, now_s: float) -> None:
        t = self._local_time(msg.time_boot_ms, now_s)
        self.local_position = LocalPosition(
            t, np.array([msg.x, msg.y, msg.z], dtype=np.float64), np.array([msg.vx, msg.vy, msg.vz], dtype=np.float64)
        )
        self._note_telemetry("LOCAL_POSITION_NED", now_s)

    def _on_distance_sensor(self, msg, now_s: float) -> None:
        if msg.orientation != mavlink2.MAV_SENSOR_ROTATION_PITCH_270:
            return
        t = self._local_time(msg.time_boot_ms, now_s)
        cur, lo, hi = int(msg.current_distance), int(msg.min_distance), int(msg.max_distance)
        quality = int(getattr(msg, "signal_quality", 0) or 0)
        valid = lo <= cur <= hi and quality != 1  # MAVLink: signal_quality 1 = invalid signal
        self.rangefinder = RangeReading(t, cur / 100.0 if valid else None)

    def _on_command_ack(self, msg, now_s: float) -> None:
        ts = getattr(msg, "target_system", 0) or 0
        tc = getattr(msg, "target_component", 0) or 0
        if ts not in (0, self.system_id) or tc not in (0, self.component_id):
            return  # an ACK for another client
        ack = Ack(now_s, int(msg.command), int(msg.result))
        self.acks[ack.command] = ack
        ok = ack.accepted or ack.result == mavlink2.MAV_RESULT_IN_PROGRESS
        of = command_name(ack.command) if ack.command in _OWN_COMMANDS else "another command"
        self._warn(
            ("ACK " if ok else "ACK refusal ") + of,
            "autopilot ACK %s: %s",
            command_name(ack.command),
            ack.result_name,
            level=logging.INFO if ok else logging.WARNING,
        )

    def _on_statustext(self, msg, now_s: float) -> None:
        text = _statustext(msg)
        sev = int(msg.severity)
        self.statustexts.append((now_s, sev, text))
        level = (
            logging.ERROR
            if sev <= mavlink2.MAV_SEVERITY_ERROR
            else logging.WARNING
            if sev <= mavlink2.MAV_SEVERITY_WARNING
            else logging.INFO
        )
        self._warn("statustext " + logging.getLevelName(level), "autopilot: %s", text, level=level)

    def attitude_at(self, t_s: float, max_extrapolation_s: float = 0.1) -> Attitude | None:
        """ATTITUDE at time ``t_s`` (caller's clock, e.g. an image timestamp), interpolated linearly
        between the two samples around it (yaw along the shorter arc).

        Past the newest sample by at most ``max_extrapolation_s`` the newest is held; before the
        oldest kept sample (``attitude_buffer_s``) or further ahead: None.
        """
        buf = self._attitudes
        if not buf or not math.isfinite(t_s):
            return None
        last = buf[-1]
        if t_s >= last.time_s:
            if t_s - last.time_s <= max_extrapolation_s:
                return Attitude(float(t_s), last.roll_rad, last.pitch_rad, last.yaw_rad)
            return None
        times = [a.time_s for a in buf]
        i = bisect_left(times, t_s)
        if i == 0:
            if t_s < times[0]:
                return None
            a = buf[0]
            return Attitude(float(t_s), a.roll_rad, a.pitch_rad, a.yaw_rad)
        a0, a1 = buf[i - 1], buf[i]
        f = (t_s - a0.time_s) / (a1.time_s - a0.time_s)
        return Attitude(
            float(t_s),
            a0.roll_rad + f * (a1.roll_rad - a0.roll_rad),
            a0.pitch_rad + f * (a1.pitch_rad - a0.pitch_rad),
            wrap_pi(a0.yaw_rad + f * wrap_pi(a1.yaw_rad - a0.yaw_rad)),
        )
