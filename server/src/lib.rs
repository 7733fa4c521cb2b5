//! gpmpc-server: a GP-TD-MPC planning service.
//!
//! The learning core knows nothing of networking:
//! - [`world`]: the TD-MPC world model (hand-written training and faer inference snapshots),
//! - [`plan`]: MPPI over a snapshot,
//! - [`train`]: the replay buffer and the background trainer,
//! - [`session`]: one controller's agent, and the registry of all of them,
//! - [`store`]: the data directory (transition logs, checkpoints), for restarts.
//!
//! [`rpc`] is the thin tonic layer over them and [`server`] assembles the process.
//! [`metrics`] holds the Prometheus figures (no networking); [`metrics_http`] serves them.

pub mod config;
pub mod gp;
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
pub mod world;
