"""Garbage and forgeries at the plant's port: 10,000 random and mutated datagrams, unsigned and wrongly signed
commands with a signing key set. Real subprocess, pymavlink client."""
from __future__ import annotations

import math
import os
import random
import time

from plant_harness import OFFBOARD, M, PlantProcess, command, drain, heartbeat, rates, wait_for

N_FUZZ = 10_000
SYNC_EVERY = 200


def fuzz_datagrams(rng: random.Random, n: int):
    """The mutation kinds of px4_offboard_check's fuzz: random bytes, bit-flipped and truncated frames,
    and a 0xFD magic followed by noise."""
    mav = M.MAVLink(None, srcSystem=245, srcComponent=190)
    good = [M.MAVLink_heartbeat_message(6, 8, 0, 0, 0, 3).pack(mav),
            M.MAVLink_command_long_message(1, 1, M.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0).pack(mav),
            M.MAVLink_set_attitude_target_message(0, 1, 1, 128, [1, 0, 0, 0], 0, 0, 0, 0.9).pack(mav)]
    for i in range(n):
        kind = i % 4
        if kind == 0:
            yield bytes(rng.getrandbits(8) for _ in range(rng.randint(0, 300)))
        elif kind == 1:
            b = bytearray(rng.choice(good))
            for _ in range(rng.randint(1, 4)):
                b[rng.randrange(len(b))] = rng.getrandbits(8)
            yield bytes(b)
        elif kind == 2:
            src = rng.choice(good)
            yield src[: rng.randint(0, len(src) - 1)]
        else:
            yield b"\xfd" + bytes(rng.getrandbits(8) for _ in range(rng.randint(0, 280)))


def test_fuzz_no_crash_all_counted_still_flies(tmp_path):
    with PlantProcess(tmp_path) as plant:
        c = plant.client()
        sock, addr = c.port, ("127.0.0.1", plant.port)     # the latched partner socket, to the plant
        sent = 0
        for i, data in enumerate(fuzz_datagrams(random.Random(11), N_FUZZ)):
            sock.sendto(data, addr)
            sent += 1
            if i % SYNC_EVERY == SYNC_EVERY - 1:
                # a round trip: once it is answered, everything sent before it was read (one socket, in order)
                c.mav.param_request_read_send(1, 1, b"COM_OF_LOSS_T", -1)
                sent += 1
                assert wait_for(c, lambda m: m.param_id == "COM_OF_LOSS_T", "PARAM_VALUE", 3.0) is not None
        assert heartbeat(c) is not None
        # still flies
        for _ in range(15):
            rates(c, 0.0)
            sent += 1
        assert command(c, M.MAV_CMD_DO_SET_MODE, 1, 6, 0) == 0
        assert command(c, M.MAV_CMD_COMPONENT_ARM_DISARM, 1) == 0
        sent += 2
        t_end = time.monotonic() + 0.8
        while time.monotonic() < t_end:
            rates(c, 0.85)
            sent += 1
            time.sleep(0.02)
        drain(c)
        odo = wait_for(c, lambda m: True, "ODOMETRY", 1.0)
        rc, stats, err = plant.stop()
    assert rc == 0, err
    assert odo.z < -0.2
    link, endpoint = stats["links"]["offboard"]["link"], stats["links"]["offboard"]["endpoint"]
    assert endpoint["rx_overflow"] == 0 and endpoint["foreign_ignored"] == 0
    assert link["datagrams_in"] == sent                      # every datagram reached the link and was counted
    assert link["crc_failures"] + link["junk"] + link["truncated"] > N_FUZZ / 2


def test_signing_refuses_unsigned_and_forged_accepts_signed(tmp_path):
    key = os.urandom(32)
    key_file = tmp_path / "key"
    key_file.write_text(key.hex() + "\n")
    key_file.chmod(0o600)
    with PlantProcess(tmp_path, "--signing-key", str(key_file)) as plant:
        c = plant.client()              # receives signed traffic without a key (pymavlink accepts it)
        for _ in range(10):
            rates(c, 0.0)
        assert command(c, M.MAV_CMD_DO_SET_MODE, 1, 6, 0, timeout=0.6) is None        # unsigned: dropped
        assert command(c, M.MAV_CMD_COMPONENT_ARM_DISARM, 1, timeout=0.6) is None
        c.setup_signing(os.urandom(32), sign_outgoing=True, allow_unsigned_callback=lambda m, i: True)
        for _ in range(10):
            rates(c, 0.0)
        assert command(c, M.MAV_CMD_COMPONENT_ARM_DISARM, 1, timeout=0.6) is None     # wrong key: dropped
        c.setup_signing(key, sign_outgoing=True,
                        allow_unsigned_callback=lambda m, i: i == M.MAVLINK_MSG_ID_HEARTBEAT)
        hb = heartbeat(c)
        assert hb is not None and not hb.base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED
        for _ in range(10):
            rates(c, 0.0)
        assert command(c, M.MAV_CMD_DO_SET_MODE, 1, 6, 0) == M.MAV_RESULT_ACCEPTED
        assert command(c, M.MAV_CMD_COMPONENT_ARM_DISARM, 1) == M.MAV_RESULT_ACCEPTED
        assert heartbeat(c, lambda m: m.base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED and m.custom_mode == OFFBOARD)
        rc, stats, _ = plant.stop()
    link = stats["links"]["offboard"]["link"]
    assert link["unsigned_refused"] >= 12 and link["bad_signatures"] >= 11
    assert stats["server"]["setpoints_accepted"] >= 10 and stats["server"]["commands"] >= 2


def test_link_impairments(tmp_path):
    """[link] impairments for tests: requests dropped on the way in, answers duplicated and delayed on the way out."""
    config = tmp_path / "impaired.toml"
    config.write_text("[link]\ndrop_probability = 0.3\nduplicate_probability = 1.0\ndelay_s = 0.05\n"
                      "directions = 'both'\n")
    with PlantProcess(tmp_path, "--config", str(config)) as plant:
        c = plant.client()
        for _ in range(60):
            c.mav.param_request_read_send(1, 1, b"MPC_LAND_SPEED", -1)
        answers = []
        while True:
            m = c.recv_match(type="PARAM_VALUE", blocking=True, timeout=1.0)
            if m is None:
                break
            answers.append(m)
        rc, stats, _ = plant.stop()
    imp_in, imp_out = stats["links"]["offboard"]["impaired_in"], stats["links"]["offboard"]["impaired_out"]
    link = stats["links"]["offboard"]["link"]
    answered = 60 - imp_in["dropped"]
    assert 20 < answered < 60 and imp_in["duplicated"] == answered and imp_out["duplicated"] > 0
    # the plant's link saw every surviving request twice and dropped the second copy as a duplicate
    assert link["datagrams_in"] == 2 * answered and link["duplicates"] == answered
    # the answers went out in pairs, some pairs dropped on the way out
    assert len(answers) % 2 == 0 and 0 < len(answers) <= 2 * answered


def test_valid_frames_with_absurd_values_never_escape_a_handler():
    """Well-formed frames of every message the plant handles, with NaN, inf, huge and negative field values:
    the server counts what it cannot use and keeps going (in-process, real sockets, no peer)."""
    import asyncio
    import dataclasses

    from pymavlink.dialects.v20 import common as C

    from plant_harness import free_udp_ports
    from sitl_plant.config import MavlinkConfig, PlantConfig
    from sitl_plant.server import _HANDLERS, PlantServer

    # The draws depend on the handler table (its size and order): seed 6 with MISSION_SET_CURRENT added is the one
    # that also reaches GET_MESSAGE_INTERVAL after an absurd SET_MESSAGE_INTERVAL (an int32 overflow, now refused).
    rng = random.Random(6)
    weird = [math.nan, math.inf, -math.inf, 1e38, -1e38, 0.0, 1.0, -1.0, 21196.0, 2.0 ** 31, 0.5]

    def value(typ: str):
        if typ in ("float", "double"):
            return rng.choice(weird + [rng.uniform(-100, 100)])
        if typ == "char":
            return bytes(rng.getrandbits(7) for _ in range(rng.randint(0, 16)))
        bits = {"int8_t": 7, "uint8_t": 8, "int16_t": 15, "uint16_t": 16, "int32_t": 31, "uint32_t": 32,
                "int64_t": 63, "uint64_t": 64}[typ]
        hi = 2 ** bits - 1
        return rng.choice([0, 1, hi, rng.randint(0, hi)]) if typ.startswith("u") else rng.randint(-hi, hi)

    async def main():
        port, remote = free_udp_ports(2)
        config = dataclasses.replace(PlantConfig(), mavlink=MavlinkConfig(offboard_port=port,
                                                                          offboard_remote_port=remote, gcs=False))
        server = PlantServer(config)
        await server.open()
        ls = server.links[0]
        mav = C.MAVLink(None, srcSystem=245, srcComponent=190)
        try:
            for _ in range(3000):
                cls = C.mavlink_map[rng.choice(list(_HANDLERS))]
                args = []
                lengths = dict(zip(cls.ordered_fieldnames, cls.array_lengths))
                for name, typ in zip(cls.fieldnames, cls.fieldtypes):
                    n = lengths[name]
                    if name in ("target_system", "target_component"):
                        args.append(rng.choice([1, 1, 1, 0, 7]))
                    elif name == "command":
                        args.append(rng.choice([400, 176, 22, 21, 511, 510, 512, 520, 410, 31337]))
                    elif name == "type_mask":
                        mask = rng.choice([128, 7, 0x9F8, 0x9C7, 0xC3F, 0x800, 0, 0xFFFF])
                        args.append(mask & 0xFF if typ == "uint8_t" else mask)
                    elif name == "coordinate_frame":
                        args.append(rng.choice([1, 8, 6]))
                    elif name == "group_mlx":
                        args.append(rng.choice([0, 0, 1]))
                    elif n and typ != "char":
                        args.append([value(typ) for _ in range(n)])
                    else:
                        args.append(value(typ))
                server._datagram(ls, cls(*args).pack(mav, force_mavlink1=False))
                server.core.advance(1)
        finally:
            server.close()
        return server

    server = asyncio.run(main())
    st = server.stats
    # > 150 of 3000 draws: the handler table grew with the mission and FTP messages (issue 18), so fewer are commands
    assert st.commands > 150 and st.setpoints_accepted > 0 and st.setpoints_refused > 100
    assert st.handler_errors == 0                  # every value is checked before use
