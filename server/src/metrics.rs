//! The process's Prometheus metrics: one registry of counters, gauges and histograms that the
//! RPC layer, the admission gate and the learning core record into, and the text exposition
//! that the `/metrics` endpoint serves (`server::metrics_http` owns the HTTP side; this module
//! knows nothing of networking, so the trainer can record without depending on it).
//!
//! The registry is process-wide (a `LazyLock`): every recorder is an atomic update, with no
//! handle to thread through the learning core. Several servers in one process (tests, the
//! sim-bridge's embedded server) therefore share one set of figures.

use std::sync::LazyLock;
use std::time::Duration;

use parking_lot::Mutex;
use prometheus_client::encoding::EncodeLabelSet;
use prometheus_client::metrics::counter::Counter;
use prometheus_client::metrics::family::Family;
use prometheus_client::metrics::gauge::Gauge;
use prometheus_client::metrics::histogram::{exponential_buckets, Histogram};
use prometheus_client::registry::Registry;

#[derive(Clone, Debug, Hash, PartialEq, Eq, EncodeLabelSet)]
pub struct RpcLabels {
    /// The RPC's method name (`Plan`, `StreamTransitions`, ...).
    pub method: String,
    /// Canonical gRPC code name (`OK`, `RESOURCE_EXHAUSTED`, ...).
    pub code: String,
}

#[derive(Clone, Debug, Hash, PartialEq, Eq, EncodeLabelSet)]
pub struct SessionLabels {
    pub session: String,
    pub name: String,
}

pub struct Metrics {
    /// Server-side wall time of successful plans, from receipt to answer (queueing included).
    pub plan_duration: Histogram,
    /// Time a plan waited for a pool thread after admission.
    pub plan_queue_wait: Histogram,
    /// Server-side time of plans refused with RESOURCE_EXHAUSTED, from receipt to answer.
    pub plan_refusal: Histogram,
    pub rpc_requests: Family<RpcLabels, Counter>,
    pub unauthenticated: Counter,
    pub transitions_accepted: Counter,
    pub transitions_rejected: Counter,
    /// Stored sessions that a start could not restore (skipped; the server still serves).
    pub sessions_restore_failed: Counter,
    /// Panics caught in a planning, training or refit thread (the process keeps serving).
    pub panics_caught: Counter,
    /// Plans stopped because their caller had gone (cancelled, or past its deadline).
    pub plans_abandoned: Counter,
    pub plans_cut_short: Counter,
    /// Calls answered DEADLINE_EXCEEDED by the deadline layer (before their handler finished).
    pub deadline_answers: Counter,
    /// Connections open now, and those refused by the connection caps or closed for sending
    /// nothing within the handshake timeout.
    pub connections_open: Gauge,
    pub connections_refused: Counter,
    /// Filled by the GP refit of the learning core (see [`observe_gp_refit`]).
    pub gp_refit_duration: Histogram,
    /// Plans admitted and not yet answered (queued for the pool or running on it).
    pub plans_admitted: Gauge,
    /// Plans running on the pool now.
    pub plans_running: Gauge,
    /// The bound of `plans_admitted` (`limits.max_queued_plans`).
    pub plan_queue_capacity: Gauge,
    /// Lockstep plans waiting for their session's trainer.
    pub lockstep_waiters: Gauge,
    pub sessions: Gauge,
    pub session_model_version: Family<SessionLabels, Gauge>,
    pub session_updates_done: Family<SessionLabels, Gauge>,
    pub session_updates_due: Family<SessionLabels, Gauge>,
    pub session_transitions_stored: Family<SessionLabels, Gauge>,
    /// Serialises scrapes: the per-session families are cleared and refilled on each one.
    pub scrape: Mutex<()>,
    registry: Registry,
}

fn seconds_buckets() -> Histogram {
    // 100 µs .. ~52 s: the overload answer (< 10 ms), a plan (~40 ms) and a GP refit (s).
    Histogram::new(exponential_buckets(1e-4, 2.0, 20))
}

impl Metrics {
    fn new() -> Self {
        let m = Metrics {
            plan_duration: seconds_buckets(),
            plan_queue_wait: seconds_buckets(),
            plan_refusal: Histogram::new(exponential_buckets(1e-6, 2.0, 20)),
            rpc_requests: Family::default(),
            unauthenticated: Counter::default(),
            transitions_accepted: Counter::default(),
            transitions_rejected: Counter::default(),
            sessions_restore_failed: Counter::default(),
            panics_caught: Counter::default(),
            plans_abandoned: Counter::default(),
            plans_cut_short: Counter::default(),
            deadline_answers: Counter::default(),
            connections_open: Gauge::default(),
            connections_refused: Counter::default(),
            gp_refit_duration: seconds_buckets(),
            plans_admitted: Gauge::default(),
            plans_running: Gauge::default(),
            plan_queue_capacity: Gauge::default(),
            lockstep_waiters: Gauge::default(),
            sessions: Gauge::default(),
            session_model_version: Family::default(),
            session_updates_done: Family::default(),
            session_updates_due: Family::default(),
            session_transitions_stored: Family::default(),
            scrape: Mutex::new(()),
            registry: Registry::default(),
        };
        let mut r = Registry::with_prefix("gpmpc");
        r.register("plan_duration_seconds", "Server-side time of successful plans, queueing included", m.plan_duration.clone());
        r.register("plan_queue_wait_seconds", "Time an admitted plan waited for a planning thread", m.plan_queue_wait.clone());
        r.register("plan_refusal_seconds", "Server-side time of plans refused for overload (RESOURCE_EXHAUSTED)", m.plan_refusal.clone());
        r.register("rpc_requests", "RPCs answered, by method and gRPC code", m.rpc_requests.clone());
        r.register("unauthenticated_requests", "Requests refused for a missing or wrong bearer token", m.unauthenticated.clone());
        r.register("transitions_accepted", "Transitions validated and stored in a replay", m.transitions_accepted.clone());
        r.register("transitions_rejected", "Transitions refused by validation (never stored)", m.transitions_rejected.clone());
        r.register("sessions_restore_failed", "Stored sessions a start skipped (see the log)", m.sessions_restore_failed.clone());
        r.register("panics_caught", "Panics caught in planning, training or refit threads", m.panics_caught.clone());
        r.register("plans_abandoned", "Plans stopped early because their caller had gone", m.plans_abandoned.clone());
        r.register("plans_cut_short", "Best-effort plans answered at their deadline with fewer MPPI iterations than configured", m.plans_cut_short.clone());
        r.register("deadline_answers", "Calls answered DEADLINE_EXCEEDED at their deadline by the server's deadline layer", m.deadline_answers.clone());
        r.register("connections_open", "Client connections open", m.connections_open.clone());
        r.register("connections_refused", "Connections refused by the caps or closed idle before their first byte", m.connections_refused.clone());
        r.register("gp_refit_duration_seconds", "Wall time of one GP refit", m.gp_refit_duration.clone());
        r.register("plans_admitted", "Plans admitted and not yet answered (queued or running)", m.plans_admitted.clone());
        r.register("plans_running", "Plans running on the planning pool", m.plans_running.clone());
        r.register("plan_queue_capacity", "Most plans admitted at once (limits.max_queued_plans)", m.plan_queue_capacity.clone());
        r.register("lockstep_waiters", "Lockstep plans waiting for their trainer", m.lockstep_waiters.clone());
        r.register("sessions", "Live sessions", m.sessions.clone());
        r.register("session_model_version", "Version of the model each session plans with", m.session_model_version.clone());
        r.register("session_updates_done", "Gradient updates done, per session", m.session_updates_done.clone());
        r.register("session_updates_due", "Gradient updates due, per session", m.session_updates_due.clone());
        r.register("session_transitions_stored", "Transitions in each session's replay", m.session_transitions_stored.clone());
        Metrics { registry: r, ..m }
    }

    /// The Prometheus text exposition of every metric.
    pub fn encode(&self) -> String {
        let mut out = String::new();
        // Writing into a String cannot fail.
        let _ = prometheus_client::encoding::text::encode(&mut out, &self.registry);
        out
    }

    pub fn count_rpc(&self, method: &str, code: tonic::Code) {
        self.rpc_requests.get_or_create(&RpcLabels { method: method.into(), code: code_name(code).into() }).inc();
    }
}

static METRICS: LazyLock<Metrics> = LazyLock::new(Metrics::new);

/// The process's metrics.
pub fn metrics() -> &'static Metrics {
    &METRICS
}

/// Records the wall time of one GP refit (called by the trainer; no networking involved).
pub fn observe_gp_refit(took: Duration) {
    METRICS.gp_refit_duration.observe(took.as_secs_f64());
}

/// The canonical upper-case name of a gRPC code.
pub fn code_name(code: tonic::Code) -> &'static str {
    use tonic::Code::*;
    match code {
        Ok => "OK",
        Cancelled => "CANCELLED",
        Unknown => "UNKNOWN",
        InvalidArgument => "INVALID_ARGUMENT",
        DeadlineExceeded => "DEADLINE_EXCEEDED",
        NotFound => "NOT_FOUND",
        AlreadyExists => "ALREADY_EXISTS",
        PermissionDenied => "PERMISSION_DENIED",
        ResourceExhausted => "RESOURCE_EXHAUSTED",
        FailedPrecondition => "FAILED_PRECONDITION",
        Aborted => "ABORTED",
        OutOfRange => "OUT_OF_RANGE",
        Unimplemented => "UNIMPLEMENTED",
        Internal => "INTERNAL",
        Unavailable => "UNAVAILABLE",
        DataLoss => "DATA_LOSS",
        Unauthenticated => "UNAUTHENTICATED",
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn exposition_names_every_family_and_counts() {
        let m = Metrics::new();
        m.count_rpc("Plan", tonic::Code::ResourceExhausted);
        m.count_rpc("Plan", tonic::Code::ResourceExhausted);
        m.gp_refit_duration.observe(0.25);
        let text = m.encode();
        assert!(text.contains("gpmpc_rpc_requests_total{method=\"Plan\",code=\"RESOURCE_EXHAUSTED\"} 2"), "{text}");
        assert!(text.contains("gpmpc_gp_refit_duration_seconds_count 1"), "{text}");
        assert!(text.contains("gpmpc_gp_refit_duration_seconds_bucket{le=\"0.4096\"} 1"), "{text}");
        assert!(text.contains("# TYPE gpmpc_plans_admitted gauge"), "{text}");
    }
}
