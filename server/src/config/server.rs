//! The server process's settings (the TOML file `deploy/server.toml` documents): where it
//! listens, its limits (request sizes, admission, the cost budget of sessions, idle peers),
//! TLS, bearer tokens and durability. Every value is validated, and an error names its key.

use std::net::SocketAddr;
use std::path::PathBuf;
use std::time::Duration;

use serde::{Deserialize, Serialize};

use crate::cost::Budget;

/// Limits on what clients may ask for.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Limits {
    pub max_sessions: usize,
    pub max_observation_dim: usize,
    pub max_action_dim: usize,
    pub max_replay_capacity: usize,
    /// Largest gRPC message accepted, in bytes.
    pub max_message_bytes: usize,
    /// How long a lockstep plan without a deadline may wait for the trainer.
    #[serde(with = "secs")]
    pub lockstep_wait_limit: Duration,
    /// Plans admitted to the planning pool at once, queued or running, over all sessions;
    /// one more is refused at once with RESOURCE_EXHAUSTED instead of queuing without bound.
    pub max_queued_plans: usize,
    /// Plans of one session in flight at once (lockstep waits included), so that one
    /// session's flood cannot take every slot of the queue from the others.
    pub max_plans_per_session: usize,
    /// HTTP/2 streams (concurrent calls) per client connection.
    pub max_concurrent_streams: u32,
    /// Memory one session may need, estimated from its spec before it is created (replay at
    /// capacity, networks, GP caches and refit, planner workspace; see `cost`).
    pub max_session_bytes: u64,
    /// Memory all sessions together may need; past it CreateSession is RESOURCE_EXHAUSTED.
    pub max_total_bytes: u64,
    /// Floating-point operations one plan may take (with the GP correction).
    pub max_plan_flops: f64,
    /// Floating-point operations one gradient update may take (with its GP steps).
    pub max_update_flops: f64,
    /// Floating-point operations one GP refit may take with the replay full.
    pub max_refit_flops: f64,
    /// Floating-point operations initialising a session's networks may take.
    pub max_init_flops: f64,
    /// A StreamTransitions call with no message for this long is ended (what came before
    /// is stored and made durable). At least `lockstep_wait_limit`: a lockstep controller's
    /// stream is idle while it waits for a plan.
    #[serde(with = "secs")]
    pub stream_idle_timeout: Duration,
    /// A connection that sends nothing (no HTTP/2 preface, no TLS hello) for this long is
    /// closed.
    #[serde(with = "secs")]
    pub handshake_timeout: Duration,
    /// HTTP/2 pings to an idle connection at this interval; a peer that does not answer
    /// within `http2_keepalive_timeout` is dropped.
    #[serde(with = "secs")]
    pub http2_keepalive_interval: Duration,
    #[serde(with = "secs")]
    pub http2_keepalive_timeout: Duration,
    /// Connections open at once, over all clients; more are closed at accept.
    pub max_connections: usize,
    /// Connections open at once from one IP address.
    pub max_connections_per_ip: usize,
}

impl Limits {
    /// The cost budget of sessions these limits set.
    pub fn budget(&self) -> Budget {
        Budget {
            max_session_bytes: self.max_session_bytes,
            max_total_bytes: self.max_total_bytes,
            max_plan_flops: self.max_plan_flops,
            max_update_flops: self.max_update_flops,
            max_refit_flops: self.max_refit_flops,
            max_init_flops: self.max_init_flops,
        }
    }
}

mod secs {
    use serde::{Deserialize, Deserializer};
    use std::time::Duration;
    pub fn deserialize<'de, D: Deserializer<'de>>(d: D) -> Result<Duration, D::Error> {
        let s = f64::deserialize(d)?;
        match Duration::try_from_secs_f64(s) {
            Ok(d) if !d.is_zero() => Ok(d),
            _ => Err(serde::de::Error::custom("must be a positive, finite number of seconds")),
        }
    }
}

impl Default for Limits {
    fn default() -> Self {
        Self {
            max_sessions: 64,
            max_observation_dim: 1024,
            max_action_dim: 256,
            max_replay_capacity: 2_000_000,
            max_message_bytes: 1 << 20,
            lockstep_wait_limit: Duration::from_secs(600),
            max_queued_plans: 8,
            max_plans_per_session: 4,
            max_concurrent_streams: 128,
            max_session_bytes: 4 << 30,
            max_total_bytes: 8 << 30,
            max_plan_flops: 2e11,
            max_update_flops: 1e11,
            max_refit_flops: 4e12,
            max_init_flops: 2e10,
            stream_idle_timeout: Duration::from_secs(900),
            handshake_timeout: Duration::from_secs(10),
            http2_keepalive_interval: Duration::from_secs(30),
            http2_keepalive_timeout: Duration::from_secs(10),
            max_connections: 1024,
            max_connections_per_ip: 64,
        }
    }
}

/// A value that never appears in logs or `Debug` output (bearer tokens).
#[derive(Clone, PartialEq, Eq, Deserialize)]
#[serde(transparent)]
pub struct Secret(pub String);

impl std::fmt::Debug for Secret {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str("\"<redacted>\"")
    }
}

/// Serving over TLS (rustls): PEM files of the certificate chain and its private key.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TlsConfig {
    pub cert: PathBuf,
    pub key: PathBuf,
}

/// Bearer-token authentication of every RPC except `grpc.health.v1.Health`. Off while no
/// token is configured.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct AuthConfig {
    /// Tokens accepted (`authorization: Bearer <token>`).
    pub tokens: Vec<Secret>,
    /// An environment variable read at start for more tokens, comma-separated; a secret
    /// store can fill it without the tokens ever being written into the config file.
    pub tokens_env: String,
}

impl Default for AuthConfig {
    fn default() -> Self {
        Self { tokens: Vec::new(), tokens_env: "GPMPC_TOKENS".into() }
    }
}

impl AuthConfig {
    /// The file's tokens plus those in `tokens_env`, each checked (messages never quote a token).
    pub fn resolve(&self) -> anyhow::Result<Vec<Secret>> {
        let mut tokens = self.tokens.clone();
        for (i, t) in tokens.iter().enumerate() {
            check_token(&t.0).map_err(|why| anyhow::anyhow!("auth.tokens[{i}]: {why}"))?;
        }
        if let Ok(list) = std::env::var(&self.tokens_env) {
            for (i, t) in list.split(',').map(str::trim).filter(|t| !t.is_empty()).enumerate() {
                check_token(t).map_err(|why| anyhow::anyhow!("{} (token {i}): {why}", self.tokens_env))?;
                tokens.push(Secret(t.to_owned()));
            }
        }
        Ok(tokens)
    }
}

fn check_token(t: &str) -> Result<(), &'static str> {
    // Visible ASCII only, so that every token is a valid header value as it is.
    if t.len() < 16 || t.len() > 1024 || !t.bytes().all(|b| b.is_ascii_graphic()) {
        return Err("a token must be 16 to 1024 visible ASCII characters");
    }
    Ok(())
}

/// The server's configuration file (TOML); command-line flags override it.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ServerConfig {
    pub listen: SocketAddr,
    /// Threads of the planning pool (plans also split each rollout step over two of them).
    pub plan_threads: usize,
    /// Address of the Prometheus `/metrics` HTTP endpoint; none: not served.
    pub metrics_listen: Option<SocketAddr>,
    /// How far below the RPC threads the planning threads run (0..=19, added to the nice value
    /// the server started at, as `nice -n`; at most 19), so that answers (refusals above all)
    /// are not queued behind plans on saturated cores.
    pub plan_nice: i32,
    /// The same for the trainer threads of real-time sessions: below planning, so training
    /// yields to plans.
    pub trainer_nice: i32,
    pub limits: Limits,
    /// Where sessions are kept (transition logs, checkpoints) and restored from at start.
    /// Unset: in memory only, a restart loses every session.
    pub data_dir: Option<PathBuf>,
    pub durability: DurabilityConfig,
    pub tls: Option<TlsConfig>,
    pub auth: AuthConfig,
}

impl Default for ServerConfig {
    fn default() -> Self {
        Self {
            listen: ([127, 0, 0, 1], 50051).into(),
            plan_threads: 2,
            metrics_listen: None,
            plan_nice: 5,
            trainer_nice: 15,
            limits: Limits::default(),
            tls: None,
            auth: AuthConfig::default(),
            data_dir: None,
            durability: DurabilityConfig::default(),
        }
    }
}

impl ServerConfig {
    pub fn from_toml(text: &str) -> anyhow::Result<Self> {
        let cfg: ServerConfig = toml::from_str(text)?;
        cfg.validate()?;
        Ok(cfg)
    }

    /// Checks every value the file may set; the error names the key.
    pub fn validate(&self) -> anyhow::Result<()> {
        let l = &self.limits;
        anyhow::ensure!(self.plan_threads >= 1 && self.plan_threads <= 256, "plan_threads: must be in 1..=256");
        anyhow::ensure!((0..=19).contains(&self.plan_nice), "plan_nice: must be in 0..=19");
        anyhow::ensure!((0..=19).contains(&self.trainer_nice), "trainer_nice: must be in 0..=19");
        anyhow::ensure!(l.max_message_bytes >= 1024, "limits.max_message_bytes: must be at least 1024");
        anyhow::ensure!(l.max_sessions >= 1, "limits.max_sessions: must be at least 1");
        anyhow::ensure!(l.max_observation_dim >= 1, "limits.max_observation_dim: must be at least 1");
        anyhow::ensure!(l.max_action_dim >= 1, "limits.max_action_dim: must be at least 1");
        anyhow::ensure!(l.max_replay_capacity >= 2, "limits.max_replay_capacity: must be at least 2");
        anyhow::ensure!((1..=1 << 20).contains(&l.max_queued_plans), "limits.max_queued_plans: must be in 1..=1048576");
        anyhow::ensure!((1..=1 << 20).contains(&l.max_plans_per_session), "limits.max_plans_per_session: must be in 1..=1048576");
        anyhow::ensure!(l.max_concurrent_streams >= 1, "limits.max_concurrent_streams: must be at least 1");
        anyhow::ensure!(l.max_session_bytes >= 1 << 20, "limits.max_session_bytes: must be at least 1048576");
        anyhow::ensure!(l.max_total_bytes >= l.max_session_bytes, "limits.max_total_bytes: must be at least limits.max_session_bytes");
        for (v, key) in [
            (l.max_plan_flops, "max_plan_flops"),
            (l.max_update_flops, "max_update_flops"),
            (l.max_refit_flops, "max_refit_flops"),
            (l.max_init_flops, "max_init_flops"),
        ] {
            anyhow::ensure!(v.is_finite() && v >= 1e6, "limits.{key}: must be a finite number of at least 1e6");
        }
        anyhow::ensure!(
            l.stream_idle_timeout >= l.lockstep_wait_limit,
            "limits.stream_idle_timeout: must be at least limits.lockstep_wait_limit (a lockstep controller's stream is idle while it waits for a plan)"
        );
        anyhow::ensure!(l.max_connections >= 1, "limits.max_connections: must be at least 1");
        anyhow::ensure!(l.max_connections_per_ip >= 1, "limits.max_connections_per_ip: must be at least 1");
        anyhow::ensure!(self.durability.checkpoint_every_updates >= 1, "durability.checkpoint_every_updates: must be at least 1");
        anyhow::ensure!(self.durability.keep_checkpoints >= 1, "durability.keep_checkpoints: must be at least 1");
        anyhow::ensure!(!self.auth.tokens_env.is_empty(), "auth.tokens_env: must name an environment variable");
        for (i, t) in self.auth.tokens.iter().enumerate() {
            check_token(&t.0).map_err(|why| anyhow::anyhow!("auth.tokens[{i}]: {why}"))?;
        }
        Ok(())
    }
}

/// When transitions are fsynced.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Deserialize, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum FsyncPolicy {
    /// fsync the log before a StreamTransitions stream is acknowledged: an acknowledged
    /// transition survives a crash of the machine.
    #[default]
    BeforeAck,
    /// Write to the OS before the acknowledgement, fsync never: an acknowledged transition
    /// survives a crash of the server process, not of the machine.
    Never,
}

/// The `[durability]` table of the server's configuration (used only with a `data_dir`).
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct DurabilityConfig {
    pub fsync: FsyncPolicy,
    /// A checkpoint after a publication once this many updates have passed since the last
    /// (and one when the server stops). After a crash, at most this many updates are redone.
    pub checkpoint_every_updates: u64,
    /// Checkpoints kept per session (the newest; an older one is used if the newest is bad).
    pub keep_checkpoints: usize,
}

impl Default for DurabilityConfig {
    fn default() -> Self {
        Self { fsync: FsyncPolicy::BeforeAck, checkpoint_every_updates: 500, keep_checkpoints: 2 }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_shipped_config_file_states_the_defaults() {
        let cfg = ServerConfig::from_toml(include_str!("../../../deploy/server.toml")).unwrap();
        assert_eq!(cfg, ServerConfig::default());
    }

    /// Every shipped agent configuration, as TD-MPC and with each GP kernel, fits the default
    /// limits with room for a second such session beside it.
    #[test]
    fn the_default_limits_admit_every_shipped_configuration() {
        let envs = [
            ("Pendulum-v1", 3, 1),
            ("InvertedPendulum-v5", 4, 1),
            ("Reacher-v5", 10, 2),
            ("Pusher-v5", 23, 7),
            ("Swimmer-v5", 8, 2),
            ("HalfCheetah-v5", 17, 6),
        ];
        let limits = Limits::default();
        let budget = limits.budget();
        let concurrent = limits.max_plans_per_session.min(ServerConfig::default().plan_threads);
        for (env, ds, da) in envs {
            let path = format!("{}/../configs/{env}.toml", env!("CARGO_MANIFEST_DIR"));
            let file: toml::Value = toml::from_str(&std::fs::read_to_string(&path).unwrap()).unwrap();
            let agent = toml::to_string(file.get("agent").expect("an [agent] table")).unwrap();
            for kernel in ["none", "rbf", "matern32", "sm"] {
                let mut cfg = crate::config::AgentConfig::from_toml(&agent).unwrap();
                cfg.gp.kernel = kernel.into();
                let cost = crate::cost::SessionCost::of(ds, da, &cfg, concurrent);
                budget.admit(&cost).unwrap_or_else(|e| panic!("{env} {kernel}: {e}"));
                budget.admit_beside(&cost, cost.bytes()).unwrap_or_else(|e| panic!("{env} {kernel}, two sessions: {e}"));
            }
        }
    }

    #[test]
    fn malformed_server_configs_are_refused_with_the_key() {
        let err = ServerConfig::from_toml("plan_threads = 0").unwrap_err().to_string();
        assert!(err.contains("plan_threads"), "{err}");
        let err = ServerConfig::from_toml("[limits]\nmax_sesions = 3").unwrap_err().to_string();
        assert!(err.contains("max_sesions"), "{err}");
        let err = ServerConfig::from_toml("listen = \"nowhere\"").unwrap_err().to_string();
        assert!(err.contains("listen"), "{err}");
        let err = ServerConfig::from_toml("[durability]\nfsync = \"sometimes\"").unwrap_err().to_string();
        assert!(err.contains("fsync") || err.contains("sometimes"), "{err}");
        let err = ServerConfig::from_toml("[limits]\nstream_idle_timeout = 60").unwrap_err().to_string();
        assert!(err.contains("stream_idle_timeout") && err.contains("lockstep_wait_limit"), "{err}");
        let err = ServerConfig::from_toml("[durability]\ncheckpoint_every_updates = 0").unwrap_err().to_string();
        assert!(err.contains("checkpoint_every_updates"), "{err}");
        let cfg = ServerConfig::from_toml("data_dir = \"/var/lib/gpmpc\"\n[durability]\nfsync = \"never\"").unwrap();
        assert_eq!((cfg.data_dir.unwrap().to_str(), cfg.durability.fsync), (Some("/var/lib/gpmpc"), FsyncPolicy::Never));
    }
}
