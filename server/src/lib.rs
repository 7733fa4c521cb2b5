//! gpmpc-server: a GP-TD-MPC planning service.
//!
//! [`config`] holds every setting (the agent's and the server's), free of the wire format.
//! The learning core knows nothing of networking:
//! - [`world`]: the TD-MPC world model (hand-written training and faer inference snapshots),
//! - [`plan`]: MPPI over a snapshot,
//! - [`train`]: the replay buffer and the background trainer,
//! - [`session`]: one controller's agent, and the registry of all of them,
//! - [`store`]: the data directory (transition logs, checkpoints), for restarts,
//! - [`cost`]: what a session will cost (memory, work) from its spec, and the budget,
//! - [`transition`]: the validated transition and the action bounds (a leaf).
//!
//! [`rpc`] is the thin tonic layer over them, [`listener`] accepts connections within their
//! caps, and [`server`] assembles the process.
//! [`metrics`] holds the Prometheus figures (no networking); [`metrics_http`] serves them.

pub mod config;
pub mod cost;
pub mod gp;
pub mod listener;
pub mod metrics;
pub mod metrics_http;
pub mod plan;
pub mod rpc;
pub mod sched;
pub mod server;
pub mod session;
pub mod simd;
pub mod store;
pub mod train;
pub mod transition;
pub mod world;

/// The message of a caught panic's payload.
pub fn panic_message(payload: &(dyn std::any::Any + Send)) -> String {
    payload
        .downcast_ref::<&str>()
        .map(|s| s.to_string())
        .or_else(|| payload.downcast_ref::<String>().cloned())
        .unwrap_or_else(|| "a panic without a message".into())
}
