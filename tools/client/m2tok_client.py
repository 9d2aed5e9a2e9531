"""Python client of `m2tokd`: ctypes mirrors of the Rust `#[repr(C)]` messages in
`runtime/client/src/msg.rs` (field for field; `test_client.py` checks every offset and
size against the Rust layout) and a small API over iceoryx2's Python bindings:
`connect`, `send_observation` (written in place into a loaned sample), `latest_chunk`,
`wait_chunk`, `health`.

Observations go publish-subscribe; chunks and health are blackboard entries (key 0) that
the daemon overwrites in place with the newest value (see runtime/client/src/client.rs for
why), and the `PREFIX/chunk_ready` event fires after each chunk.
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
ENTRY_KEY = 0  # the blackboard key of the chunk and of the health entry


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

        def absent(name, e):
            return DaemonAbsent(f"no m2tok daemon serves {name!r}: is it running (with this layout)? ({e})")

        def service(name):
            return self.node.service_builder(iox2.ServiceName.new(name))

        def board_entry(name, t):
            try:
                board = service(name).blackboard_opener(ctypes.c_uint64).open()
                reader = board.reader_builder().create()
                return reader, reader.entry(ctypes.c_uint64(ENTRY_KEY), t)
            except Exception as e:  # the bindings raise their own error types
                raise absent(name, e) from None

        try:
            obs = service(f"{prefix}/observation").publish_subscribe(ObservationMsg).open()
        except Exception as e:
            raise absent(f"{prefix}/observation", e) from None
        self.obs_pub = obs.publisher_builder().create()
        try:
            self.obs_ready = service(f"{prefix}/observation_ready").event().open().notifier_builder().create()
        except Exception as e:
            raise absent(f"{prefix}/observation_ready", e) from None
        self._chunk_reader, self.chunk_entry = board_entry(f"{prefix}/chunk", ChunkMsg)
        self._health_reader, self.health_entry = board_entry(f"{prefix}/health", HealthMsg)
        try:
            ready = service(f"{prefix}/chunk_ready").event().open()
        except Exception as e:
            raise absent(f"{prefix}/chunk_ready", e) from None
        self.chunk_ready = ready.listener_builder().create()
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
        self.obs_ready.notify()  # wakes the daemon at once instead of at its next poll
        return self.seq

    def latest_chunk(self):
        """The newest chunk the daemon has written (a ChunkMsg copy), or None before its first."""
        c = self.chunk_entry.get().decode_as(ChunkMsg)
        if c.published_ns == 0:
            return self.latest
        check_header(c.header, KIND_CHUNK, ctypes.sizeof(ChunkMsg))
        if self.latest is None or c.obs_seq >= self.latest.obs_seq:
            self.latest = c
        return self.latest

    def wait_chunk(self, seq, timeout=5.0):
        """The first chunk answering observation `seq` or later; TimeoutError past `timeout` s."""
        end = time.monotonic() + timeout
        while True:
            c = self.latest_chunk()
            if c is not None and c.obs_seq >= seq:
                return c
            left = end - time.monotonic()
            if left <= 0:
                raise TimeoutError(f"no chunk for observation {seq} within {timeout} s")
            # Blocks until the daemon's chunk_ready event; the cap bounds a lost wake-up.
            self.chunk_ready.timed_wait(iox2.Duration.from_secs_f64(min(left, 0.01)))

    def health(self):
        """The daemon's newest HealthMsg copy, or None before its control loop's first tick."""
        h = self.health_entry.get().decode_as(HealthMsg)
        if h.heartbeat == 0 and h.now_ns == 0:
            return None
        check_header(h.header, KIND_HEALTH, ctypes.sizeof(HealthMsg))
        return h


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

