"""Python client of the gpmpc planning service (`gpmpc.v1.Planner` over gRPC).

    import gymnasium as gym
    import gpmpc

    env = gym.make("Pendulum-v1")
    with gpmpc.Client("http://127.0.0.1:50051") as c:
        s = c.create_session_for_env("pendulum-0", env, seed=1)
        obs, _ = env.reset(seed=1)
        p = c.plan(s.session_id, obs, episode_start=True)

The generated stubs are `gpmpc.v1.planner_pb2` and `gpmpc.v1.planner_pb2_grpc` (made from
proto/gpmpc/v1/planner.proto when the package is built). Errors are `grpc.RpcError`s with the
server's status codes.
"""

from gpmpc.client import (
    AgentConfigLike,
    Client,
    CreatedSession,
    Losses,
    PlanResult,
    SessionStatus,
    SessionSummary,
    StreamSummary,
    Transition,
    agent_config,
    env_spec,
    flatten_observation,
)
from gpmpc.v1 import planner_pb2, planner_pb2_grpc

__version__ = "0.1.0"

__all__ = [
    "AgentConfigLike",
    "Client",
    "CreatedSession",
    "Losses",
    "PlanResult",
    "SessionStatus",
    "SessionSummary",
    "StreamSummary",
    "Transition",
    "agent_config",
    "env_spec",
    "flatten_observation",
    "planner_pb2",
    "planner_pb2_grpc",
]
