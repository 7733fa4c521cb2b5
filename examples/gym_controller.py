#!/usr/bin/env python3
"""Drives a real Gymnasium environment with actions from a gpmpc server.

    python examples/gym_controller.py --env Pendulum-v1 --episodes 2 --server http://127.0.0.1:50051

Every action comes from the service's Plan; every transition of an episode is streamed back
(StreamTransitions) when the episode ends, and the run fails if the server rejects any. Works
for any Gymnasium env with a Box action space of finite bounds; observations are flattened to
float32. Needs `pip install client/python gymnasium` (the repository's .venv has both after
scripts/setup-venv.sh and `.venv/bin/pip install ./client/python`).

Prints, one line each (the test suite parses these):
    session <id> name <name> created <true|false> obs_dim <n> action_dim <m>
    episode <i> return <R> steps <T> random_actions <k> model_version <v>
    latency plans <n> p50_ms <x> p99_ms <y> server_p50_ms <x> server_p99_ms <y> cut_short <k>
"latency" is the client's round trip of each Plan call (perf_counter around the call);
"server" is the planning time the server reported in each answer.

--model FILE imports a model file (`gpmpc export`, `sim-bridge run --export`) into a new
session instead of creating one: it serves frozen (no training; the transitions streamed back
are stored for later), and plans with explore=false. --best-effort-ms N gives every Plan an
N ms deadline that it answers by, whatever MPPI has finished ("cut_short" counts those).

--config FILE takes the agent configuration from the [agent] table of a TOML file in the
format of the repository's configs/<env>.toml (mode, planner, model, training); without it
the session runs the server's defaults (real-time mode, 800 seed steps).
"""

from __future__ import annotations

import argparse
import math
import sys
import time
import uuid

import grpc
import gymnasium as gym
import numpy as np

import gpmpc


def percentile(values, q):
    """The q-quantile (0..1) of values, nearest-rank."""
    if not values:
        return float("nan")
    s = sorted(values)
    k = min(len(s) - 1, max(0, math.ceil(q * len(s)) - 1))
    return s[k]


def load_agent_config(path):
    if path is None:
        return None
    try:
        import tomllib  # Python 3.11+
    except ModuleNotFoundError:  # pragma: no cover
        import tomli as tomllib
    with open(path, "rb") as f:
        doc = tomllib.load(f)
    return doc.get("agent", doc)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--env", default="Pendulum-v1", help="Gymnasium env id (Box actions)")
    ap.add_argument("--episodes", type=int, default=1)
    ap.add_argument("--server", default="http://127.0.0.1:50051", help="gpmpc server URL")
    ap.add_argument("--seed", type=int, default=0, help="session seed; env.reset(seed=S) on the first episode")
    ap.add_argument("--name", help="session name (default: gym-<env>-s<seed>-<random>)")
    ap.add_argument("--config", help="TOML with an [agent] table (configs/<env>.toml format)")
    ap.add_argument("--eval", action="store_true", help="plan with explore=false (no seeding, no noise)")
    ap.add_argument("--plan-timeout-ms", type=float, help="gRPC deadline of each Plan call")
    ap.add_argument("--max-steps", type=int, help="cut episodes at this many steps (truncated)")
    ap.add_argument("--model", help="import this model file and serve it frozen (implies --eval)")
    ap.add_argument("--best-effort-ms", type=float, help="best-effort deadline of each Plan call")
    args = ap.parse_args()
    if args.episodes < 1:
        ap.error("--episodes must be at least 1")

    env = gym.make(args.env)
    name = args.name or f"gym-{args.env}-s{args.seed}-{uuid.uuid4().hex[:8]}"
    config = load_agent_config(args.config)
    timeout = args.plan_timeout_ms / 1000.0 if args.plan_timeout_ms else None
    best_effort = args.best_effort_ms is not None
    if best_effort:
        timeout = args.best_effort_ms / 1000.0
    explore = not (args.eval or args.model)
    act_space = env.action_space
    obs_space = env.observation_space

    with gpmpc.Client(args.server) as client:
        if args.model:
            with open(args.model, "rb") as f:
                session = client.import_model(name, f.read())
        else:
            session = client.create_session_for_env(name, env, seed=args.seed, config=config)
        sid = session.session_id
        spec = gpmpc.env_spec(env)
        print(
            f"session {sid} name {name} created {str(session.created).lower()} "
            f"obs_dim {spec['observation_dim']} action_dim {len(spec['action_low'])}",
            flush=True,
        )

        round_trip_ms = []
        server_ms = []
        cut_short = 0
        for ep in range(args.episodes):
            raw_obs, _ = env.reset(seed=args.seed if ep == 0 else None)
            obs = gpmpc.flatten_observation(obs_space, raw_obs)
            transitions = []
            ret = 0.0
            random_actions = 0
            model_version = 0
            t = 0
            while True:
                t0 = time.perf_counter()
                plan = client.plan(sid, obs, episode_start=(t == 0), explore=explore, timeout=timeout, best_effort=best_effort)
                cut_short += int(plan.cut_short)
                round_trip_ms.append((time.perf_counter() - t0) * 1e3)
                server_ms.append(plan.planning_time_us / 1e3)
                random_actions += int(plan.random)
                model_version = plan.model_version

                action = np.asarray(plan.action, dtype=act_space.dtype).reshape(act_space.shape)
                raw_next, reward, terminated, truncated, _ = env.step(action)
                if args.max_steps is not None and t + 1 >= args.max_steps:
                    truncated = True
                next_obs = gpmpc.flatten_observation(obs_space, raw_next)
                reward = float(reward)
                ret += reward
                transitions.append(
                    gpmpc.Transition(
                        session_id=sid,
                        episode=ep,
                        step=t,
                        observation=obs,
                        action=plan.action,
                        reward=reward,
                        next_observation=next_obs,
                        terminated=bool(terminated),
                        truncated=bool(truncated),
                    )
                )
                obs = next_obs
                t += 1
                if terminated or truncated:
                    break

            summary = client.stream_transitions(transitions)
            if summary.accepted != len(transitions) or summary.rejected:
                print(
                    f"gym_controller: episode {ep}: the server accepted {summary.accepted} of "
                    f"{len(transitions)} transitions ({summary.rejected} rejected: {summary.first_rejection})",
                    file=sys.stderr,
                )
                return 1
            print(
                f"episode {ep} return {ret:.6f} steps {t} random_actions {random_actions} model_version {model_version}",
                flush=True,
            )

        print(
            f"latency plans {len(round_trip_ms)} "
            f"p50_ms {percentile(round_trip_ms, 0.5):.3f} p99_ms {percentile(round_trip_ms, 0.99):.3f} "
            f"server_p50_ms {percentile(server_ms, 0.5):.3f} server_p99_ms {percentile(server_ms, 0.99):.3f} "
            f"cut_short {cut_short}",
            flush=True,
        )
    env.close()
    return 0


if __name__ == "__main__":
    try:
        sys.exit(main())
    except grpc.RpcError as e:
        print(f"gym_controller: {e.code().name}: {e.details()}", file=sys.stderr)
        sys.exit(1)
    except ValueError as e:  # e.g. an env whose actions are not a bounded Box
        print(f"gym_controller: {e}", file=sys.stderr)
        sys.exit(2)
