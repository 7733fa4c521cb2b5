"""A thin typed wrapper over the generated `gpmpc.v1.Planner` stub.

Every call is one gRPC call; a failed call raises the `grpc.RpcError` the server answered
(`err.code()` is a `grpc.StatusCode`, `err.details()` names the field), never a wrapped error.
Client-side mistakes that never reach the server (an action space without finite bounds, an
unknown configuration key) raise `ValueError`.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass, field
from typing import Any, Iterable, Iterator, List, Mapping, Optional, Sequence, Union

import grpc
from google.protobuf import json_format

from gpmpc.v1 import planner_pb2 as pb
from gpmpc.v1 import planner_pb2_grpc as pb_grpc

__all__ = [
    "Client",
    "CreatedSession",
    "PlanResult",
    "StreamSummary",
    "Transition",
    "Losses",
    "SessionStatus",
    "SessionSummary",
    "AgentConfigLike",
    "agent_config",
    "env_spec",
    "flatten_observation",
]

#: What `config=` accepts: a generated `AgentConfig`, or a mapping in the shape of the
#: `[agent]` table of the repository's configs/<env>.toml, e.g.
#: `{"mode": "lockstep", "planner": {"num_samples": 64}, "training": {"seed_steps": 200}}`.
AgentConfigLike = Union[pb.AgentConfig, Mapping[str, Any], None]

_MODES = {"realtime": "MODE_REALTIME", "lockstep": "MODE_LOCKSTEP", "frozen": "MODE_FROZEN", "unspecified": "MODE_UNSPECIFIED"}


def agent_config(config: AgentConfigLike) -> Optional[pb.AgentConfig]:
    """Converts `config` to the generated `AgentConfig` (None stays None: server defaults).

    Unknown keys raise ValueError; values the server finds invalid come back from
    CreateSession as INVALID_ARGUMENT."""
    if config is None or isinstance(config, pb.AgentConfig):
        return config
    if not isinstance(config, Mapping):
        raise ValueError(f"config: expected an AgentConfig or a mapping, got {type(config).__name__}")
    d = dict(config)
    mode = d.get("mode")
    if isinstance(mode, str):
        d["mode"] = _MODES.get(mode.lower(), mode)
    try:
        return json_format.ParseDict(d, pb.AgentConfig())
    except json_format.ParseError as e:
        raise ValueError(f"config: {e}") from None


def _floats(values: Any) -> List[float]:
    """A flat list of floats from a sequence or an array of any shape (as float32 would hold)."""
    if hasattr(values, "__array__") or hasattr(values, "shape"):
        import numpy as np  # only arrays need numpy

        return np.asarray(values, dtype=np.float32).ravel().tolist()
    return [float(v) for v in values]


# ---------------------------------------------------------------------------------------------
# Gymnasium spaces (gymnasium itself is imported only when a non-Box space needs flattening)


def _is_box(space: Any) -> bool:
    return type(space).__name__ == "Box" and hasattr(space, "low") and hasattr(space, "shape")


def _observation_dim(space: Any) -> int:
    if _is_box(space):
        return int(math.prod(space.shape)) if space.shape else 1
    from gymnasium import spaces

    return int(spaces.flatdim(space))


def flatten_observation(space: Any, obs: Any) -> List[float]:
    """`obs` of the observation space `space`, flattened to float32 values (a Box's row-major
    order; any other space through gymnasium.spaces.flatten)."""
    if not _is_box(space):
        from gymnasium import spaces

        obs = spaces.flatten(space, obs)
    return _floats(obs)


def env_spec(env: Any) -> dict:
    """observation_dim, action_low and action_high of a Gymnasium env (or anything with
    `observation_space` and `action_space`). The action space must be a Box with finite bounds."""
    act = env.action_space
    if not _is_box(act):
        raise ValueError(f"action_space: gpmpc plans continuous actions, needs a Box, got {act}")
    low, high = _floats(act.low), _floats(act.high)
    for i, (lo, hi) in enumerate(zip(low, high)):
        if not (math.isfinite(lo) and math.isfinite(hi)):
            raise ValueError(f"action_space: bound {i} is not finite ({lo}, {hi}); gpmpc needs finite bounds")
    return {
        "observation_dim": _observation_dim(env.observation_space),
        "action_low": low,
        "action_high": high,
    }


# ---------------------------------------------------------------------------------------------
# Typed results


@dataclass(frozen=True)
class CreatedSession:
    session_id: str
    #: False: an existing session with the same name and spec was returned.
    created: bool
    #: The configuration the session runs, every default filled in (generated EffectiveConfig).
    config: pb.EffectiveConfig


@dataclass(frozen=True)
class PlanResult:
    #: One value per action dimension, inside the session's bounds.
    action: List[float]
    #: 0: the model is untrained.
    model_version: int
    planning_time_us: int
    value_estimate: float
    #: True while seeding: the action was drawn uniformly.
    random: bool
    #: The whole chosen sequence, horizon x action_dim row-major (only `action` while seeding).
    action_sequence: List[float] = field(default_factory=list)
    #: The model's predictions along it: horizon x obs_dim states, horizon rewards.
    predicted_states: List[float] = field(default_factory=list)
    predicted_rewards: List[float] = field(default_factory=list)
    #: MPPI iterations finished; `cut_short`: a best-effort plan stopped early.
    iterations: int = 0
    cut_short: bool = False

    @classmethod
    def from_proto(cls, r: pb.PlanResponse) -> "PlanResult":
        return cls(
            action=list(r.action),
            model_version=r.model_version,
            planning_time_us=r.planning_time_us,
            value_estimate=r.value_estimate,
            random=r.random,
            action_sequence=list(r.action_sequence),
            predicted_states=list(r.predicted_states),
            predicted_rewards=list(r.predicted_rewards),
            iterations=r.iterations,
            cut_short=r.cut_short,
        )


@dataclass
class Transition:
    """One observed step; `observation`/`next_observation` flattened, `action` as planned."""

    session_id: str
    episode: int
    step: int
    observation: Sequence[float]
    action: Sequence[float]
    reward: float
    next_observation: Sequence[float]
    terminated: bool = False
    truncated: bool = False

    def to_proto(self) -> pb.Transition:
        return pb.Transition(
            session_id=self.session_id,
            episode=int(self.episode),
            step=int(self.step),
            observation=_floats(self.observation),
            action=_floats(self.action),
            reward=float(self.reward),
            next_observation=_floats(self.next_observation),
            terminated=bool(self.terminated),
            truncated=bool(self.truncated),
        )


@dataclass(frozen=True)
class StreamSummary:
    accepted: int
    rejected: int
    #: Empty when nothing was rejected.
    first_rejection: str


@dataclass(frozen=True)
class Losses:
    reward: float
    value: float
    dynamics: float
    policy: float


@dataclass(frozen=True)
class SessionStatus:
    session_id: str
    name: str
    model_version: int
    transitions_stored: int
    updates_done: int
    updates_due: int
    latest_losses: Optional[Losses]
    plan_latency_p50_us: int
    plan_latency_p99_us: int
    plans_served: int
    #: "MODE_REALTIME" or "MODE_LOCKSTEP".
    mode: str
    observation_dim: int
    action_dim: int
    #: "seeding", "training", "idle" or "failed: <why>".
    trainer_state: str

    @classmethod
    def from_proto(cls, s: pb.SessionStatus) -> "SessionStatus":
        losses = None
        if s.HasField("latest_losses"):
            l = s.latest_losses
            losses = Losses(reward=l.reward, value=l.value, dynamics=l.dynamics, policy=l.policy)
        return cls(
            session_id=s.session_id,
            name=s.name,
            model_version=s.model_version,
            transitions_stored=s.transitions_stored,
            updates_done=s.updates_done,
            updates_due=s.updates_due,
            latest_losses=losses,
            plan_latency_p50_us=s.plan_latency_p50_us,
            plan_latency_p99_us=s.plan_latency_p99_us,
            plans_served=s.plans_served,
            mode=pb.Mode.Name(s.mode),
            observation_dim=s.observation_dim,
            action_dim=s.action_dim,
            trainer_state=s.trainer_state,
        )


@dataclass(frozen=True)
class SessionSummary:
    session_id: str
    name: str
    observation_dim: int
    action_dim: int
    model_version: int
    transitions_stored: int


TransitionLike = Union[Transition, pb.Transition, Mapping[str, Any]]


def _transition_proto(t: TransitionLike) -> pb.Transition:
    if isinstance(t, pb.Transition):
        return t
    if isinstance(t, Transition):
        return t.to_proto()
    if isinstance(t, Mapping):
        return Transition(**t).to_proto()
    raise TypeError(f"stream_transitions: expected a Transition, got {type(t).__name__}")


# ---------------------------------------------------------------------------------------------
# The client


def _target(url: str) -> tuple:
    """(host:port, secure) from `http://host:port`, `https://host:port` or `host:port`."""
    if url.startswith("http://"):
        return url[len("http://"):].rstrip("/"), False
    if url.startswith("https://"):
        return url[len("https://"):].rstrip("/"), True
    return url.rstrip("/"), False


class _BearerToken(grpc.UnaryUnaryClientInterceptor, grpc.StreamUnaryClientInterceptor):
    """Adds `authorization: Bearer <token>` to every call (the server's token check)."""

    def __init__(self, token: str):
        self._header = ("authorization", f"Bearer {token}")

    def _with_token(self, details):
        metadata = list(details.metadata or []) + [self._header]
        return details._replace(metadata=metadata) if hasattr(details, "_replace") else _Details(details, metadata)

    def intercept_unary_unary(self, continuation, details, request):
        return continuation(self._with_token(details), request)

    def intercept_stream_unary(self, continuation, details, request_iterator):
        return continuation(self._with_token(details), request_iterator)


class _Details(grpc.ClientCallDetails):
    def __init__(self, d, metadata):
        self.method, self.timeout, self.credentials = d.method, d.timeout, d.credentials
        self.wait_for_ready, self.compression = getattr(d, "wait_for_ready", None), getattr(d, "compression", None)
        self.metadata = metadata


class Client:
    """A client of one gpmpc server. `url`: `http://127.0.0.1:50051` or `127.0.0.1:50051`
    (plaintext), `https://...` (TLS: with the system roots, or the CA certificate in the PEM
    file `ca_cert`).

    `token`: the bearer token of a server that requires one. Both default to the environment
    (`GPMPC_TOKEN`, `GPMPC_CA_CERT`), as for the `gpmpc` command-line tool.

    The channel connects lazily; a call to an unreachable server raises UNAVAILABLE. Use it as
    a context manager, or call close()."""

    def __init__(
        self,
        url: str,
        *,
        options: Optional[Sequence[tuple]] = None,
        token: Optional[str] = None,
        ca_cert: Optional[str] = None,
    ):
        target, secure = _target(url)
        opts = list(options or [])
        token = token if token is not None else (os.environ.get("GPMPC_TOKEN") or None)
        ca_cert = ca_cert if ca_cert is not None else (os.environ.get("GPMPC_CA_CERT") or None)
        if secure:
            roots = None
            if ca_cert:
                with open(ca_cert, "rb") as f:
                    roots = f.read()
            creds = grpc.ssl_channel_credentials(root_certificates=roots)
            self._channel = grpc.secure_channel(target, creds, options=opts)
        else:
            if ca_cert:
                raise ValueError("a CA certificate was given for a plain-text URL; use https://")
            self._channel = grpc.insecure_channel(target, options=opts)
        self.url = url
        channel = self._channel
        if token:
            channel = grpc.intercept_channel(channel, _BearerToken(token))
        #: The generated stub, for calls this wrapper does not cover.
        self.stub = pb_grpc.PlannerStub(channel)

    # -- lifecycle

    def wait_ready(self, timeout: float = 5.0) -> None:
        """Blocks until the channel is connected; grpc.FutureTimeoutError after `timeout` s."""
        grpc.channel_ready_future(self._channel).result(timeout=timeout)

    def close(self) -> None:
        self._channel.close()

    def __enter__(self) -> "Client":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # -- sessions

    def create_session(
        self,
        name: str,
        observation_dim: int,
        action_low: Sequence[float],
        action_high: Sequence[float],
        seed: int = 0,
        config: AgentConfigLike = None,
        timeout: Optional[float] = None,
    ) -> CreatedSession:
        """Creates (or, same name and spec, returns) a session. ALREADY_EXISTS: the name is
        taken by another spec; INVALID_ARGUMENT: a field (named in details()) is invalid."""
        low, high = _floats(action_low), _floats(action_high)
        req = pb.CreateSessionRequest(
            name=name,
            observation_dim=int(observation_dim),
            action_dim=len(low),
            action_low=low,
            action_high=high,
            seed=int(seed),
        )
        cfg = agent_config(config)
        if cfg is not None:
            req.config.CopyFrom(cfg)
        r = self.stub.CreateSession(req, timeout=timeout)
        return CreatedSession(session_id=r.session_id, created=r.created, config=r.config)

    def create_session_for_env(
        self,
        name: str,
        env: Any,
        seed: int,
        config: AgentConfigLike = None,
        timeout: Optional[float] = None,
    ) -> CreatedSession:
        """A session for a Gymnasium env: the observation dimension from its (flattened)
        observation space, the bounds from its Box action space."""
        spec = env_spec(env)
        return self.create_session(name, seed=seed, config=config, timeout=timeout, **spec)

    def status(self, session_id: str, timeout: Optional[float] = None) -> SessionStatus:
        return SessionStatus.from_proto(
            self.stub.GetStatus(pb.GetStatusRequest(session_id=session_id), timeout=timeout)
        )

    def list_sessions(self, timeout: Optional[float] = None) -> List[SessionSummary]:
        r = self.stub.ListSessions(pb.ListSessionsRequest(), timeout=timeout)
        return [
            SessionSummary(
                session_id=s.session_id,
                name=s.name,
                observation_dim=s.observation_dim,
                action_dim=s.action_dim,
                model_version=s.model_version,
                transitions_stored=s.transitions_stored,
            )
            for s in r.sessions
        ]

    def delete_session(self, session_id: str, timeout: Optional[float] = None) -> None:
        self.stub.DeleteSession(pb.DeleteSessionRequest(session_id=session_id), timeout=timeout)

    def export_model(self, session_id: str, timeout: Optional[float] = None) -> bytes:
        """The model the session serves, as one model file (bytes; write it to a file)."""
        return b"".join(c.data for c in self.stub.ExportModel(pb.ExportModelRequest(session_id=session_id), timeout=timeout))

    def import_model(self, name: str, data: bytes, timeout: Optional[float] = None) -> CreatedSession:
        """Creates a session named `name` serving the exported model file `data` (frozen)."""
        chunk = 64 << 10  # well under the server's message limit (1 MiB by default)

        def requests() -> Iterator[pb.ImportModelChunk]:
            yield pb.ImportModelChunk(name=name, data=data[:chunk])
            for i in range(chunk, len(data), chunk):
                yield pb.ImportModelChunk(data=data[i : i + chunk])

        r = self.stub.ImportModel(requests(), timeout=timeout)
        return CreatedSession(session_id=r.session_id, created=r.created, config=r.config)

    def update_session(self, session_id: str, config: AgentConfigLike, timeout: Optional[float] = None) -> pb.EffectiveConfig:
        """Changes what may change while the session serves (planner settings, mode
        "realtime" | "lockstep" | "frozen"); returns the settings it now runs."""
        r = self.stub.UpdateSession(pb.UpdateSessionRequest(session_id=session_id, config=agent_config(config)), timeout=timeout)
        return r.config

    # -- control

    def plan(
        self,
        session_id: str,
        obs: Any,
        episode_start: bool = False,
        explore: bool = True,
        timeout: Optional[float] = None,
        wait_for_transitions: Optional[int] = None,
        best_effort: bool = False,
    ) -> PlanResult:
        """One action for the (flattened) observation `obs`. `timeout` (seconds) is the gRPC
        deadline: a plan that cannot finish in time is DEADLINE_EXCEEDED, unless `best_effort`,
        which answers by the deadline with the best of what MPPI finished (`cut_short`).
        `wait_for_transitions` (lockstep sessions only) first waits until that many
        transitions are stored."""
        req = pb.PlanRequest(
            session_id=session_id,
            observation=_floats(obs),
            episode_start=bool(episode_start),
            explore=bool(explore),
            on_deadline=pb.ON_DEADLINE_BEST_EFFORT if best_effort else pb.ON_DEADLINE_ERROR,
        )
        if wait_for_transitions is not None:
            req.wait_for_transitions = int(wait_for_transitions)
        return PlanResult.from_proto(self.stub.Plan(req, timeout=timeout))

    def plan_batch(self, session_id: str, observations: Iterable[Any], explore: bool = True, timeout: Optional[float] = None) -> List[PlanResult]:
        """One plan per (flattened) observation, computed together on the session's model;
        each as an episode start (no warm start)."""
        req = pb.PlanBatchRequest(session_id=session_id, observations=[pb.Observation(values=_floats(o)) for o in observations], explore=bool(explore))
        return [PlanResult.from_proto(p) for p in self.stub.PlanBatch(req, timeout=timeout).plans]

    def stream_transitions(
        self, transitions: Iterable[TransitionLike], timeout: Optional[float] = None
    ) -> StreamSummary:
        """Sends every transition of `transitions` on one client stream and returns the
        server's count once the iterable is exhausted: each valid transition is stored, each
        invalid one counted as rejected (with the first reason)."""

        def requests() -> Iterator[pb.Transition]:
            for t in transitions:
                yield _transition_proto(t)

        r = self.stub.StreamTransitions(requests(), timeout=timeout)
        return StreamSummary(accepted=r.accepted, rejected=r.rejected, first_rejection=r.first_rejection)
