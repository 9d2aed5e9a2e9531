"""Python client of `m2tokd`: ctypes mirrors of the Rust `#[repr(C)]` messages in
`runtime/client/src/msg.rs` (field for field; `test_client.py` checks every offset and
size against the Rust layout) and a small API over iceoryx2's Python bindings:
`connect`, `send_observation` (written in place into a loaned sample), `latest_chunk`,
`wait_chunk`, `health`.

Observations go publish-subscribe; chunks and health are blackboard entries (key 0) that
the daemon overwrites in place with the newest value (see runtime/client/src/client.rs for
why), and the `PREFIX/chunk_ready` event fires after each chunk. The contract (service and
type names, one owner per robot, `seq` and `session`, the frame-size rule, error, state and
hold codes, the heartbeat bound) is written in runtime/client/src/msg.rs; the constants
below mirror it and test_client.py checks them against the Rust values.
"""
import ctypes
import os
import time

import iceoryx2 as iox2

MAGIC = int.from_bytes(b"M2TK", "little")
LAYOUT_VERSION = 4
# MAX_CHUNK_STEPS: the most action steps a chunk carries; ChunkMsg.steps says how many it does.
JOINTS, MAX_CHUNK_STEPS, STAGES = 14, 64, 7
MAX_FRAME_WIDTH, MAX_FRAME_HEIGHT = 640, 480
MAX_FRAME_BYTES = MAX_FRAME_WIDTH * MAX_FRAME_HEIGHT * 3
MAX_INSTRUCTION_BYTES = 256
KIND_OBSERVATION, KIND_CHUNK, KIND_HEALTH = 1, 2, 3
ENTRY_KEY = 0  # the blackboard key of the chunk and of the health entry

# ChunkMsg.error codes (msg::error)
ERROR = {"NONE": 0, "BAD_MESSAGE": 1, "BAD_INPUT": 2, "BAD_TEXT": 3, "WRONG_FRAME_SIZE": 4,
         "MODEL_FAULT": 5, "ESTOPPED": 6}
# HealthMsg.state values (msg::state)
STATE = {"RUNNING": 0, "HOLDING": 1, "ESTOPPED": 2, "FAULTED": 3}
# HealthMsg.hold_reasons bits (msg::hold) and HealthMsg.faults bits (msg::fault)
HOLD = {"NO_CHUNK": 1, "NON_FINITE": 2, "LATE": 4, "STALE": 8, "NO_FEEDBACK": 16, "STALL": 32, "BUS": 64,
        "ESTOP": 128}
FAULT = {"STALL": 1, "MODEL": 2, "BUS": 4}
# Event ids on PREFIX/command (msg::command)
COMMAND = {"ESTOP": 1, "RESET_ESTOP": 2}


def daemon_timeout_ns(period_ns):
    """How old a health record may be before the daemon is taken for gone (msg::daemon_timeout_ns)."""
    return max(10 * period_ns, 200_000_000)


class Header(ctypes.Structure):
    _fields_ = [("magic", ctypes.c_uint32), ("version", ctypes.c_uint16), ("kind", ctypes.c_uint16),
                ("size", ctypes.c_uint32)]

    @staticmethod
    def type_name():
        return "Header"


class ObservationMsg(ctypes.Structure):
    _fields_ = [("header", Header), ("frame_width", ctypes.c_uint32), ("seq", ctypes.c_uint64),
                ("capture_ns", ctypes.c_uint64), ("session", ctypes.c_uint64), ("frame_height", ctypes.c_uint32),
                ("instruction_len", ctypes.c_uint32), ("qpos", ctypes.c_float * JOINTS),
                ("instruction", ctypes.c_uint8 * MAX_INSTRUCTION_BYTES),
                ("frame", ctypes.c_uint8 * MAX_FRAME_BYTES)]

    @staticmethod
    def type_name():
        return "M2TokObservation"


class ChunkMsg(ctypes.Structure):
    _fields_ = [("header", Header), ("error", ctypes.c_uint32), ("obs_seq", ctypes.c_uint64),
                ("obs_capture_ns", ctypes.c_uint64), ("received_ns", ctypes.c_uint64),
                ("published_ns", ctypes.c_uint64), ("session", ctypes.c_uint64),
                ("stage_us", ctypes.c_float * STAGES), ("steps", ctypes.c_uint32),
                ("actions", (ctypes.c_float * JOINTS) * MAX_CHUNK_STEPS)]

    @staticmethod
    def type_name():
        return "M2TokChunk"

    def chunk(self):
        """The chunk's targets as a (steps, 14) float32 array (a copy)."""
        import numpy as np
        n = min(self.steps, MAX_CHUNK_STEPS)
        return np.ctypeslib.as_array(self.actions)[:n].copy()


class HealthMsg(ctypes.Structure):
    _fields_ = [("header", Header), ("state", ctypes.c_uint32), ("heartbeat", ctypes.c_uint64),
                ("now_ns", ctypes.c_uint64), ("steps", ctypes.c_uint64), ("deadline_misses", ctypes.c_uint64),
                ("bad_inputs", ctypes.c_uint64), ("last_stage_us", ctypes.c_float * STAGES),
                ("hold_reasons", ctypes.c_uint32), ("faults", ctypes.c_uint32),
                ("dropped_observations", ctypes.c_uint64), ("dropped_chunks", ctypes.c_uint64),
                ("stalls", ctypes.c_uint64), ("skipped_ticks", ctypes.c_uint64), ("session", ctypes.c_uint64),
                ("period_ns", ctypes.c_uint64), ("decode_passes", ctypes.c_uint64),
                ("drafted_tokens", ctypes.c_uint64), ("accepted_tokens", ctypes.c_uint64)]

    @staticmethod
    def type_name():
        return "M2TokHealth"


class DaemonAbsent(ConnectionError):
    """No daemon serves the services."""


class LayoutMismatch(ValueError):
    """A received message has another layout."""


class OwnerTaken(ConnectionError):
    """Another client owns the robot (one observation source per robot)."""


class DaemonGone(ConnectionError):
    """The daemon's heartbeat is older than its bound: it died or stalled."""


def check_header(h, kind, size):
    if (h.magic, h.version, h.kind, h.size) != (MAGIC, LAYOUT_VERSION, kind, size):
        raise LayoutMismatch(f"message layout differs: magic {h.magic:#x}, version {h.version}, kind {h.kind}, "
                             f"size {h.size}; expected version {LAYOUT_VERSION}, kind {kind}, size {size}")


class Client:
    """A connection to the daemon serving `prefix`."""

    def __init__(self, prefix="m2tok", owner=True):
        """`owner=False` connects to read chunks and health and send commands without owning the robot."""
        self.owner = owner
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
        self.obs_pub = None
        if owner:
            try:
                self.obs_pub = obs.publisher_builder().create()
            except Exception as e:  # the service takes one publisher
                raise OwnerTaken(f"another client already sends observations to {prefix!r}: one robot has one owner "
                                 f"({e})") from None
        try:
            self.command = service(f"{prefix}/command").event().open().notifier_builder().create()
        except Exception as e:
            raise absent(f"{prefix}/command", e) from None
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
        # A non-zero id unique to this connection; chunks carry it back.
        self.session = int.from_bytes(os.urandom(8), "little") | 1

    def send_observation(self, frame, qpos, instruction):
        """Writes one observation in place into a loaned sample and publishes it.
        `frame`: uint8 array [H, W, 3]; `qpos`: 14 floats; `instruction`: str. Returns its seq."""
        if self.obs_pub is None:
            raise ConnectionError("a reader connection cannot send observations")
        h, w = frame.shape[:2]
        text = instruction.encode()
        sample = self.obs_pub.loan_uninit()
        msg = ctypes.cast(sample.payload_ptr, ctypes.POINTER(ObservationMsg)).contents
        self.seq += 1
        msg.header = Header(MAGIC, LAYOUT_VERSION, KIND_OBSERVATION, ctypes.sizeof(ObservationMsg))
        msg.frame_width, msg.frame_height = w, h
        msg.seq = self.seq
        msg.session = self.session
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
        """The newest chunk the daemon has written for this session (any session for a reader), a ChunkMsg
        copy, or None before the first."""
        c = self.chunk_entry.get().decode_as(ChunkMsg)
        if c.published_ns == 0:
            return self.latest
        check_header(c.header, KIND_CHUNK, ctypes.sizeof(ChunkMsg))
        if self.owner and c.session != self.session:
            return self.latest
        if self.latest is None or c.session != self.latest.session or c.obs_seq >= self.latest.obs_seq:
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
            self.check_alive()
            # Blocks until the daemon's chunk_ready event; the cap bounds a lost wake-up.
            self.chunk_ready.timed_wait(iox2.Duration.from_secs_f64(min(left, 0.01)))

    def health(self):
        """The daemon's newest HealthMsg copy, or None before its control loop's first tick."""
        h = self.health_entry.get().decode_as(HealthMsg)
        if h.heartbeat == 0 and h.now_ns == 0:
            return None
        check_header(h.header, KIND_HEALTH, ctypes.sizeof(HealthMsg))
        return h

    def check_alive(self):
        """Raises DaemonGone when the newest health record is older than daemon_timeout_ns of its period.
        A caller that gets it should drop this Client and connect again: a restarted daemon waits for the
        dead one's clients to let go of its services."""
        h = self.health()
        if h is None:
            return
        age = time.clock_gettime_ns(time.CLOCK_MONOTONIC) - h.now_ns
        if age > daemon_timeout_ns(h.period_ns):
            raise DaemonGone(f"the daemon's last heartbeat is {age / 1e6:.0f} ms old: it is gone or stalled")

    def estop(self):
        """Asks the daemon to latch its e-stop."""
        self.command.notify_with_custom_event_id(iox2.EventId.new(COMMAND["ESTOP"]))

    def reset_estop(self):
        """Asks the daemon to clear its e-stop (an operator's decision)."""
        self.command.notify_with_custom_event_id(iox2.EventId.new(COMMAND["RESET_ESTOP"]))


def connect(prefix="m2tok", timeout=30.0, owner=True):
    """A Client, retrying while the daemon is still starting or a dead owner's slot is being reclaimed (the
    daemon's housekeeping does it within ~1 s); DaemonAbsent or OwnerTaken after `timeout` s."""
    end = time.monotonic() + timeout
    while True:
        try:
            return Client(prefix, owner)
        except (DaemonAbsent, OwnerTaken):
            if time.monotonic() > end:
                raise
            time.sleep(0.05)

