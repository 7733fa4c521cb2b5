#!/usr/bin/env python3
"""Gymnasium's own stepping rate, for `sim-bridge bench-envs` to print beside the Rust envs'.

argv: STEPS REPEATS ENV_ID...   stdout: one JSON line per env
  {"env": id, "steps": n, "cpu_s": [...], "wall_s": [...]}
Each repeat: gym.make(id), actions presampled from the seeded action space (float32, in the box),
reset(seed=0), then STEPS steps, reset on terminated or truncated; only the stepping loop (and its
resets) is timed. CPU time is the process's (time.process_time), since the machine is shared.
MuJoCo envs also get "physics_cpu_s": the same actions through `data.ctrl[:] = a;
mujoco.mj_step(model, data, nstep=frame_skip)` alone (no Python env logic, no resets), the
bound for any env built on the same libmujoco.
"""
import json
import sys
import time

import gymnasium as gym
import mujoco


def main() -> int:
    steps, repeats = int(sys.argv[1]), int(sys.argv[2])
    for env_id in sys.argv[3:]:
        cpu, wall, physics = [], [], []
        for r in range(repeats):
            env = gym.make(env_id)
            env.action_space.seed(r)
            actions = [env.action_space.sample() for _ in range(steps)]
            env.reset(seed=0)
            c0, w0 = time.process_time(), time.perf_counter()
            for a in actions:
                _, _, terminated, truncated, _ = env.step(a)
                if terminated or truncated:
                    env.reset()
            cpu.append(time.process_time() - c0)
            wall.append(time.perf_counter() - w0)
            u = env.unwrapped
            if hasattr(u, "data"):
                u.reset(seed=0)
                model, data, n = u.model, u.data, u.frame_skip
                c0 = time.process_time()
                for a in actions:
                    data.ctrl[:] = a
                    mujoco.mj_step(model, data, nstep=n)
                physics.append(time.process_time() - c0)
            env.close()
        line = {"env": env_id, "steps": steps, "cpu_s": cpu, "wall_s": wall}
        if physics:
            line["physics_cpu_s"] = physics
        print(json.dumps(line), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
