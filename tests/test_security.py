"""Security of the link and of the inputs: loopback by default, only the given peer, signing, no code
from data (pickle, eval, exec, unsafe YAML)."""

from __future__ import annotations

import ast
import socket
import time
from pathlib import Path

import pytest
from pymavlink.dialects.v20 import ardupilotmega as M
from test_fuzz_readers import TUM
from test_mavlink_link import KEY, ap_heartbeat, encoder, pack

from evland3d.config import SimVehicleConfig, load_config
from evland3d.execution.mavlink_link import LinkError, MavlinkLink
from evland3d.io.registry import open_source
from evland3d.onboard import run_onboard
from evland3d.sim.autopilot import SimAutopilot, UdpAutopilotServer
from evland3d.sim.vehicle import Vehicle

ROOT = Path(__file__).resolve().parents[1]


# --------------------------------------------------------------------------- #
# no code from data
# --------------------------------------------------------------------------- #

UNSAFE_MODULES = {"pickle", "cPickle", "_pickle", "marshal", "shelve", "dill", "cloudpickle", "joblib"}


def unsafe_calls(source: str, filename: str = "<src>") -> list[str]:
    """Places in ``source`` that can turn data into code: pickle-like imports, eval/exec/__import__,
    yaml.load without a safe Loader, yaml.unsafe_load / full_load, np.load(allow_pickle=True),
    subprocess calls with shell=True."""
    found = []
    for node in ast.walk(ast.parse(source, filename)):
        where = f"{filename}:{getattr(node, 'lineno', '?')}"
        if isinstance(node, ast.Import):
            found += [f"{where}: import {a.name}" for a in node.names if a.name.split(".")[0] in UNSAFE_MODULES]
        elif isinstance(node, ast.ImportFrom) and (node.module or "").split(".")[0] in UNSAFE_MODULES:
            found.append(f"{where}: from {node.module} import")
        elif isinstance(node, ast.Call):
            f = node.func
            name = f.id if isinstance(f, ast.Name) else f.attr if isinstance(f, ast.Attribute) else ""
            owner = f.value.id if isinstance(f, ast.Attribute) and isinstance(f.value, ast.Name) else ""
            kw = {k.arg: k.value for k in node.keywords}
            if isinstance(f, ast.Name) and name in ("eval", "exec", "__import__", "compile"):
                found.append(f"{where}: {name}()")
            elif owner == "yaml" and name in ("unsafe_load", "full_load", "load_all", "unsafe_load_all"):
                found.append(f"{where}: yaml.{name}()")
            elif owner == "yaml" and name == "load":
                loader = kw.get("Loader") or (node.args[1] if len(node.args) > 1 else None)
                if not (isinstance(loader, ast.Attribute) and loader.attr in ("SafeLoader", "CSafeLoader")):
                    found.append(f"{where}: yaml.load() without SafeLoader")
            elif name == "load" and owner in ("np", "numpy"):
                v = kw.get("allow_pickle")
                if v is not None and not (isinstance(v, ast.Constant) and v.value is False):
                    found.append(f"{where}: np.load(allow_pickle=...)")
            elif "shell" in kw and not (isinstance(kw["shell"], ast.Constant) and kw["shell"].value is False):
                found.append(f"{where}: {name}(shell=...)")
    return found


def test_the_scanner_finds_what_it_looks_for():
    bad = (
        "import pickle\nfrom marshal import loads\nx = eval(s)\nexec(code)\nyaml.load(t)\n"
        "yaml.load(t, Loader=yaml.Loader)\nyaml.unsafe_load(t)\nnp.load(f, allow_pickle=True)\n"
        "subprocess.run(c, shell=True)\n"
    )
    assert len(unsafe_calls(bad)) == 9
    ok = "yaml.safe_load(t)\nyaml.load(t, Loader=yaml.SafeLoader)\nnp.load(f)\nmodel.eval()\njson.loads(t)\n"
    assert unsafe_calls(ok) == []


@pytest.mark.slow
def test_no_pickle_eval_exec_or_unsafe_yaml_in_the_package_and_scripts():
    files = sorted((ROOT / "evland3d").rglob("*.py")) + sorted((ROOT / "scripts").glob("*.py"))
    assert len(files) > 30
    found = [hit for f in files for hit in unsafe_calls(f.read_text(), str(f.relative_to(ROOT)))]
    assert found == []


# --------------------------------------------------------------------------- #
# loopback by default, only the given peer
# --------------------------------------------------------------------------- #


def test_sim_autopilot_server_binds_loopback_and_refuses_anything_else():
    ap = SimAutopilot(Vehicle(SimVehicleConfig(), [0.0, 0.0, 0.0]))
    with UdpAutopilotServer(ap) as server:
        assert server._sock.getsockname()[0] == "127.0.0.1"
    for bind in ("0.0.0.0", "", "192.168.1.10", "::"):
        with pytest.raises(ValueError, match="loopback"):
            UdpAutopilotServer(ap, bind=bind)


@pytest.mark.parametrize(
    "url", ["udpin:0.0.0.0:14550", "udpin::14550", "udp:0.0.0.0:14550", "tcpin:0.0.0.0:5760", "udpin:[::]:14550"]
)
def test_link_refuses_to_listen_on_all_interfaces_by_default(url):
    with pytest.raises(LinkError, match="all interfaces"):
        MavlinkLink(url)


def test_link_udpout_end_is_bound_to_loopback_not_all_interfaces():
    """pymavlink binds a udpout socket to 0.0.0.0 on its first send; the link binds it to the address the
    route leaves from, so with a loopback autopilot nothing outside the machine can reach it."""
    link = MavlinkLink("udpout:127.0.0.1:9")
    try:
        assert link._conn.port.getsockname()[0] == "127.0.0.1"
        link.poll(0.0)  # the first send
        assert link._conn.port.getsockname()[0] == "127.0.0.1"
    finally:
        link.close()


def _tum_folder(root: Path) -> Path:
    for name, data in TUM.items():
        (root / name).parent.mkdir(parents=True, exist_ok=True)
        (root / name).write_bytes(data)
    return root


def test_onboard_talks_only_to_the_url_it_was_given(tmp_path, monkeypatch):
    """Every datagram, connect and bind of every socket the onboard run opens (the server's aside):
    sent to the --mavlink address only, bound to loopback only."""
    from evland3d.cli import main

    ap = SimAutopilot(Vehicle(SimVehicleConfig(), [0.0, 0.0, 4.0]))
    server = UdpAutopilotServer(ap).start(step_hz=50)
    calls = []
    real = {n: getattr(socket.socket, n) for n in ("sendto", "connect", "bind", "send")}

    def spy(name):
        def f(self, *args):
            if self is not server._sock:
                addr = args[-1] if name == "sendto" else args[0] if name in ("connect", "bind") else self.getpeername()
                calls.append((name, tuple(addr)[:2]))
            return real[name](self, *args)

        return f

    for n in real:
        monkeypatch.setattr(socket.socket, n, spy(n))
    try:
        src = _tum_folder(tmp_path / "rec")
        assert (
            main(
                [
                    "onboard",
                    "--source",
                    str(src),
                    "--mavlink",
                    f"udpout:127.0.0.1:{server.port}",
                    "--log",
                    str(tmp_path / "l.jsonl"),
                    "--bench-replay",  # a recording commanding a (simulated) vehicle
                ]
            )
            == 0
        )
    finally:
        monkeypatch.undo()
        server.close()
    sent = {a for n, a in calls if n in ("sendto", "send")}
    assert sent == {("127.0.0.1", server.port)}  # heartbeats at least, only there
    assert all(a[0] == "127.0.0.1" for n, a in calls if n in ("bind", "connect"))


# --------------------------------------------------------------------------- #
# signing
# --------------------------------------------------------------------------- #


def test_signed_link_ignores_unsigned_and_wrongly_signed_commands_and_telemetry(tmp_path):
    """A peer that is not the keyed autopilot cannot change anything the companion acts on: mode, link
    state, attitude, position, range, ACKs, status texts; nor can COMMAND_LONG / SET_MODE aimed at the
    companion get past the signature check. A correctly signed message is the positive control."""
    from pymavlink import mavutil

    keyfile = tmp_path / "k.key"
    keyfile.write_bytes(KEY)
    peer = mavutil.mavlink_connection("udpin:127.0.0.1:0", source_system=1, source_component=1)
    peer.setup_signing(KEY, sign_outgoing=True, link_id=1)
    link = MavlinkLink(f"udpout:127.0.0.1:{peer.port.getsockname()[1]}", signing_key_file=keyfile)
    attacker = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)

    def pump(now, key, before):
        for _ in range(300):
            link.poll(now)
            if link.stats[key] > before:
                return True
            time.sleep(0.002)
        return False

    try:
        link.poll(0.0)
        assert peer.recv_match(type="HEARTBEAT", blocking=True, timeout=2) is not None
        n = link.stats["rx"]
        peer.mav.send(ap_heartbeat(M.COPTER_MODE_GUIDED))
        assert pump(0.1, "rx", n) and link.mode == "GUIDED"
        dest = ("127.0.0.1", link.local_port)
        state = lambda: (
            link.mode,
            link.last_heartbeat_s,
            link.attitude,
            link.local_position,  # noqa: E731
            link.rangefinder,
            dict(link.acks),
            len(link.statustexts),
        )
        before = state()
        messages = [
            M.MAVLink_command_long_message(1, 191, M.MAV_CMD_DO_SET_MODE, 0, 1, 9, 0, 0, 0, 0, 0),
            M.MAVLink_set_mode_message(1, M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, M.COPTER_MODE_LAND),
            M.MAVLink_command_ack_message(M.MAV_CMD_DO_SET_MODE, M.MAV_RESULT_ACCEPTED, 0, 0, 1, 191),
            ap_heartbeat(M.COPTER_MODE_LAND),
            M.MAVLink_attitude_message(1000, 1.0, -1.0, 2.0, 0, 0, 0),
            M.MAVLink_local_position_ned_message(1000, 100.0, 0, -50.0, 0, 0, 0),
            M.MAVLink_distance_sensor_message(1000, 20, 4000, 150, 0, 0, M.MAV_SENSOR_ROTATION_PITCH_270, 0),
            M.MAVLink_statustext_message(M.MAV_SEVERITY_CRITICAL, b"spoofed"),
        ]
        t = 0.2
        for msg in messages:
            for enc in (encoder(), encoder(key=bytes(range(3, 35)), link_id=1)):  # unsigned, wrong key
                n_bad = link.stats["bad_signature"]
                attacker.sendto(pack(enc, msg), dest)
                assert pump(t, "bad_signature", n_bad), msg.get_type()
                t += 0.01
        assert state() == before  # nothing changed
        # positive control: the same attitude, signed with the key, is taken
        n = link.stats["rx"]
        attacker.sendto(pack(encoder(key=KEY, link_id=5), messages[4]), dest)
        assert pump(t, "rx", n) and link.attitude is not None and link.attitude.roll_rad == pytest.approx(1.0)
    finally:
        attacker.close()
        link.close()
        peer.close()


@pytest.mark.slow
def test_onboard_on_a_signed_link_sends_nothing_to_an_unsigned_autopilot(tmp_path):
    keyfile = tmp_path / "k.key"
    keyfile.write_bytes(KEY)
    ap = SimAutopilot(Vehicle(SimVehicleConfig(), [0.0, 0.0, 4.0]))
    received = []
    real_handle = ap.handle
    ap.handle = lambda msg, now: (received.append(msg.get_type()), real_handle(msg, now))
    with UdpAutopilotServer(ap).start(step_hz=50) as server:
        link = MavlinkLink(f"udpout:127.0.0.1:{server.port}", signing_key_file=keyfile)
        try:
            t0 = time.monotonic()
            while time.monotonic() - t0 < 1.5:
                link.poll(time.monotonic())
                time.sleep(0.02)
            s = run_onboard(load_config(), open_source(str(_tum_folder(tmp_path / "rec"))), link, tmp_path / "l.jsonl")
        finally:
            link.close()
    # its HEARTBEAT and EXTENDED_SYS_STATE (it streams nothing else unasked; nothing is asked of an autopilot
    # whose HEARTBEAT the link refused)
    assert link.stats["bad_signature"] >= 3 and link.stats["rx"] == 0 and not link.in_guided
    assert s["sent"] == 0 and "SET_POSITION_TARGET_LOCAL_NED" not in received
    assert "HEARTBEAT" in received  # it did reach the autopilot
