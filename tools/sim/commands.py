"""Joint-command shaping for the scripted demonstrations (no simulator imports, so the test
command can check it in the main venv)."""
import numpy as np


def blend_start(commands, steps):
    """Joint commands whose first `steps` rows move from row 0 (the home pose) into the
    trajectory along a smoothstep (zero velocity at the home pose, the trajectory's own at
    the end); the grippers are left as commanded."""
    out = commands.copy()
    n = min(steps, len(commands))
    x = np.arange(n) / steps
    w = (x * x * (3 - 2 * x))[:, None]
    arm = np.ones(commands.shape[1], bool)
    arm[[6, 13]] = False
    out[:n, arm] = commands[0, arm] + w * (commands[:n, arm] - commands[0, arm])
    return out


class NearestTickExpert:
    """A scripted demonstration as an expert that answers any joint state: the chunk of the
    demonstration's absolute commands `act[t:t+k]` from the tick `t` whose measured joints
    `qd[t]` are nearest the state asked about (rad, Euclidean over all 14 joints).

    The search runs from the previous answer's tick up to 2k ticks ahead, so the expert
    moves forward through the task and never back to an earlier phase whose pose happens to
    be close; within that window the latest tick less than `slack` rad farther than the
    nearest wins, so the demonstration's waits (a gripper closing, the arms still) do not
    hold it at the wait's first tick. A chunk that fell short is continued from where the
    arm is, not caught up by the clock: the re-planned row of `replay_chunks` (8 of 10
    demonstrations solved through the tokenizer) and the labeller of `closed_loop --dagger`.

    With `return_ticks` H > 0 the answer does not jump back to the demonstrated pose: the
    demonstrated motion is replayed from where the arm is, its offset from the path
    (`q0 − qd[t]`, arm joints) shrinking linearly to nothing over H ticks, by at most
    `max_return` rad per joint over a chunk. A policy's states can lie a radian off the
    demonstration (a wrist turned against the forearm's roll); a one-chunk jump there is
    neither what the tokenizer encodes nor a motion to teach."""

    def __init__(self, act, qd, k, slack=0.005, return_ticks=0, max_return=np.inf):
        if len(act) != len(qd) or len(act) < k:
            raise ValueError(f"NearestTickExpert: {len(act)} commands, {len(qd)} joint states, chunk {k}")
        self.act, self.qd, self.k, self.slack = np.asarray(act), np.asarray(qd), k, slack
        self.return_ticks, self.max_return = return_ticks, max_return
        self.last = 0

    def __call__(self, q0):
        """(tick, [k, 14] absolute commands) for the measured joints `q0`."""
        lo = self.last
        hi = max(lo + 1, min(len(self.act) - self.k + 1, lo + 2 * self.k + 1))
        dist = np.linalg.norm(self.qd[lo:hi] - np.asarray(q0), axis=1)
        t = lo + int(np.nonzero(dist <= dist.min() + self.slack)[0][-1])
        self.last = t
        chunk = self.act[t:t + self.k]
        if self.return_ticks:
            off = np.asarray(q0, np.float64) - self.qd[t]
            off[[6, 13]] = 0.0  # grippers follow the demonstration's commands
            i = np.arange(1, self.k + 1)[:, None]
            cap = self.max_return * i / self.k
            chunk = chunk + off - np.clip(off * np.minimum(1.0, i / self.return_ticks), -cap, cap)
        return t, chunk
