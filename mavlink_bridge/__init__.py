"""MAVLink both sides share: codec + link without I/O, asyncio UDP, PX4 modes, frames, signing.

See docs/mavlink-bridge.md. Modules: codec (the dialect, wire format), link (Link: bytes <-> messages, stats),
messages (typed constructors), px4 (modes, ids, constants, heartbeat helpers), frames (NED/FRD <-> ENU/FLU),
signing (keys, Signer), transport (UdpEndpoint), connection (MavConnection = Link + UdpEndpoint),
commands (CommandSender).
"""
from mavlink_bridge.codec import EncodeError, MAVLinkMessage, command_name, mavlink, result_name
from mavlink_bridge.commands import CommandDenied, CommandError, CommandSender, CommandTimeout
from mavlink_bridge.connection import MavConnection
from mavlink_bridge.link import FrameRejected, Link, LinkEvent, LinkStats, MessagesLost, StreamStats
from mavlink_bridge.px4 import Px4Heartbeat, Px4Mode, decode_heartbeat
from mavlink_bridge.signing import Signer, SigningKeyError, load_key, write_key
from mavlink_bridge.transport import (AddressInUseError, EndpointClosed, EndpointError, EndpointSpec, Partner,
                                      UdpEndpoint, parse_endpoint)

__all__ = [
    "AddressInUseError", "CommandDenied", "CommandError", "CommandSender", "CommandTimeout", "EncodeError",
    "EndpointClosed", "EndpointError", "EndpointSpec", "FrameRejected", "Link", "LinkEvent", "LinkStats",
    "MAVLinkMessage", "MavConnection", "MessagesLost", "Partner", "Px4Heartbeat", "Px4Mode", "Signer",
    "SigningKeyError", "StreamStats", "UdpEndpoint", "command_name", "decode_heartbeat", "load_key", "mavlink",
    "parse_endpoint", "result_name", "write_key",
]
