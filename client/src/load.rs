//! A closed-loop load generator for `Plan`.
//!
//! [`run`] starts [`LoadConfig::concurrency`] tokio tasks, each on a clone of the client (all
//! clones share one channel), that send `Plan` requests back to back with uniformly random
//! observations in `[-1, 1]` of the session's observation dimension, until
//! [`LoadConfig::duration`] has passed. With several sessions, each caller takes them in
//! turn (caller `i` starts at session `i mod n`), so every session is driven at every
//! concurrency, and the report breaks the figures down per session. A caller refused with
//! RESOURCE_EXHAUSTED (the server's overload answer) waits [`LoadConfig::backoff`] before
//! its next call, as a well-behaved controller would, instead of spinning on refusals.
//! A call still in flight when the window closes is abandoned (cancelled) and not counted,
//! so a run never lasts much longer than its duration.

use std::collections::BTreeMap;
use std::time::Duration;

use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};
use serde::Serialize;
use tokio::task::JoinSet;
use tokio::time::Instant;

use crate::proto::PlanRequest;
use crate::{code_name, ClientError, GpmpcClient};

/// What to run.
#[derive(Debug, Clone)]
pub struct LoadConfig {
    /// Sessions to drive (at least one), spread over the callers round-robin.
    pub session_ids: Vec<String>,
    /// Concurrent callers (at least 1).
    pub concurrency: usize,
    /// Length of the measurement window (more than zero).
    pub duration: Duration,
    /// gRPC deadline of every call; `None`: no deadline.
    pub timeout: Option<Duration>,
    /// Seed of the observations; caller `i` uses a stream derived from `seed` and `i`.
    pub seed: u64,
    /// Pause of a caller after a RESOURCE_EXHAUSTED answer.
    pub backoff: Duration,
}

/// The outcome of a run. Latencies are client-side wall times of the calls that succeeded,
/// in microseconds; percentiles are nearest-rank.
#[derive(Debug, Clone, Default, PartialEq, Serialize)]
pub struct LoadReport {
    /// Calls that completed inside the window, successful or not.
    pub calls: u64,
    /// Calls that succeeded.
    pub ok: u64,
    /// Failed calls by canonical gRPC code name (`DEADLINE_EXCEEDED`, ...).
    pub errors_by_code: BTreeMap<String, u64>,
    pub p50_us: u64,
    pub p90_us: u64,
    pub p99_us: u64,
    pub max_us: u64,
    pub mean_us: f64,
    /// Successful calls per second of the run.
    pub throughput_per_s: f64,
    /// Wall time of the run, in seconds.
    pub duration_s: f64,
    /// Client-side latency of the RESOURCE_EXHAUSTED answers (how fast overload is refused).
    pub overload_p50_us: u64,
    pub overload_p99_us: u64,
    pub overload_max_us: u64,
    /// The same figures for each session, by session id (only when more than one is driven).
    #[serde(skip_serializing_if = "BTreeMap::is_empty")]
    pub per_session: BTreeMap<String, LoadReport>,
}

impl LoadReport {
    /// Builds a report from the latencies of the successful calls (any order), the error
    /// counts and the wall time of the run.
    pub fn from_samples(latencies_us: Vec<u64>, errors_by_code: BTreeMap<String, u64>, elapsed: Duration) -> Self {
        Self::from_samples_with_overload(latencies_us, errors_by_code, Vec::new(), elapsed)
    }

    /// [`from_samples`](Self::from_samples) plus the latencies of the RESOURCE_EXHAUSTED
    /// answers.
    pub fn from_samples_with_overload(mut latencies_us: Vec<u64>, errors_by_code: BTreeMap<String, u64>, mut overload_us: Vec<u64>, elapsed: Duration) -> Self {
        latencies_us.sort_unstable();
        overload_us.sort_unstable();
        let ok = latencies_us.len() as u64;
        let errors: u64 = errors_by_code.values().sum();
        let duration_s = elapsed.as_secs_f64();
        let mean_us = if latencies_us.is_empty() { 0.0 } else { latencies_us.iter().map(|&x| x as f64).sum::<f64>() / latencies_us.len() as f64 };
        LoadReport {
            calls: ok + errors,
            ok,
            errors_by_code,
            p50_us: percentile(&latencies_us, 50.0),
            p90_us: percentile(&latencies_us, 90.0),
            p99_us: percentile(&latencies_us, 99.0),
            max_us: latencies_us.last().copied().unwrap_or(0),
            mean_us,
            throughput_per_s: if duration_s > 0.0 { ok as f64 / duration_s } else { 0.0 },
            duration_s,
            overload_p50_us: percentile(&overload_us, 50.0),
            overload_p99_us: percentile(&overload_us, 99.0),
            overload_max_us: overload_us.last().copied().unwrap_or(0),
            per_session: BTreeMap::new(),
        }
    }
}

/// Nearest-rank percentile of an ascending slice: the smallest value with at least `p`% of
/// the samples at or below it. `0` for an empty slice; `p` is clamped to `[0, 100]`.
pub fn percentile(sorted: &[u64], p: f64) -> u64 {
    if sorted.is_empty() {
        return 0;
    }
    let p = if p.is_nan() { 0.0 } else { p.clamp(0.0, 100.0) };
    let rank = ((p / 100.0) * sorted.len() as f64).ceil() as usize;
    sorted[rank.clamp(1, sorted.len()) - 1]
}

/// What one caller measured.
#[derive(Default)]
struct Samples {
    latencies_us: Vec<u64>,
    errors_by_code: BTreeMap<String, u64>,
    overload_us: Vec<u64>,
}

impl Samples {
    fn absorb(&mut self, other: &Samples) {
        self.latencies_us.extend(&other.latencies_us);
        self.overload_us.extend(&other.overload_us);
        for (code, n) in &other.errors_by_code {
            *self.errors_by_code.entry(code.clone()).or_insert(0) += n;
        }
    }
}

/// Runs the load described by `config` against `client` (which is cloned, not used).
/// Fails before any load is sent when the config is invalid or `GetStatus` of the session
/// fails.
pub async fn run(client: &GpmpcClient, config: &LoadConfig) -> Result<LoadReport, ClientError> {
    if config.concurrency == 0 {
        return Err(ClientError::InvalidArgument("concurrency must be at least 1".into()));
    }
    if config.duration.is_zero() {
        return Err(ClientError::InvalidArgument("duration must be more than zero".into()));
    }
    if config.session_ids.is_empty() {
        return Err(ClientError::InvalidArgument("at least one session is needed".into()));
    }
    let mut dims = Vec::new();
    for id in &config.session_ids {
        let mut probe = client.clone();
        dims.push(probe.status(id).await?.observation_dim as usize);
    }

    let start = Instant::now();
    let deadline = start + config.duration;
    let mut tasks = JoinSet::new();
    let targets: Vec<(String, usize)> = config.session_ids.iter().cloned().zip(dims).collect();
    for i in 0..config.concurrency {
        let client = client.clone();
        let (timeout, backoff) = (config.timeout, config.backoff);
        let seed = mix_seed(config.seed, i as u64);
        let targets = targets.clone();
        tasks.spawn(caller(client, targets, i, deadline, timeout, backoff, seed));
    }

    let mut all = Samples::default();
    let mut by_session: Vec<Samples> = config.session_ids.iter().map(|_| Samples::default()).collect();
    while let Some(joined) = tasks.join_next().await {
        let per_session = joined.map_err(|e| ClientError::Rpc(tonic::Status::internal(format!("load task failed: {e}"))))?;
        for (which, samples) in per_session.iter().enumerate() {
            all.absorb(samples);
            by_session[which].absorb(samples);
        }
    }
    let elapsed = start.elapsed();
    let mut report = LoadReport::from_samples_with_overload(all.latencies_us, all.errors_by_code, all.overload_us, elapsed);
    if config.session_ids.len() > 1 {
        for (id, s) in config.session_ids.iter().zip(by_session) {
            report.per_session.insert(id.clone(), LoadReport::from_samples_with_overload(s.latencies_us, s.errors_by_code, s.overload_us, elapsed));
        }
    }
    Ok(report)
}

/// One caller: plans back to back, taking the sessions in turn from `first`; what it
/// measured, per session.
async fn caller(
    mut client: GpmpcClient,
    targets: Vec<(String, usize)>,
    first: usize,
    deadline: Instant,
    timeout: Option<Duration>,
    backoff: Duration,
    seed: u64,
) -> Vec<Samples> {
    let mut rng = StdRng::seed_from_u64(seed);
    let mut per_session: Vec<Samples> = targets.iter().map(|_| Samples::default()).collect();
    let mut turn = first;
    while Instant::now() < deadline {
        let which = turn % targets.len();
        turn += 1;
        let (session_id, dim) = &targets[which];
        let samples = &mut per_session[which];
        let observation: Vec<f32> = (0..*dim).map(|_| rng.random_range(-1.0f32..=1.0)).collect();
        let req = PlanRequest { session_id: session_id.clone(), observation, ..Default::default() };
        let t0 = Instant::now();
        let result = tokio::select! {
            r = client.plan_with(req, timeout) => r,
            _ = tokio::time::sleep_until(deadline) => break,
        };
        let us = u64::try_from(t0.elapsed().as_micros()).unwrap_or(u64::MAX);
        match result {
            Ok(_) => samples.latencies_us.push(us),
            Err(s) => {
                *samples.errors_by_code.entry(code_name(s.code()).to_owned()).or_insert(0) += 1;
                if s.code() == tonic::Code::ResourceExhausted {
                    samples.overload_us.push(us);
                    if !backoff.is_zero() {
                        tokio::select! {
                            _ = tokio::time::sleep(backoff) => {}
                            _ = tokio::time::sleep_until(deadline) => break,
                        }
                    }
                }
            }
        }
    }
    per_session
}

/// SplitMix64 of `seed + index`: independent-looking streams for neighbouring callers.
fn mix_seed(seed: u64, index: u64) -> u64 {
    let mut z = seed.wrapping_add(index.wrapping_mul(0x9E37_79B9_7F4A_7C15));
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn nearest_rank() {
        let v: Vec<u64> = (1..=100).collect();
        assert_eq!(percentile(&v, 50.0), 50);
        assert_eq!(percentile(&v, 90.0), 90);
        assert_eq!(percentile(&v, 99.0), 99);
        assert_eq!(percentile(&v, 100.0), 100);
        assert_eq!(percentile(&v, 0.0), 1);
        // Wikipedia's example: 15, 20, 35, 40, 50.
        let w = [15, 20, 35, 40, 50];
        assert_eq!(percentile(&w, 5.0), 15);
        assert_eq!(percentile(&w, 30.0), 20);
        assert_eq!(percentile(&w, 40.0), 20);
        assert_eq!(percentile(&w, 50.0), 35);
        assert_eq!(percentile(&w, 100.0), 50);
        assert_eq!(percentile(&[], 50.0), 0);
        assert_eq!(percentile(&[7], 99.0), 7);
        assert_eq!(percentile(&[7], f64::NAN), 7);
    }

    #[test]
    fn report_from_samples() {
        let mut errors = BTreeMap::new();
        errors.insert("DEADLINE_EXCEEDED".to_owned(), 3);
        let r = LoadReport::from_samples(vec![300, 100, 200, 400], errors, Duration::from_secs(2));
        assert_eq!((r.calls, r.ok), (7, 4));
        assert_eq!((r.p50_us, r.p90_us, r.p99_us, r.max_us), (200, 400, 400, 400));
        assert_eq!(r.mean_us, 250.0);
        assert_eq!(r.throughput_per_s, 2.0);
        let json = serde_json::to_value(&r).unwrap();
        assert_eq!(json["errors_by_code"]["DEADLINE_EXCEEDED"], 3);
        assert_eq!(json["p99_us"], 400);
    }

    #[test]
    fn empty_report() {
        let r = LoadReport::from_samples(vec![], BTreeMap::new(), Duration::ZERO);
        assert_eq!((r.calls, r.p50_us, r.max_us), (0, 0, 0));
        assert_eq!((r.mean_us, r.throughput_per_s), (0.0, 0.0));
    }

    #[test]
    fn seeds_differ() {
        assert_ne!(mix_seed(0, 0), mix_seed(0, 1));
        assert_eq!(mix_seed(5, 3), mix_seed(5, 3));
    }

    #[tokio::test]
    async fn rejects_bad_config() {
        let channel = tonic::transport::Endpoint::from_static("http://127.0.0.1:1").connect_lazy();
        let client = GpmpcClient::from_channel(channel);
        let mut cfg =
            LoadConfig { session_ids: vec!["s".into()], concurrency: 0, duration: Duration::from_millis(10), timeout: None, seed: 0, backoff: Duration::ZERO };
        assert!(matches!(run(&client, &cfg).await, Err(ClientError::InvalidArgument(_))));
        cfg.concurrency = 1;
        cfg.duration = Duration::ZERO;
        assert!(matches!(run(&client, &cfg).await, Err(ClientError::InvalidArgument(_))));
        // No server: GetStatus fails with UNAVAILABLE before any load.
        cfg.duration = Duration::from_millis(10);
        match run(&client, &cfg).await {
            Err(ClientError::Rpc(s)) => assert_eq!(s.code(), tonic::Code::Unavailable),
            other => panic!("{other:?}"),
        }
    }
}
