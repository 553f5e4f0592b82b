"""Zenoh sessions are closed by default: no listener on a non-loopback address unless asked."""

import os
import re

from vtrack.wire.session import open_session


def _listening_addresses_of_this_process():
    """(family, address) of every TCP socket of this process in LISTEN state, from /proc."""
    inodes = set()
    for fd in os.listdir("/proc/self/fd"):
        try:
            m = re.match(r"socket:\[(\d+)\]", os.readlink(f"/proc/self/fd/{fd}"))
        except OSError:
            continue
        if m:
            inodes.add(m.group(1))
    out = []
    for fam in ("tcp", "tcp6"):
        with open(f"/proc/self/net/{fam}") as f:
            next(f)
            for line in f:
                cols = line.split()
                local, state, inode = cols[1], cols[3], cols[9]
                if state == "0A" and inode in inodes:  # 0A = LISTEN
                    out.append((fam, local.split(":")[0]))
    return out


LOOPBACK = {"tcp": {"0100007F"}, "tcp6": {"00000000000000000000000001000000"}}


def test_a_session_with_only_connect_listens_on_loopback_only():
    before = set(_listening_addresses_of_this_process())
    s = open_session(connect=["tcp/127.0.0.1:9"])  # nothing there: still opens
    try:
        mine = [a for a in _listening_addresses_of_this_process() if a not in before]
        assert mine, "a peer session listens somewhere (the ground station reaches it)"
        for fam, addr in mine:
            assert addr in LOOPBACK[fam], f"listening on a non-loopback {fam} address {addr}"
    finally:
        s.close()


def test_an_explicit_listen_endpoint_is_honoured():
    s = open_session(listen=["tcp/127.0.0.1:0"])
    try:
        assert any(addr == "0100007F" for fam, addr in _listening_addresses_of_this_process())
    finally:
        s.close()


def test_shared_memory_is_off_in_a_real_time_process_unless_a_file_turns_it_on(tmp_path):
    """Zenoh's shared-memory transport starts SCHED_FIFO-1 watchdog threads that a
    real-time run starves (vtrack/wire/session.py): off in a SCHED_RR/FIFO process, with
    or without a file that does not mention it; on when a file asks for it, and at normal
    priority (zenoh's default)."""
    import json

    from vtrack.wire.session import make_config

    def shm(c):
        return json.loads(c.get_json("transport/shared_memory/enabled"))

    assert shm(make_config(realtime=True)) is False
    assert shm(make_config(realtime=False)) is True
    plain = tmp_path / "plain.json5"
    plain.write_text('{ mode: "peer" }')
    assert shm(make_config(config_file=str(plain), realtime=True)) is False
    on = tmp_path / "shm.json5"
    on.write_text('{ transport: { shared_memory: { enabled: true } } }')
    assert shm(make_config(config_file=str(on), realtime=True)) is True
