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
