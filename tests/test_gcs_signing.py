"""Issue #15 item 8: MAVLink 2 signing on the ground-station links, and the source-address allow list.

The ground stations are pymavlink on loopback sockets bound to port 0 (tests/test_gcs_helpers.py);
their signing state is pymavlink's own (``MAVLink.signing``), set as ``mavutil.setup_signing`` sets
it, so what the vehicle accepts is what a pymavlink or MAVProxy client sends, and what it sends is
checked by pymavlink's verifier. The expected behaviour is the MAVLink signing spec's
(https://mavlink.io/en/guide/message_signing.html: timestamps per (link id, system, component),
RADIO_STATUS as the unsigned exception) and ArduPilot's GCS_Signing.cpp (SETUP_SIGNING installs the
key).
"""

from __future__ import annotations

import argparse
import hashlib
import logging
import os
import re
import shutil
import signal
import socket
import subprocess
import time

import pytest
from pymavlink import mavutil
from pymavlink.dialects.v20 import common as m2
from test_gcs_helpers import FakeVehicle, GroundStation, exchange, free_udp_port, make_link, of_type

from mavsitl.link import gcs
from mavsitl.link.gcs import Endpoint, GcsLink, GcsOptions, signing_key_from_passphrase, signing_timestamp

KEY = signing_key_from_passphrase("correct horse")
OTHER_KEY = signing_key_from_passphrase("battery staple")
ARM = m2.MAV_CMD_COMPONENT_ARM_DISARM


def sign_with(gs: GroundStation, key: bytes | None, link_id: int = 7) -> None:
    """What ``mavutil.mavfile.setup_signing`` does to the connection's MAVLink object."""
    sg = gs.mav.signing
    sg.secret_key = key
    sg.sign_outgoing = key is not None
    sg.link_id = link_id
    sg.timestamp = max(sg.timestamp, signing_timestamp())


def arm(gs: GroundStation):
    return gs.mav.command_long_encode(1, 1, ARM, 0, 1, 0, 0, 0, 0, 0, 0)


def ack_results(msgs) -> list[int]:
    return [a.result for a in of_type(msgs, "COMMAND_ACK")]


def refused(link: GcsLink, name: str = "gcs") -> dict[str, int]:
    return {k: v for k, v in link.counters()[name].items() if k.startswith("refused_")}


NONE_REFUSED = {"refused_source": 0, "refused_unsigned": 0, "refused_signature": 0, "refused_replay": 0}


@pytest.fixture
def signed_rig():
    """A vehicle requiring KEY, and a ground station that signs with KEY and verifies with it."""
    gs = GroundStation()
    veh = FakeVehicle()
    link = None
    try:
        link = make_link(veh, gs, signing_key=KEY)
        sign_with(gs, KEY)
        yield veh, link, gs
    finally:
        if link is not None:
            link.close()
        gs.close()


# The key ----------------------------------------------------------------------------------------------


def test_a_passphrase_gives_mavproxys_key():
    try:
        from MAVProxy.modules.mavproxy_signing import SigningModule
    except ImportError:
        # MAVProxy/modules/mavproxy_signing.py, SigningModule.passphrase_to_key: hashlib.new('sha256'),
        # h.update(passphrase.encode('ascii')), h.digest().
        def mavproxy_key(p: str) -> bytes:
            return hashlib.sha256(p.encode("ascii")).digest()
    else:
        def mavproxy_key(p: str) -> bytes:
            return SigningModule.passphrase_to_key(None, p)  # uses nothing of its instance

    for p in ("correct horse", "x", "a much longer passphrase with digits 0123456789"):
        assert signing_key_from_passphrase(p) == mavproxy_key(p)
        assert len(signing_key_from_passphrase(p)) == 32
    with pytest.raises(ValueError, match="ASCII"):
        signing_key_from_passphrase("pässword")
    with pytest.raises(ValueError, match="empty"):
        signing_key_from_passphrase("")


def test_key_files_raw_hex_and_refused(tmp_path):
    raw = tmp_path / "raw.key"
    raw.write_bytes(KEY)
    raw.chmod(0o600)
    hexf = tmp_path / "hex.key"
    hexf.write_text(KEY.hex() + "\n")
    hexf.chmod(0o600)
    assert gcs.read_signing_key(str(raw)) == KEY
    assert gcs.read_signing_key(str(hexf)) == KEY
    for name, content, match in (
        ("short", b"abc", "32 key bytes or 64 hex"),
        ("hex16", b"ab" * 16 + b"\n", "16 bytes of hex"),
        ("zero", bytes(32), "all-zero"),
    ):
        f = tmp_path / name
        f.write_bytes(content)
        with pytest.raises(ValueError, match=match):
            gcs.read_signing_key(str(f))
    with pytest.raises(ValueError, match="cannot read"):
        gcs.read_signing_key(str(tmp_path / "missing"))


def test_the_command_line_options(tmp_path):
    p = argparse.ArgumentParser()
    gcs.add_arguments(p)
    opts = gcs.options_from_args(p.parse_args(["--signing-passphrase", "correct horse"]))
    assert opts.signing_key == KEY and opts.allow is None
    assert "correct" not in repr(opts) and KEY.hex() not in repr(opts)
    f = tmp_path / "k"
    f.write_text(KEY.hex())
    f.chmod(0o600)
    opts = gcs.options_from_args(
        p.parse_args(["--signing-key", str(f), "--gcs-allow", "127.0.0.1", "--gcs-allow", "10.0.0.0/8"])
    )
    assert opts.signing_key == KEY and opts.allow == ("127.0.0.1", "10.0.0.0/8")
    with pytest.raises(SystemExit):  # one key source only
        p.parse_args(["--signing-key", str(f), "--signing-passphrase", "x"])
    with pytest.raises(ValueError, match="--gcs-allow 'ten'"):
        gcs.options_from_args(p.parse_args(["--gcs-allow", "ten"]))
    assert gcs.options_from_args(p.parse_args([])).signing_key is None


# Signing ------------------------------------------------------------------------------------------------


def test_signed_commands_are_acked_and_everything_the_vehicle_sends_is_signed(signed_rig):
    veh, link, gs = signed_rig
    got = exchange(link, gs, arm(gs), t_us=1_000_000)
    assert ack_results(got) == [m2.MAV_RESULT_ACCEPTED]
    assert ("arm", False) in veh.calls
    # gs.mav verifies with KEY: an unsigned or wrongly signed frame would be BAD_DATA, not here.
    assert got and all(m.get_signed() for m in got)
    assert {m.get_link_id() for m in got} == {0}  # the link's index
    assert gs.mav.signing.goodsig_count == len(got) and gs.mav.signing.badsig_count == 0
    assert {"HEARTBEAT", "COMMAND_ACK"} <= {m.get_type() for m in got}
    assert refused(link) == NONE_REFUSED
    assert link.counters()["gcs"]["peers"] == 1
    assert link.signing


def test_a_client_without_the_key_cannot_read_the_telemetry(signed_rig):
    veh, link, gs = signed_rig
    eve = m2.MAVLink(None)
    eve.signing.secret_key = OTHER_KEY
    link.service(1_000_000)
    gs.sock.settimeout(2.0)  # the HEARTBEAT to the default remote: loopback delivers it at once
    try:
        data = gs.sock.recv(65536)
    finally:
        gs.sock.setblocking(False)
    with pytest.raises(m2.MAVError, match="Invalid signature"):
        eve.decode(bytearray(data))
    mine = m2.MAVLink(None)
    mine.signing.secret_key = KEY
    assert mine.decode(bytearray(data)).get_type() == "HEARTBEAT"


def test_pymavlinks_setup_signing_interoperates(monkeypatch):
    """A ``mavutil`` connection with ``setup_signing(key)`` (its defaults: sign outgoing, refuse
    unsigned) commands the vehicle and reads its telemetry."""
    # MAVLink 2 from the start: mavutil's switch on the first MAVLink 2 frame builds a new MAVLink
    # object without the signing state (what MAVProxy's --mav20 avoids the same way).
    monkeypatch.setenv("MAVLINK20", "1")
    conn = mavutil.mavlink_connection("udpin:127.0.0.1:0", source_system=255, source_component=190,
                                      dialect="common")
    link = None
    try:
        port = conn.port.getsockname()[1]
        veh = FakeVehicle()
        opts = GcsOptions(endpoints=(Endpoint("gcs", "127.0.0.1", port, "127.0.0.1", 0),), signing_key=KEY)
        link = GcsLink(veh, opts).open()
        conn.setup_signing(KEY)
        t_us = 0
        deadline = time.monotonic() + 5.0
        hb = None
        while hb is None and time.monotonic() < deadline:
            t_us += 1_000_000
            link.service(t_us)
            hb = conn.recv_match(type="HEARTBEAT", blocking=True, timeout=0.2)
        assert hb is not None and hb.get_signed()
        conn.mav.command_long_send(1, 1, ARM, 0, 1, 0, 0, 0, 0, 0, 0)
        ack = None
        while ack is None and time.monotonic() < deadline:
            link.service(t_us)
            ack = conn.recv_match(type="COMMAND_ACK", blocking=True, timeout=0.05)
        assert ack is not None and ack.get_signed()
        assert (ack.command, ack.result) == (ARM, m2.MAV_RESULT_ACCEPTED)
        assert conn.mav.signing.badsig_count == 0 and refused(link) == NONE_REFUSED
    finally:
        if link is not None:
            link.close()
        conn.close()


def test_unsigned_messages_are_refused_counted_and_logged_once(signed_rig, caplog):
    veh, link, gs = signed_rig
    sign_with(gs, None)
    with caplog.at_level(logging.WARNING, logger="mavsitl.gcs"):
        got = []
        for _ in range(5):
            got += exchange(link, gs, arm(gs), t_us=1_000_000)
    assert ack_results(got) == []
    assert veh.calls == []
    assert refused(link) == {**NONE_REFUSED, "refused_unsigned": 5}
    assert link.counters()["gcs"]["received"] == 0 and link.counters()["gcs"]["bad"] == 0
    lines = [r.getMessage() for r in caplog.records if "unsigned" in r.getMessage()]
    assert len(lines) == 1, lines
    assert "unsigned COMMAND_LONG refused" in lines[0] and "system 255 component 190" in lines[0]
    # A peer refused is no telemetry peer either.
    assert link.counters()["gcs"]["peers"] == 0


def test_mavlink1_frames_are_refused_as_unsigned(signed_rig):
    veh, link, gs = signed_rig
    v1 = m2.MAVLink(None, srcSystem=255, srcComponent=190)
    v1.WIRE_PROTOCOL_VERSION = "1.0"
    gs.send_raw(arm(gs).pack(v1, force_mavlink1=True))
    got = exchange(link, gs, t_us=1_000_000)
    assert ack_results(got) == [] and veh.calls == []
    assert refused(link)["refused_unsigned"] == 1


def test_unsigned_radio_status_is_accepted_as_the_spec_allows(signed_rig):
    veh, link, gs = signed_rig
    sign_with(gs, None)
    exchange(link, gs, gs.mav.radio_status_encode(200, 180, 90, 50, 40, 0, 0), t_us=1_000_000)
    c = link.counters()["gcs"]
    assert c["received"] == 1 and refused(link) == NONE_REFUSED
    assert c["peers"] == 0  # an unsigned RADIO_STATUS proves nothing about its sender


def test_a_wrong_key_is_refused(signed_rig):
    veh, link, gs = signed_rig
    sign_with(gs, OTHER_KEY)
    got = exchange(link, gs, arm(gs), t_us=1_000_000)
    assert ack_results(got) == [] and veh.calls == []
    assert refused(link) == {**NONE_REFUSED, "refused_signature": 1}


def test_a_replayed_frame_is_refused_on_its_link_and_on_another():
    gs = GroundStation()
    veh = FakeVehicle()
    link = None
    try:
        eps = (Endpoint("gcs", "127.0.0.1", gs.port, "127.0.0.1", 0),
               Endpoint("api", "127.0.0.1", gs.port, "127.0.0.1", 0))
        link = GcsLink(veh, GcsOptions(endpoints=eps, signing_key=KEY)).open()
        sign_with(gs, KEY)
        gcs_addr, api_addr = link.local_addresses["gcs"], link.local_addresses["api"]
        frame = arm(gs).pack(gs.mav)
        gs.vehicle_addr = gcs_addr
        gs.send_raw(frame)
        assert ack_results(exchange(link, gs, t_us=1_000_000)) == [m2.MAV_RESULT_ACCEPTED]
        gs.send_raw(frame)  # the same bytes again: what a recorder of the link could send
        assert ack_results(exchange(link, gs, t_us=1_000_000)) == []
        assert refused(link, "gcs") == {**NONE_REFUSED, "refused_replay": 1}
        gs.vehicle_addr = api_addr
        gs.send_raw(frame)
        assert ack_results(exchange(link, gs, t_us=1_000_000)) == []
        assert refused(link, "api") == {**NONE_REFUSED, "refused_replay": 1}
        assert veh.calls == [("arm", False)]
        # The next frame of the stream, timestamp newer, is taken.
        gs.vehicle_addr = gcs_addr
        disarm = gs.mav.command_long_encode(1, 1, ARM, 0, 0, 0, 0, 0, 0, 0, 0)
        got = exchange(link, gs, disarm, t_us=1_000_000)
        assert ack_results(got) == [m2.MAV_RESULT_ACCEPTED]
    finally:
        if link is not None:
            link.close()
        gs.close()


def test_a_forged_frame_with_a_late_timestamp_does_not_lock_the_stream_out(signed_rig):
    """pymavlink stores a stream's timestamp before comparing the signature; the link undoes that, or a
    forger could make every genuine frame of the stream a 'replay'."""
    veh, link, gs = signed_rig
    forger = m2.MAVLink(None, srcSystem=255, srcComponent=190)
    forger.signing.secret_key = OTHER_KEY
    forger.signing.sign_outgoing = True
    forger.signing.link_id = gs.mav.signing.link_id
    forger.signing.timestamp = 2**48 - 2
    gs.send_raw(arm(gs).pack(forger))
    assert ack_results(exchange(link, gs, t_us=1_000_000)) == []
    assert refused(link) == {**NONE_REFUSED, "refused_signature": 1}
    assert ack_results(exchange(link, gs, arm(gs), t_us=1_000_000)) == [m2.MAV_RESULT_ACCEPTED]


def test_setup_signing_from_a_signed_peer_rotates_the_key(signed_rig):
    veh, link, gs = signed_rig
    new_ts = signing_timestamp() + 1000
    exchange(link, gs, gs.mav.setup_signing_encode(1, 1, list(OTHER_KEY), new_ts), t_us=1_000_000)
    assert all(ln.signing.secret_key == OTHER_KEY for ln in link._links)
    # The old key is refused now, the new one taken, and the vehicle signs with the new one.
    assert ack_results(exchange(link, gs, arm(gs), t_us=1_000_000)) == []
    assert refused(link)["refused_signature"] == 1
    sign_with(gs, OTHER_KEY)
    got = exchange(link, gs, arm(gs), t_us=2_000_000)
    assert ack_results(got) == [m2.MAV_RESULT_ACCEPTED]
    assert got and all(m.get_signed() for m in got)
    # All zeros with timestamp 0: signing off (SETUP_SIGNING's definition; MAVProxy 'signing remove').
    exchange(link, gs, gs.mav.setup_signing_encode(1, 1, [0] * 32, 0), t_us=2_000_000)
    assert not link.signing
    sign_with(gs, None)
    got = exchange(link, gs, arm(gs), t_us=3_000_000)
    assert ack_results(got) == [m2.MAV_RESULT_ACCEPTED] and not any(m.get_signed() for m in got)


def test_setup_signing_unsigned_is_refused_with_or_without_a_key(signed_rig, caplog):
    veh, link, gs = signed_rig
    sign_with(gs, None)
    exchange(link, gs, gs.mav.setup_signing_encode(1, 1, list(OTHER_KEY), 0), t_us=1_000_000)
    assert all(ln.signing.secret_key == KEY for ln in link._links)
    assert refused(link)["refused_unsigned"] == 1
    # A link without a key takes no key from a peer either (PX4: over USB only, which SITL lacks).
    gs2 = GroundStation()
    link2 = None
    try:
        link2 = make_link(FakeVehicle(), gs2)
        with caplog.at_level(logging.WARNING, logger="mavsitl.gcs"):
            exchange(link2, gs2, gs2.mav.setup_signing_encode(1, 1, list(OTHER_KEY), 0), t_us=1_000_000)
        assert not link2.signing
        assert any("unsigned SETUP_SIGNING" in r.getMessage() for r in caplog.records)
    finally:
        if link2 is not None:
            link2.close()
        gs2.close()


def test_the_vehicles_timestamp_follows_the_wall_clock(signed_rig):
    veh, link, gs = signed_rig
    before = signing_timestamp()
    link.service(1_000_000)
    assert all(ln.signing.timestamp >= before for ln in link._links)


# The allow list ---------------------------------------------------------------------------------------


def test_a_source_not_on_the_allow_list_is_dropped():
    gs = GroundStation()
    other = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    link = None
    try:
        try:
            other.bind(("127.0.0.2", 0))
        except OSError as exc:
            pytest.skip(f"127.0.0.2 is not usable here: {exc}")
        link = make_link(FakeVehicle(), gs, allow=("127.0.0.1",))
        other.sendto(arm(gs).pack(gs.mav), gs.vehicle_addr)
        assert exchange(link, gs, t_us=1_000_000) and link.counters()["gcs"]["received"] == 0
        assert refused(link) == {**NONE_REFUSED, "refused_source": 1}
        assert link.counters()["gcs"]["peers"] == 0
        assert ack_results(exchange(link, gs, arm(gs), t_us=1_000_000)) == [m2.MAV_RESULT_ACCEPTED]
    finally:
        if link is not None:
            link.close()
        other.close()
        gs.close()


def test_the_default_allows_loopback_and_the_named_remote_only():
    eps = (Endpoint("gcs", "127.0.0.1", 14550), Endpoint("lan", "192.168.7.9", 14550),
           Endpoint("named", "gcs.example", 14550))
    link = GcsLink(FakeVehicle(), GcsOptions(endpoints=eps))
    assert [link._allowed(a) for a in ("127.0.0.1", "127.0.0.2", "::1", "192.168.7.9", "192.168.7.8",
                                       "10.0.0.1")] == [True, True, True, True, False, False]
    link = GcsLink(FakeVehicle(), GcsOptions(endpoints=eps, allow=("10.0.0.0/8",)))
    assert [link._allowed(a) for a in ("127.0.0.1", "10.2.3.4")] == [False, True]


# MAVProxy end to end -----------------------------------------------------------------------------------


def _mavproxy() -> str | None:
    import sys

    here = os.path.join(os.path.dirname(sys.executable), "mavproxy.py")
    return here if os.path.exists(here) else shutil.which("mavproxy.py")


@pytest.mark.skipif(_mavproxy() is None, reason="MAVProxy is not installed")
@pytest.mark.parametrize("mavproxy_passphrase", ["sesame", None, "wrong"])
def test_mavproxy_signing_key_downloads_the_parameters(tmp_path, mavproxy_passphrase):
    """MAVProxy's ``signing key PASSPHRASE`` against the vehicle's key SHA-256(PASSPHRASE): MAVProxy's
    PARAM_REQUEST_LIST gets through and it receives every PARAM_VALUE, which it verifies with the key
    (with one set, it refuses anything unsigned or signed otherwise). Without the key, or with
    another, nothing it sends is taken."""
    port = free_udp_port()
    veh = FakeVehicle()
    n_params = len(veh.params.names()) if hasattr(veh.params, "names") else None
    opts = GcsOptions(endpoints=(Endpoint("gcs", "127.0.0.1", port, "127.0.0.1", 0),),
                      signing_key=signing_key_from_passphrase("sesame"))
    link = GcsLink(veh, opts).open()
    out = tmp_path / "mavproxy.out"
    # --cmd is split on spaces by MAVProxy itself: a passphrase with none survives it.
    cmd = f"signing key {mavproxy_passphrase}" if mavproxy_passphrase else "status"
    proc = None
    try:
        with open(out, "wb") as f:
            proc = subprocess.Popen(
                [_mavproxy(), f"--master=udpin:127.0.0.1:{port}", "--non-interactive", "--mav20",
                 f"--state-basedir={tmp_path}", "--cmd", cmd],
                stdin=subprocess.DEVNULL, stdout=f, stderr=subprocess.STDOUT, cwd=tmp_path,
                env={**os.environ, "HOME": str(tmp_path)},  # no ~/.mavproxy of the user's
                start_new_session=True,
            )
        t_us = 0
        wait_s = 30.0 if mavproxy_passphrase == "sesame" else 6.0  # the refused cases run out the wait
        deadline = time.monotonic() + wait_s
        done = None
        while time.monotonic() < deadline and proc.poll() is None:
            t_us += 50_000
            link.service(t_us)
            done = re.search(r"Received (\d+) parameters", out.read_text(errors="replace"))
            if done:
                break
            time.sleep(0.05)
        c = link.counters()["gcs"]
        if mavproxy_passphrase == "sesame":
            assert done, out.read_text(errors="replace")[-2000:]
            if n_params is not None:
                assert int(done.group(1)) == n_params
            assert {k: v for k, v in c.items() if k.startswith("refused_")} == NONE_REFUSED
            assert c["received"] > 0 and c["peers"] == 1
        else:
            assert done is None
            assert c["received"] == 0 and c["peers"] == 0, c
            why = "refused_unsigned" if mavproxy_passphrase is None else "refused_signature"
            assert c[why] > 0, c
    finally:
        link.close()
        if proc is not None and proc.poll() is None:
            os.killpg(proc.pid, signal.SIGTERM)  # its own session: MAVProxy and any child it started
            try:
                proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                os.killpg(proc.pid, signal.SIGKILL)
                proc.wait(timeout=10)
