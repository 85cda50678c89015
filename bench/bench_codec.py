"""Per-message cost of the bridge's Link against raw pymavlink 2.4.x, medians over repeats.

  encode: construct the message + serialise it (pymavlink: MAVLink_x_message(...).pack(mav); bridge: the same
          constructor + Link.encode, which also does sequence numbers and statistics)
  decode: one datagram holding one frame (pymavlink: mav.parse_char(frame) and mav.parse_buffer(frame);
          bridge: Link.receive_datagram(frame), with sequence tracking and statistics)
  signed: the same with a key on both sides (pymavlink set up as mavutil.setup_signing does)
Target (issue 4): the bridge costs at most 1.2x pymavlink's own.

Run: .venv/bin/python bench/bench_codec.py [--repeats 9] [--number 20000]
"""
from __future__ import annotations

import argparse
import itertools
import math
import statistics
import timeit

from mavlink_bridge.codec import mavlink as M
from mavlink_bridge.link import Link
from mavlink_bridge.signing import Signer, now_timestamp

NAN21 = [math.nan] * 21


def make(name: str):
    if name == "HIGHRES_IMU":
        return M.MAVLink_highres_imu_message(123456789, 0.1, -0.2, -9.81, 0.01, -0.02, 0.03, 0.21, 0.02, 0.43,
                                             1013.2, 0.0, 12.5, 21.0, 0x1FFF)
    if name == "ODOMETRY":
        return M.MAVLink_odometry_message(123456789, 1, 1, 1.5, -2.5, -3.0, [0.99, 0.01, -0.02, 0.1], 0.1, 0.2,
                                          -0.3, 0.01, 0.02, 0.03, NAN21, NAN21, 0, 8, 100)
    if name == "SET_ATTITUDE_TARGET":
        return M.MAVLink_set_attitude_target_message(1234, 1, 1, 128, [1.0, 0.0, 0.0, 0.0], 0.1, -0.2, 0.3, 0.62)
    if name == "SET_ACTUATOR_CONTROL_TARGET":
        return M.MAVLink_set_actuator_control_target_message(1234, 0, 1, 1, [0.5, 0.52, 0.48, 0.51, 0, 0, 0, 0])
    raise KeyError(name)


def bench(name: str, number: int, repeats: int) -> dict[str, tuple[float, float]]:
    """(median us per message, median ratio to the pymavlink reference) per variant. The variants run
    round-robin within each repeat, so on a shared machine both sides of a ratio see the same load."""
    mav = M.MAVLink(None, srcSystem=1, srcComponent=1)
    link = Link(1, 1)
    msg = make(name)
    # 256 consecutive frames, replayed in order: sequence numbers stay contiguous, so no loss is counted
    frames = [link.encode(make(name)) for _ in range(256)]
    ring_py, ring_link = itertools.cycle(frames), itertools.cycle(frames)
    rx_py = M.MAVLink(None, srcSystem=245, srcComponent=190)
    rx_link = Link(245, 190)
    variants = {    # name: (function, reference it is compared with)
        "pymavlink encode+pack": (lambda: make(name).pack(mav), None),
        "bridge encode": (lambda: link.encode(make(name)), "pymavlink encode+pack"),
        "pymavlink pack only": (lambda: msg.pack(mav), None),
        "bridge Link.encode only": (lambda: link.encode(msg), "pymavlink pack only"),
        "pymavlink parse_char": (lambda: rx_py.parse_char(next(ring_py)), None),
        "pymavlink parse_buffer": (lambda: rx_py.parse_buffer(next(ring_py)), None),
        "bridge receive_datagram": (lambda: rx_link.receive_datagram(next(ring_link)), "pymavlink parse_char"),
    }
    result = _run(variants, number, repeats)
    assert rx_link.stats.errors == 0 and rx_link.stats.lost == 0, rx_link.stats.as_dict()
    return result


def _run(variants: dict, number: int, repeats: int) -> dict[str, tuple[float, float]]:
    times: dict[str, list[float]] = {v: [] for v in variants}
    for _ in range(repeats):
        for v, (fn, _ref) in variants.items():
            times[v].append(timeit.timeit(fn, number=number) / number * 1e6)
    return {v: (statistics.median(times[v]),
                statistics.median(a / b for a, b in zip(times[v], times[ref])) if ref else 1.0)
            for v, (_fn, ref) in variants.items()}


def _pymavlink_signing(mav, key: bytes, timestamp: int) -> None:
    """What mavutil.setup_signing does to a connection's MAVLink object."""
    mav.signing.secret_key = key
    mav.signing.sign_outgoing = True
    mav.signing.link_id = 1
    mav.signing.timestamp = timestamp


def bench_signed(name: str, number: int, repeats: int) -> dict[str, tuple[float, float]]:
    """Signed links on both sides: pymavlink with a key vs Link with a Signer. Every frame is fresh (a replayed
    one would be refused), so the frames are encoded up front."""
    key, timestamp = bytes(range(32)), now_timestamp()
    mav = M.MAVLink(None, srcSystem=1, srcComponent=1)
    _pymavlink_signing(mav, key, timestamp)
    link = Link(1, 1, signer=Signer(key, timestamp=timestamp))
    msg = make(name)
    frames = [link.encode(msg) for _ in range(number * repeats)]
    rx_py = M.MAVLink(None, srcSystem=245, srcComponent=190)
    _pymavlink_signing(rx_py, key, timestamp)
    rx_link = Link(245, 190, signer=Signer(key, timestamp=timestamp))
    it_py, it_link = iter(frames), iter(frames)
    variants = {
        "pymavlink signed pack": (lambda: msg.pack(mav), None),
        "bridge signed encode": (lambda: link.encode(msg), "pymavlink signed pack"),
        "pymavlink signed parse_char": (lambda: rx_py.parse_char(next(it_py)), None),
        "bridge signed receive": (lambda: rx_link.receive_datagram(next(it_link)), "pymavlink signed parse_char"),
    }
    result = _run(variants, number, repeats)
    assert rx_link.stats.errors == 0 and rx_py.signing.reject_count == 0
    return result


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=9)
    parser.add_argument("--number", type=int, default=20000)
    args = parser.parse_args()
    names = ["HIGHRES_IMU", "ODOMETRY", "SET_ATTITUDE_TARGET", "SET_ACTUATOR_CONTROL_TARGET"]
    print(f"median us per message over {args.repeats} repeats x {args.number} (ratio: median of per-repeat "
          f"bridge / pymavlink, target <= 1.20)")
    print(f"{'message':28s} {'encode py':>9s} {'bridge':>7s} {'ratio':>6s} | {'pack py':>7s} {'bridge':>7s} "
          f"{'ratio':>6s} | {'parse_char':>10s} {'parse_buf':>9s} {'bridge':>7s} {'ratio':>6s}")
    for name in names:
        r = bench(name, args.number, args.repeats)
        print(f"{name:28s} {r['pymavlink encode+pack'][0]:9.2f} {r['bridge encode'][0]:7.2f} "
              f"{r['bridge encode'][1]:6.2f} | {r['pymavlink pack only'][0]:7.2f} "
              f"{r['bridge Link.encode only'][0]:7.2f} {r['bridge Link.encode only'][1]:6.2f} | "
              f"{r['pymavlink parse_char'][0]:10.2f} {r['pymavlink parse_buffer'][0]:9.2f} "
              f"{r['bridge receive_datagram'][0]:7.2f} {r['bridge receive_datagram'][1]:6.2f}")
    print("\nsigned links (key on both sides)")
    print(f"{'message':28s} {'pack py':>7s} {'bridge':>7s} {'ratio':>6s} | {'parse_char':>10s} {'bridge':>7s} "
          f"{'ratio':>6s}")
    for name in names:
        r = bench_signed(name, args.number, args.repeats)
        print(f"{name:28s} {r['pymavlink signed pack'][0]:7.2f} {r['bridge signed encode'][0]:7.2f} "
              f"{r['bridge signed encode'][1]:6.2f} | {r['pymavlink signed parse_char'][0]:10.2f} "
              f"{r['bridge signed receive'][0]:7.2f} {r['bridge signed receive'][1]:6.2f}")


if __name__ == "__main__":
    main()
