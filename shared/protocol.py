"""The control link's messages: one place for every request, reply and telemetry field.

Transport (see docs/protocol.md): ZeroMQ, CurveZMQ-encrypted by default.
- Requests and replies: the station's DEALER talks to the robot's ROUTER. A
  request is one frame, a msgpack map ``Request``; its reply is one frame
  ``Reply``, plus, for ``pull_chunk`` only, a second frame with the raw bytes
  (kept out of msgpack so that 1 MiB chunks are not copied twice). Several
  requests may be in flight; replies carry the request's ``id``.
- Telemetry: the robot's PUB sends two frames, the topic ``TELEMETRY_TOPIC``
  and a msgpack ``Telemetry``, at ``server.telemetry_hz``.

Every message carries the protocol version ``v``. Every request's ``args``
is validated against the op's schema in ``OPS`` (msgspec: unknown fields,
wrong types and out-of-range values are rejected) before anything acts on it.
"""

from __future__ import annotations

import math
from typing import Annotated, Any

import msgspec

from shared import msgpack_bounds
from shared.errors import LinkError

PROTOCOL_VERSION = 1
TELEMETRY_TOPIC = b"telemetry"
#: Requests are small; anything larger is dropped by ZeroMQ (ZMQ_MAXMSGSIZE).
MAX_REQUEST_BYTES = 64 * 1024
#: The largest chunk a station may ask for in one pull_chunk.
MAX_CHUNK_BYTES = 4 * 1024 * 1024
#: The largest first frame of a reply a station accepts (a session list, a manifest).
MAX_REPLY_BYTES = 8 * 1024 * 1024
#: Checked before decoding (shared.msgpack_bounds): a request's args are flat; replies and
#: telemetry nest a few levels (a manifest holds the config and the survey).
REQUEST_BOUNDS = msgpack_bounds.Bounds(max_depth=6, max_items=4096)
REPLY_BOUNDS = msgpack_bounds.Bounds(max_depth=32, max_items=200_000)
TELEMETRY_BOUNDS = msgpack_bounds.Bounds(max_depth=8, max_items=4096)

SessionId = Annotated[str, msgspec.Meta(min_length=1, max_length=80)]


class _Args(msgspec.Struct, forbid_unknown_fields=True, kw_only=True):
    pass


class NoArgs(_Args):
    pass


class DriveArgs(_Args):
    linear: float  # m/s
    angular: float  # rad/s


class SessionStartArgs(_Args):
    label: Annotated[str, msgspec.Meta(max_length=64)] = ""


class SessionIdArgs(_Args):
    id: SessionId


class PreviewArgs(_Args):
    max_width: Annotated[int, msgspec.Meta(ge=16, le=4096)] = 480  # px


class PullChunkArgs(_Args):
    id: SessionId
    offset: Annotated[int, msgspec.Meta(ge=0)]
    length: Annotated[int, msgspec.Meta(ge=1, le=MAX_CHUNK_BYTES)]


#: op name -> schema of its args. The reply's ``result`` is described beside each.
OPS: dict[str, type[_Args]] = {
    "status": NoArgs,  # -> Telemetry (as a map)
    "drive": DriveArgs,  # -> DriveTelemetry after the command was applied
    "stop": NoArgs,  # ramp down to standstill -> DriveTelemetry
    "estop": NoArgs,  # latch the e-stop -> DriveTelemetry
    "release": NoArgs,  # release the e-stop -> DriveTelemetry
    "session_start": SessionStartArgs,  # -> SessionSummary of the new session
    "session_stop": NoArgs,  # -> SessionSummary of the stopped session
    "session_list": NoArgs,  # -> list[SessionSummary], oldest first
    "session_info": SessionIdArgs,  # -> the session's manifest (a map)
    "session_delete": SessionIdArgs,  # delete a closed session -> {"deleted": id}
    "config": NoArgs,  # -> the robot's config in effect (a map)
    "pull_open": SessionIdArgs,  # -> ArchiveInfo (computing the digest may take a while)
    "pull_chunk": PullChunkArgs,  # -> {"offset", "length"} + a second frame of raw bytes
    # the camera's newest frame, downscaled (new pictures at most 5 a second) -> Preview
    "preview": PreviewArgs,
    # the LiDAR's newest whole revolution -> shared.records.LidarScan (a map)
    "scan": NoArgs,
}


class ErrorCode:
    """Stable error codes (strings on the wire); scripts may depend on them."""

    BAD_MESSAGE = "bad_message"  # not msgpack, or not a request
    BAD_VERSION = "bad_version"
    UNKNOWN_OP = "unknown_op"
    INVALID_ARGS = "invalid_args"
    NOT_FOUND = "not_found"
    CONFLICT = "conflict"  # e.g. already recording, session still recording
    ESTOPPED = "estopped"
    DISK_FULL = "disk_full"
    NO_FRAME = "no_frame"  # no camera, or no frame from it yet
    NO_SCAN = "no_scan"  # no LiDAR, or no revolution from it yet
    INTERNAL = "internal"
    IO_ERROR = "io_error"  # the robot could not read or write (e.g. out of file descriptors)
    DEADMAN = "deadman"  # the deadman stopped the robot: send a stop before driving again
    BAD_REPLY = "bad_reply"  # (station side) the robot's reply was not a readable reply


class Request(msgspec.Struct, forbid_unknown_fields=True):
    v: int
    id: int
    op: str
    args: dict[str, Any] = {}


class ErrorInfo(msgspec.Struct):
    code: str
    message: str


class Reply(msgspec.Struct, omit_defaults=True):
    v: int
    id: int
    ok: bool
    result: Any = None
    error: ErrorInfo | None = None


class SessionSummary(msgspec.Struct):
    id: str
    label: str
    state: str
    records: int
    bytes: int
    wall_clock_start: str
    duration_s: float


class ArchiveInfo(msgspec.Struct):
    id: str
    size: int
    sha256: str
    name: str  # suggested file name, "<id>.tar"


class Preview(msgspec.Struct):
    jpeg: bytes  # a JPEG at most max_width pixels wide
    t_ns: int  # the frame's capture time (the robot's monotonic clock)
    seq: int  # the frame's sequence number
    width: int
    height: int


class DriveTelemetry(msgspec.Struct):
    cmd_linear: float
    cmd_angular: float
    linear: float
    angular: float
    left: float
    right: float
    estop: bool
    deadman: bool
    motors_set_ns: int  # monotonic time of the last motor set-point
    last_command_age_s: float | None


class SessionTelemetry(msgspec.Struct):
    state: str  # "idle" | "recording"
    id: str | None = None
    label: str = ""
    records: int = 0
    late_ticks: int = 0
    duration_s: float = 0.0
    last_error: str = ""


class SensorTelemetry(msgspec.Struct):
    health: str
    rate_hz: float


class PoseTelemetry(msgspec.Struct):
    t_ns: int
    x: float
    y: float
    theta: float
    source: str
    age_s: float | None = None  # how old the pose was when the message was sent


class Telemetry(msgspec.Struct):
    v: int
    seq: int
    t_ns: int
    session: SessionTelemetry
    drive: DriveTelemetry
    sensors: dict[str, SensorTelemetry]
    disk_free_mb: float
    pose: PoseTelemetry | None = None
    warnings: list[str] = []


class ProtocolError(LinkError, ValueError):
    def __init__(self, code: str, message: str) -> None:
        super().__init__(message)
        self.code = code
        self.message = message


_request_decoder = msgspec.msgpack.Decoder(Request)
_reply_decoder = msgspec.msgpack.Decoder(Reply)
_telemetry_decoder = msgspec.msgpack.Decoder(Telemetry)
_encoder = msgspec.msgpack.Encoder()


def encode(msg: msgspec.Struct) -> bytes:
    return _encoder.encode(msg)


def decode_request(frame: bytes) -> Request:
    """Parse and version-check a request; raises ProtocolError with a stable code."""
    try:
        msgpack_bounds.check(frame, REQUEST_BOUNDS)
        req = _request_decoder.decode(frame)
    except msgpack_bounds.BoundsError as e:
        raise ProtocolError(ErrorCode.BAD_MESSAGE, f"not a request: {e}") from None
    except msgspec.ValidationError as e:
        raise ProtocolError(ErrorCode.BAD_MESSAGE, f"not a request: {e}") from None
    except (msgspec.DecodeError, RecursionError) as e:
        raise ProtocolError(ErrorCode.BAD_MESSAGE, f"not msgpack: {e}") from None
    if req.v != PROTOCOL_VERSION:
        raise ProtocolError(
            ErrorCode.BAD_VERSION,
            f"protocol version {req.v} not supported (this robot speaks {PROTOCOL_VERSION})",
        )
    if req.op not in OPS:
        raise ProtocolError(ErrorCode.UNKNOWN_OP, f"unknown op {req.op!r}")
    return req


def parse_args(req: Request) -> Any:
    """The request's args converted to its op's schema; raises ProtocolError(INVALID_ARGS)."""
    try:
        args = msgspec.convert(req.args, type=OPS[req.op])
    except msgspec.ValidationError as e:
        raise ProtocolError(ErrorCode.INVALID_ARGS, f"{req.op}: {e}") from None
    for name in getattr(args, "__struct_fields__", ()):
        value = getattr(args, name)
        if isinstance(value, float) and not math.isfinite(value):
            raise ProtocolError(ErrorCode.INVALID_ARGS, f"{req.op}: {name} must be finite")
    return args


def _decode_bounded(
    frame: bytes, bounds: msgpack_bounds.Bounds, decoder: msgspec.msgpack.Decoder[Any], what: str
) -> Any:
    try:
        msgpack_bounds.check(frame, bounds)
        return decoder.decode(frame)
    except (msgspec.DecodeError, RecursionError, ValueError) as e:  # ValidationError, bounds
        raise ProtocolError(ErrorCode.BAD_REPLY, f"not a {what}: {e}") from None


def decode_reply(frame: bytes) -> Reply:
    """A reply, bounded before decoding; ProtocolError(BAD_REPLY) for anything else."""
    reply: Reply = _decode_bounded(frame, REPLY_BOUNDS, _reply_decoder, "reply")
    return reply


def decode_telemetry(frame: bytes) -> Telemetry:
    t: Telemetry = _decode_bounded(frame, TELEMETRY_BOUNDS, _telemetry_decoder, "telemetry message")
    return t


def ok_reply(req_id: int, result: Any) -> bytes:
    return encode(Reply(v=PROTOCOL_VERSION, id=req_id, ok=True, result=result))


def error_reply(req_id: int, code: str, message: str) -> bytes:
    return encode(
        Reply(v=PROTOCOL_VERSION, id=req_id, ok=False, error=ErrorInfo(code=code, message=message))
    )


def request(req_id: int, op: str, **args: Any) -> bytes:
    return encode(Request(v=PROTOCOL_VERSION, id=req_id, op=op, args=args))
