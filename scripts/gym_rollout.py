#!/usr/bin/env python3
"""Replays given action sequences in real Gymnasium and prints what it returns, one JSON line
per reset and per step, for comparing the Rust environments against Gymnasium bit for bit.

stdin: {"env": "Pendulum-v1", "seed": S, "episodes": [[action, ...], ...],
        "float_format": "repr" | "hex"}   (float_format is optional, default "repr")
Each action is a list of numbers, passed to env.step as a float32 array (the dtype of the
env's action space, as the Rust side sends them). Episode 0 resets with seed S, later episodes
reset without a seed, so the generator stream continues as it does in a training run.

stdout:
  {"episode": i, "reset": [obs...]}
  {"episode": i, "t": t, "obs": [...], "reward": r, "terminated": b, "truncated": b}
with t counting from 0; MuJoCo envs add "qpos" and "qvel" to both kinds of line. Floats: "repr" prints JSON numbers (Python's json writes repr, which
round-trips exactly; float32 values are widened to Python floats first, which is exact);
"hex" prints float.hex() strings, for readers whose JSON float parsing is not correctly
rounded (serde_json's default is not).
"""
import json
import sys

import gymnasium as gym
import numpy as np


def main() -> int:
    req = json.load(sys.stdin)
    fmt = req.get("float_format", "repr")
    if fmt == "repr":
        enc = float
    elif fmt == "hex":
        enc = lambda x: float(x).hex()
    else:
        print(f"gym_rollout: unknown float_format {fmt!r}", file=sys.stderr)
        return 2

    env = gym.make(req["env"])
    dtype = env.action_space.dtype
    data = getattr(env.unwrapped, "data", None)  # MuJoCo envs only

    def with_state(line):
        if data is not None:
            line["qpos"] = [enc(x) for x in data.qpos]
            line["qvel"] = [enc(x) for x in data.qvel]
        return json.dumps(line) + "\n"

    out = sys.stdout
    for i, actions in enumerate(req["episodes"]):
        obs, _ = env.reset(seed=req["seed"] if i == 0 else None)
        out.write(with_state({"episode": i, "reset": [enc(x) for x in obs]}))
        for t, a in enumerate(actions):
            obs, reward, terminated, truncated, _ = env.step(np.asarray(a, dtype=dtype))
            out.write(with_state({
                "episode": i,
                "t": t,
                "obs": [enc(x) for x in obs],
                "reward": enc(reward),
                "terminated": bool(terminated),
                "truncated": bool(truncated),
            }))
    env.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
