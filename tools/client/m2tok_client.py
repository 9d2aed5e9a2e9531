"""Python client of `m2tokd`: ctypes mirrors of the Rust `#[repr(C)]` messages in
`runtime/client/src/msg.rs` (field for field; `test_client.py` checks every offset and
size against the Rust layout) and a small API over iceoryx2's Python bindings:
`connect`, `send_observation` (written in place into a loaned sample), `latest_chunk`,
`wait_chunk`.
"""
import ctypes
import time

import iceoryx2 as iox2

MAGIC = int.from_bytes(b"M2TK", "little")
LAYOUT_VERSION = 1
JOINTS, CHUNK_STEPS, STAGES = 14, 8, 7
MAX_FRAME_WIDTH, MAX_FRAME_HEIGHT = 640, 480
MAX_FRAME_BYTES = MAX_FRAME_WIDTH * MAX_FRAME_HEIGHT * 3
MAX_INSTRUCTION_BYTES = 256
KIND_OBSERVATION, KIND_CHUNK, KIND_HEALTH = 1, 2, 3


class Header(ctypes.Structure):
    _fields_ = [("magic", ctypes.c_uint32), ("version", ctypes.c_uint16), ("kind", ctypes.c_uint16),
                ("size", ctypes.c_uint32)]

    @staticmethod
    def type_name():
        return "Header"


class ObservationMsg(ctypes.Structure):
    _fields_ = [("header", Header), ("frame_width", ctypes.c_uint32), ("seq", ctypes.c_uint64),
                ("capture_ns", ctypes.c_uint64), ("frame_height", ctypes.c_uint32),
                ("instruction_len", ctypes.c_uint32), ("qpos", ctypes.c_float * JOINTS),
                ("instruction", ctypes.c_uint8 * MAX_INSTRUCTION_BYTES),
                ("frame", ctypes.c_uint8 * MAX_FRAME_BYTES)]

    @staticmethod
    def type_name():
        return "M2TokObservation"


class ChunkMsg(ctypes.Structure):
    _fields_ = [("header", Header), ("error", ctypes.c_uint32), ("obs_seq", ctypes.c_uint64),
                ("obs_capture_ns", ctypes.c_uint64), ("received_ns", ctypes.c_uint64),
                ("published_ns", ctypes.c_uint64), ("stage_us", ctypes.c_float * STAGES),
                ("actions", (ctypes.c_float * JOINTS) * CHUNK_STEPS)]

    @staticmethod
    def type_name():
        return "M2TokChunk"


class HealthMsg(ctypes.Structure):
    _fields_ = [("header", Header), ("state", ctypes.c_uint32), ("heartbeat", ctypes.c_uint64),
                ("now_ns", ctypes.c_uint64), ("steps", ctypes.c_uint64), ("deadline_misses", ctypes.c_uint64),
                ("bad_inputs", ctypes.c_uint64), ("last_stage_us", ctypes.c_float * STAGES)]

    @staticmethod
    def type_name():
        return "M2TokHealth"


class DaemonAbsent(ConnectionError):
    """No daemon serves the services."""


class LayoutMismatch(ValueError):
    """A received message has another layout."""


def check_header(h, kind, size):
    if (h.magic, h.version, h.kind, h.size) != (MAGIC, LAYOUT_VERSION, kind, size):
        raise LayoutMismatch(f"message layout differs: magic {h.magic:#x}, version {h.version}, kind {h.kind}, "
                             f"size {h.size}; expected version {LAYOUT_VERSION}, kind {kind}, size {size}")


class Client:
    """A connection to the daemon serving `prefix`."""

    def __init__(self, prefix="m2tok"):
        self.node = iox2.NodeBuilder.new().create(iox2.ServiceType.Ipc)

        def open_service(name, t):
            try:
                return self.node.service_builder(iox2.ServiceName.new(name)).publish_subscribe(t).open()
            except Exception as e:  # the bindings raise their own error types
                raise DaemonAbsent(f"no m2tok daemon serves {name!r}: is it running? ({e})") from None

        self.obs_pub = open_service(f"{prefix}/observation", ObservationMsg).publisher_builder().create()
        self.chunk_sub = open_service(f"{prefix}/chunk", ChunkMsg).subscriber_builder().create()
        self.seq = 0
        self.latest = None

    def send_observation(self, frame, qpos, instruction):
        """Writes one observation in place into a loaned sample and publishes it.
        `frame`: uint8 array [H, W, 3]; `qpos`: 14 floats; `instruction`: str. Returns its seq."""
        h, w = frame.shape[:2]
        text = instruction.encode()
        sample = self.obs_pub.loan_uninit()
        msg = ctypes.cast(sample.payload_ptr, ctypes.POINTER(ObservationMsg)).contents
        self.seq += 1
        msg.header = Header(MAGIC, LAYOUT_VERSION, KIND_OBSERVATION, ctypes.sizeof(ObservationMsg))
        msg.frame_width, msg.frame_height = w, h
        msg.seq = self.seq
        msg.capture_ns = time.clock_gettime_ns(time.CLOCK_MONOTONIC)
        msg.instruction_len = len(text)
        ctypes.memmove(msg.instruction, text, min(len(text), MAX_INSTRUCTION_BYTES))
        for i, v in enumerate(qpos):
            msg.qpos[i] = float(v)
        buf = frame.tobytes()
        ctypes.memmove(msg.frame, buf, min(len(buf), MAX_FRAME_BYTES))
        sample.assume_init().send()
        return self.seq

    def latest_chunk(self):
        """Drains received chunks; the newest one seen so far (a ChunkMsg copy) or None."""
        while True:
            s = self.chunk_sub.receive()
            if s is None:
                return self.latest
            c = ChunkMsg.from_buffer_copy(s.payload().contents)
            check_header(c.header, KIND_CHUNK, ctypes.sizeof(ChunkMsg))
            if self.latest is None or c.obs_seq >= self.latest.obs_seq:
                self.latest = c

    def wait_chunk(self, seq, timeout=5.0):
        """The first chunk answering observation `seq` or later; TimeoutError past `timeout` s."""
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            c = self.latest_chunk()
            if c is not None and c.obs_seq >= seq:
                return c
            time.sleep(0.0002)
        raise TimeoutError(f"no chunk for observation {seq} within {timeout} s")


def connect(prefix="m2tok", timeout=30.0):
    """A Client, retrying while the daemon is still starting; DaemonAbsent after `timeout` s."""
    end = time.monotonic() + timeout
    while True:
        try:
            return Client(prefix)
        except DaemonAbsent:
            if time.monotonic() > end:
                raise
            time.sleep(0.05)

