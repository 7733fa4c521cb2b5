//! Typed async client for the gpmpc planning service (`gpmpc.v1.Planner`) and the `gpmpc`
//! command-line tool.
//!
//! [`GpmpcClient`] wraps the generated [`proto::planner_client::PlannerClient`] over one
//! [`tonic::transport::Channel`]. It is cheap to [`Clone`]: every clone multiplexes its calls
//! over the same HTTP/2 connection, which is how the [`load`] generator drives many concurrent
//! callers.
//!
//! ```no_run
//! use std::time::Duration;
//! use gpmpc_client::{GpmpcClient, SessionSpec, proto};
//!
//! # async fn demo() -> Result<(), Box<dyn std::error::Error>> {
//! let mut client = GpmpcClient::connect("http://127.0.0.1:50051").await?;
//! let session = client
//!     .create_session(SessionSpec {
//!         name: "pendulum-0".into(),
//!         observation_dim: 3,
//!         action_dim: 1,
//!         action_low: vec![-2.0],
//!         action_high: vec![2.0],
//!         seed: 1,
//!         config: None, // the documented defaults
//!     })
//!     .await?;
//!
//! // One control step: plan, act, report the transition.
//! let obs = [1.0_f32, 0.0, 0.0];
//! let plan = client.plan(&session.session_id, &obs, true, true).await?;
//! println!("action {:?} (model v{})", plan.action, plan.model_version);
//!
//! let transitions = client.open_transition_stream();
//! transitions
//!     .send(proto::Transition {
//!         session_id: session.session_id.clone(),
//!         episode: 0,
//!         step: 0,
//!         observation: obs.to_vec(),
//!         action: plan.action.clone(),
//!         reward: -1.0,
//!         next_observation: vec![0.99, 0.1, 0.2],
//!         terminated: false,
//!         truncated: false,
//!     })
//!     .await?;
//! let summary = transitions.finish().await?;
//! assert_eq!(summary.accepted, 1);
//!
//! // A plan with a 50 ms gRPC deadline: DEADLINE_EXCEEDED if it cannot finish in time.
//! let req = proto::PlanRequest {
//!     session_id: session.session_id.clone(),
//!     observation: obs.to_vec(),
//!     ..Default::default()
//! };
//! let _ = client.plan_with(req, Some(Duration::from_millis(50))).await;
//! # Ok(())
//! # }
//! ```

use std::time::Duration;

use tokio::sync::mpsc;
use tokio::task::JoinHandle;
use tonic::service::interceptor::InterceptedService;
use tonic::transport::{Certificate, Channel, ClientTlsConfig, Endpoint};
use tonic::{Code, Status};

pub mod load;

/// The generated `gpmpc.v1` types and stubs.
pub use gpmpc_proto::v1 as proto;

use proto::planner_client::PlannerClient;
use proto::{
    AgentConfig, CreateSessionRequest, DeleteSessionRequest, EffectiveConfig, GetStatusRequest, ListSessionsRequest, PlanRequest, PlanResponse, SessionStatus,
    SessionSummary, StreamTransitionsResponse, Transition,
};

/// Connect timeout used by [`GpmpcClient::connect`].
pub const DEFAULT_CONNECT_TIMEOUT: Duration = Duration::from_secs(5);

/// Buffer (in transitions) of the channel behind [`GpmpcClient::open_transition_stream`].
pub const DEFAULT_TRANSITION_BUFFER: usize = 1024;

/// Errors of the client that are not a gRPC status returned by the server.
#[derive(Debug, thiserror::Error)]
pub enum ClientError {
    /// The server URL could not be parsed.
    #[error("invalid server URL {url:?}: {reason}")]
    InvalidUrl { url: String, reason: String },
    /// Connecting to the server failed (refused, timed out, ...).
    #[error("transport error: {0}")]
    Transport(#[from] tonic::transport::Error),
    /// The transition stream ended (the server answered or the call failed) before this
    /// transition could be sent; [`TransitionSender::finish`] gives the server's answer.
    #[error("transition stream closed")]
    StreamClosed,
    /// A call returned a gRPC error status.
    #[error("{}: {}", code_name(.0.code()), .0.message())]
    Rpc(#[from] Status),
    /// A client-side argument was invalid (e.g. a load run with zero concurrency).
    #[error("invalid argument: {0}")]
    InvalidArgument(String),
}

/// What [`GpmpcClient::create_session`] sends: one agent for one environment.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct SessionSpec {
    /// 1-128 chars of `[A-Za-z0-9._-]`; sessions are idempotent by name.
    pub name: String,
    pub observation_dim: u32,
    pub action_dim: u32,
    /// One bound per action dimension, `low < high`, finite.
    pub action_low: Vec<f32>,
    pub action_high: Vec<f32>,
    pub seed: u64,
    /// `None`: the documented defaults (the GP-TD-MPC reference configuration).
    pub config: Option<AgentConfig>,
}

impl From<SessionSpec> for CreateSessionRequest {
    fn from(s: SessionSpec) -> Self {
        CreateSessionRequest {
            name: s.name,
            observation_dim: s.observation_dim,
            action_dim: s.action_dim,
            action_low: s.action_low,
            action_high: s.action_high,
            seed: s.seed,
            config: s.config,
        }
    }
}

/// The answer of [`GpmpcClient::create_session`].
#[derive(Debug, Clone, PartialEq)]
pub struct CreatedSession {
    pub session_id: String,
    /// `false`: an existing session with the same name and spec was returned.
    pub created: bool,
    /// The configuration the session runs, every default filled in.
    pub config: Option<EffectiveConfig>,
}

/// How to reach a server that is secured: a bearer token sent with every call, and the CA
/// certificate (PEM) that signed the server's TLS certificate. An `https://` URL turns TLS
/// on; without `ca_cert_pem` the system's roots are trusted.
#[derive(Clone, Default)]
pub struct ConnectOptions {
    pub token: Option<String>,
    pub ca_cert_pem: Option<Vec<u8>>,
    /// Name the server's certificate must carry, when it is not the URL's host.
    pub tls_domain: Option<String>,
    /// `None`: [`DEFAULT_CONNECT_TIMEOUT`].
    pub connect_timeout: Option<Duration>,
}

impl std::fmt::Debug for ConnectOptions {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        // The token never appears in logs or error output.
        f.debug_struct("ConnectOptions")
            .field("token", &self.token.as_ref().map(|_| "<redacted>"))
            .field("ca_cert_pem", &self.ca_cert_pem.as_ref().map(|p| p.len()))
            .field("tls_domain", &self.tls_domain)
            .field("connect_timeout", &self.connect_timeout)
            .finish()
    }
}

impl ConnectOptions {
    /// Reads `GPMPC_TOKEN` and `GPMPC_CA_CERT` (a path to a PEM file), where set.
    pub fn from_env() -> Result<Self, ClientError> {
        let token = std::env::var("GPMPC_TOKEN").ok().filter(|t| !t.is_empty());
        let ca_cert_pem = match std::env::var("GPMPC_CA_CERT").ok().filter(|p| !p.is_empty()) {
            Some(path) => Some(read_ca(&path)?),
            None => None,
        };
        Ok(Self { token, ca_cert_pem, ..Default::default() })
    }
}

/// Reads a PEM CA certificate file, with the path in the error.
pub fn read_ca(path: impl AsRef<std::path::Path>) -> Result<Vec<u8>, ClientError> {
    let path = path.as_ref();
    std::fs::read(path).map_err(|e| ClientError::InvalidArgument(format!("CA certificate {}: {e}", path.display())))
}

/// Adds `authorization: Bearer <token>` to every call (nothing without a token).
#[derive(Clone, Default)]
pub struct BearerToken(Option<tonic::metadata::MetadataValue<tonic::metadata::Ascii>>);

impl BearerToken {
    pub fn new(token: Option<&str>) -> Result<Self, ClientError> {
        match token {
            None => Ok(Self(None)),
            Some(t) => {
                let mut v: tonic::metadata::MetadataValue<tonic::metadata::Ascii> =
                    format!("Bearer {t}").parse().map_err(|_| ClientError::InvalidArgument("token: must be visible ASCII".into()))?;
                v.set_sensitive(true);
                Ok(Self(Some(v)))
            }
        }
    }
}

impl std::fmt::Debug for BearerToken {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(if self.0.is_some() { "BearerToken(<redacted>)" } else { "BearerToken(none)" })
    }
}

impl tonic::service::Interceptor for BearerToken {
    fn call(&mut self, mut req: tonic::Request<()>) -> Result<tonic::Request<()>, Status> {
        if let Some(v) = &self.0 {
            req.metadata_mut().insert("authorization", v.clone());
        }
        Ok(req)
    }
}

/// The generated client over a channel that adds the bearer token.
pub type RawClient = PlannerClient<InterceptedService<Channel, BearerToken>>;

/// A typed client of the `gpmpc.v1.Planner` service. Clones share one channel.
#[derive(Debug, Clone)]
pub struct GpmpcClient {
    inner: RawClient,
}

impl GpmpcClient {
    /// Connects to `url` (e.g. `http://127.0.0.1:50051`; a URL without a scheme gets
    /// `http://`), with a [`DEFAULT_CONNECT_TIMEOUT`] and TCP_NODELAY.
    pub async fn connect(url: impl Into<String>) -> Result<Self, ClientError> {
        Self::connect_with_timeout(url, DEFAULT_CONNECT_TIMEOUT).await
    }

    /// [`connect`](Self::connect) with another connect timeout.
    pub async fn connect_with_timeout(url: impl Into<String>, connect_timeout: Duration) -> Result<Self, ClientError> {
        Self::connect_with(url, ConnectOptions { connect_timeout: Some(connect_timeout), ..Default::default() }).await
    }

    /// Connects with a token and/or TLS (an `https://` URL).
    pub async fn connect_with(url: impl Into<String>, options: ConnectOptions) -> Result<Self, ClientError> {
        let mut endpoint = endpoint(url)?.connect_timeout(options.connect_timeout.unwrap_or(DEFAULT_CONNECT_TIMEOUT)).tcp_nodelay(true);
        if endpoint.uri().scheme_str() == Some("https") {
            let mut tls = ClientTlsConfig::new();
            tls = match &options.ca_cert_pem {
                Some(pem) => tls.ca_certificate(Certificate::from_pem(pem)),
                None => tls.with_native_roots(),
            };
            if let Some(d) = &options.tls_domain {
                tls = tls.domain_name(d.clone());
            }
            endpoint = endpoint.tls_config(tls)?;
        } else if options.ca_cert_pem.is_some() {
            return Err(ClientError::InvalidArgument("a CA certificate was given for a plain-text URL; use https://".into()));
        }
        let token = BearerToken::new(options.token.as_deref())?;
        let channel = endpoint.connect().await?;
        Ok(Self { inner: PlannerClient::with_interceptor(channel, token) })
    }

    /// Wraps an existing channel (e.g. one built with [`Endpoint::connect_lazy`]).
    pub fn from_channel(channel: Channel) -> Self {
        Self::from_channel_with_token(channel, BearerToken::default())
    }

    /// Wraps an existing channel; every call carries `token`.
    pub fn from_channel_with_token(channel: Channel, token: BearerToken) -> Self {
        GpmpcClient { inner: PlannerClient::with_interceptor(channel, token) }
    }

    /// The generated client, for calls this wrapper does not cover.
    pub fn inner(&mut self) -> &mut RawClient {
        &mut self.inner
    }

    pub fn into_inner(self) -> RawClient {
        self.inner
    }

    /// Creates (or, same name and spec, returns) a session.
    pub async fn create_session(&mut self, spec: SessionSpec) -> Result<CreatedSession, Status> {
        let r = self.inner.create_session(CreateSessionRequest::from(spec)).await?.into_inner();
        Ok(CreatedSession { session_id: r.session_id, created: r.created, config: r.config })
    }

    /// Plans one action for `observation`, without a deadline.
    pub async fn plan(&mut self, session_id: &str, observation: &[f32], episode_start: bool, explore: bool) -> Result<PlanResponse, Status> {
        let req = PlanRequest { session_id: session_id.to_owned(), observation: observation.to_vec(), episode_start, explore, ..Default::default() };
        self.plan_with(req, None).await
    }

    /// Plans one action that arrives by `deadline` whatever happens: MPPI stops in time and
    /// the answer is the best of what it finished (`cut_short` says so), or the policy's
    /// action when no iteration finished.
    pub async fn plan_best_effort(
        &mut self,
        session_id: &str,
        observation: &[f32],
        episode_start: bool,
        explore: bool,
        deadline: Duration,
    ) -> Result<PlanResponse, Status> {
        let req = PlanRequest {
            session_id: session_id.to_owned(),
            observation: observation.to_vec(),
            episode_start,
            explore,
            on_deadline: proto::OnDeadline::BestEffort as i32,
            ..Default::default()
        };
        self.plan_with(req, Some(deadline)).await
    }

    /// Plans with a full request and an optional gRPC deadline (`grpc-timeout`).
    ///
    /// When the deadline passes, tonic's client-side timer reports `CANCELLED "Timeout
    /// expired"` if it fires before the server's `DEADLINE_EXCEEDED` arrives; both are
    /// returned as `DEADLINE_EXCEEDED` here so that callers see one code for one cause.
    pub async fn plan_with(&mut self, req: PlanRequest, timeout: Option<Duration>) -> Result<PlanResponse, Status> {
        let mut request = tonic::Request::new(req);
        if let Some(t) = timeout {
            request.set_timeout(t);
        }
        match self.inner.plan(request).await {
            Ok(r) => Ok(r.into_inner()),
            Err(s) if timeout.is_some() => Err(normalize_deadline(s)),
            Err(s) => Err(s),
        }
    }

    /// Streams `transitions` in one client-streaming call and returns the server's tally.
    pub async fn stream_transitions(&mut self, transitions: impl IntoIterator<Item = Transition>) -> Result<StreamTransitionsResponse, Status> {
        let batch: Vec<Transition> = transitions.into_iter().collect();
        Ok(self.inner.stream_transitions(tokio_stream::iter(batch)).await?.into_inner())
    }

    /// Opens a long-lived transition stream: the call runs in a spawned task fed by a
    /// bounded channel ([`DEFAULT_TRANSITION_BUFFER`]). Must be called inside a tokio runtime.
    pub fn open_transition_stream(&self) -> TransitionSender {
        self.open_transition_stream_with_buffer(DEFAULT_TRANSITION_BUFFER)
    }

    /// [`open_transition_stream`](Self::open_transition_stream) with another buffer size
    /// (at least 1).
    pub fn open_transition_stream_with_buffer(&self, buffer: usize) -> TransitionSender {
        let (tx, rx) = mpsc::channel(buffer.max(1));
        let mut inner = self.inner.clone();
        let task =
            tokio::spawn(async move { inner.stream_transitions(tokio_stream::wrappers::ReceiverStream::new(rx)).await.map(tonic::Response::into_inner) });
        TransitionSender { tx, task }
    }

    /// The status of one session.
    pub async fn status(&mut self, session_id: &str) -> Result<SessionStatus, Status> {
        Ok(self.inner.get_status(GetStatusRequest { session_id: session_id.to_owned() }).await?.into_inner())
    }

    /// All sessions of the server.
    pub async fn list_sessions(&mut self) -> Result<Vec<SessionSummary>, Status> {
        Ok(self.inner.list_sessions(ListSessionsRequest {}).await?.into_inner().sessions)
    }

    /// Deletes one session.
    pub async fn delete_session(&mut self, session_id: &str) -> Result<(), Status> {
        self.inner.delete_session(DeleteSessionRequest { session_id: session_id.to_owned() }).await?;
        Ok(())
    }

    /// Plans for every observation at once (PlanBatch): each as an episode start.
    pub async fn plan_batch(&mut self, session_id: &str, observations: &[Vec<f32>], explore: bool) -> Result<Vec<PlanResponse>, Status> {
        let req = proto::PlanBatchRequest {
            session_id: session_id.to_owned(),
            observations: observations.iter().map(|o| proto::Observation { values: o.clone() }).collect(),
            explore,
        };
        Ok(self.inner.plan_batch(req).await?.into_inner().plans)
    }

    /// The model the session serves, as one model file (safetensors; see ExportModel).
    pub async fn export_model(&mut self, session_id: &str) -> Result<Vec<u8>, Status> {
        let mut stream = self.inner.export_model(proto::ExportModelRequest { session_id: session_id.to_owned() }).await?.into_inner();
        let mut bytes = Vec::new();
        while let Some(chunk) = stream.message().await? {
            bytes.extend_from_slice(&chunk.data);
        }
        Ok(bytes)
    }

    /// Creates a session named `name` serving the exported model file `bytes` (frozen).
    pub async fn import_model(&mut self, name: &str, bytes: &[u8]) -> Result<CreatedSession, Status> {
        // Well under the server's message limit (1 MiB by default, limits.max_message_bytes).
        const CHUNK: usize = 64 << 10;
        let mut chunks: Vec<proto::ImportModelChunk> = bytes.chunks(CHUNK).map(|c| proto::ImportModelChunk { name: String::new(), data: c.to_vec() }).collect();
        if chunks.is_empty() {
            chunks.push(proto::ImportModelChunk::default());
        }
        chunks[0].name = name.to_owned();
        let r = self.inner.import_model(tokio_stream::iter(chunks)).await?.into_inner();
        Ok(CreatedSession { session_id: r.session_id, created: r.created, config: r.config })
    }

    /// Changes what may change while the session serves: the planner fields and the mode set
    /// in `changes` (see UpdateSession); returns the settings it now runs.
    pub async fn update_session(&mut self, session_id: &str, changes: proto::AgentConfig) -> Result<proto::EffectiveConfig, Status> {
        let r = self.inner.update_session(proto::UpdateSessionRequest { session_id: session_id.to_owned(), config: Some(changes) }).await?.into_inner();
        r.config.ok_or_else(|| Status::internal("UpdateSession answered without the settings"))
    }
}

/// The sending half of a transition stream opened by
/// [`GpmpcClient::open_transition_stream`].
///
/// Dropping it without [`finish`](Self::finish) still ends the stream cleanly (every
/// transition already sent is delivered), but the server's tally is lost.
#[derive(Debug)]
pub struct TransitionSender {
    tx: mpsc::Sender<Transition>,
    task: JoinHandle<Result<StreamTransitionsResponse, Status>>,
}

impl TransitionSender {
    /// Queues one transition; waits while the buffer is full. [`ClientError::StreamClosed`]
    /// when the call has already ended; [`finish`](Self::finish) then says why.
    pub async fn send(&self, transition: Transition) -> Result<(), ClientError> {
        self.tx.send(transition).await.map_err(|_| ClientError::StreamClosed)
    }

    /// Ends the stream and waits for the server's tally.
    pub async fn finish(self) -> Result<StreamTransitionsResponse, Status> {
        let TransitionSender { tx, task } = self;
        drop(tx);
        match task.await {
            Ok(r) => r,
            Err(e) => Err(Status::internal(format!("transition stream task failed: {e}"))),
        }
    }
}

/// Builds the endpoint for `url`, adding `http://` when no scheme is given.
fn endpoint(url: impl Into<String>) -> Result<Endpoint, ClientError> {
    let url = url.into();
    let trimmed = url.trim();
    if trimmed.is_empty() {
        return Err(ClientError::InvalidUrl { url, reason: "empty".into() });
    }
    let full = if trimmed.contains("://") || trimmed.starts_with("unix:") { trimmed.to_owned() } else { format!("http://{trimmed}") };
    let endpoint = Endpoint::from_shared(full).map_err(|e| ClientError::InvalidUrl { url: url.clone(), reason: error_chain(&e) })?;
    if endpoint.uri().host().is_none() && !url.trim().starts_with("unix:") {
        return Err(ClientError::InvalidUrl { url, reason: "no host".into() });
    }
    Ok(endpoint)
}

fn error_chain(e: &dyn std::error::Error) -> String {
    let mut s = e.to_string();
    let mut src = e.source();
    while let Some(inner) = src {
        s.push_str(": ");
        s.push_str(&inner.to_string());
        src = inner.source();
    }
    s
}

/// The message of a `DEADLINE_EXCEEDED` that the client's own timer raised, not the server.
pub const CLIENT_TIMER_MESSAGE: &str = "deadline exceeded (client-side timer)";

/// tonic's client-side deadline timer answers `CANCELLED "Timeout expired"`; map it to the
/// `DEADLINE_EXCEEDED` the server would have sent.
fn normalize_deadline(s: Status) -> Status {
    if s.code() == Code::Cancelled && s.message() == "Timeout expired" {
        Status::deadline_exceeded(CLIENT_TIMER_MESSAGE)
    } else {
        s
    }
}

/// The canonical upper-case name of a gRPC code (`DEADLINE_EXCEEDED`).
pub fn code_name(code: Code) -> &'static str {
    #[allow(unreachable_patterns)]
    match code {
        Code::Ok => "OK",
        Code::Cancelled => "CANCELLED",
        Code::Unknown => "UNKNOWN",
        Code::InvalidArgument => "INVALID_ARGUMENT",
        Code::DeadlineExceeded => "DEADLINE_EXCEEDED",
        Code::NotFound => "NOT_FOUND",
        Code::AlreadyExists => "ALREADY_EXISTS",
        Code::PermissionDenied => "PERMISSION_DENIED",
        Code::ResourceExhausted => "RESOURCE_EXHAUSTED",
        Code::FailedPrecondition => "FAILED_PRECONDITION",
        Code::Aborted => "ABORTED",
        Code::OutOfRange => "OUT_OF_RANGE",
        Code::Unimplemented => "UNIMPLEMENTED",
        Code::Internal => "INTERNAL",
        Code::Unavailable => "UNAVAILABLE",
        Code::DataLoss => "DATA_LOSS",
        Code::Unauthenticated => "UNAUTHENTICATED",
        _ => "UNKNOWN",
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn endpoint_adds_scheme() {
        let e = endpoint("127.0.0.1:50051").unwrap();
        assert_eq!(e.uri().scheme_str(), Some("http"));
        assert_eq!(e.uri().port_u16(), Some(50051));
        let e = endpoint("http://localhost:1").unwrap();
        assert_eq!(e.uri().host(), Some("localhost"));
    }

    #[test]
    fn endpoint_rejects_garbage() {
        assert!(matches!(endpoint(""), Err(ClientError::InvalidUrl { .. })));
        assert!(matches!(endpoint("http://exa mple:1"), Err(ClientError::InvalidUrl { .. })));
    }

    #[test]
    fn deadline_normalisation() {
        let s = normalize_deadline(Status::cancelled("Timeout expired"));
        assert_eq!(s.code(), Code::DeadlineExceeded);
        let s = normalize_deadline(Status::cancelled("other"));
        assert_eq!(s.code(), Code::Cancelled);
    }

    #[test]
    fn code_names() {
        assert_eq!(code_name(Code::DeadlineExceeded), "DEADLINE_EXCEEDED");
        assert_eq!(code_name(Code::Unavailable), "UNAVAILABLE");
    }

    #[test]
    fn spec_into_request() {
        let r = CreateSessionRequest::from(SessionSpec {
            name: "a".into(),
            observation_dim: 3,
            action_dim: 1,
            action_low: vec![-2.0],
            action_high: vec![2.0],
            seed: 7,
            config: None,
        });
        assert_eq!((r.name.as_str(), r.observation_dim, r.action_dim, r.seed), ("a", 3, 1, 7));
    }

    #[tokio::test]
    async fn connect_refused_is_transport_error() {
        // Port 1 on localhost: nothing listens there.
        let r = GpmpcClient::connect_with_timeout("http://127.0.0.1:1", Duration::from_millis(500)).await;
        assert!(matches!(r, Err(ClientError::Transport(_))), "{r:?}");
    }
}
