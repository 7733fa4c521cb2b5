//! One controller's world: its spec, replay and trainer, the current model snapshot, and the
//! planner's warm start. The registry owns every session by id.

use std::collections::HashMap;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use parking_lot::{Mutex, RwLock};
use rand::{Rng, RngCore, SeedableRng};
use rand_pcg::Pcg64;

use crate::config::AgentConfig;
use crate::plan::{self, PlanError, PlanRequest};
use crate::train::replay::{ReplayBuffer, StoredTransition};
use crate::train::{run_trainer, Progress, TrainingShared};
use crate::world::{Losses, Snapshot, WorldModel};

/// What a controller declares when it creates a session.
#[derive(Debug, Clone, PartialEq)]
pub struct SessionSpec {
    pub name: String,
    pub obs_dim: usize,
    pub act_dim: usize,
    pub action_low: Vec<f32>,
    pub action_high: Vec<f32>,
    pub seed: u64,
    pub config: AgentConfig,
}

#[derive(Debug, Clone)]
pub struct PlanResult {
    /// In the session's true action bounds.
    pub action: Vec<f32>,
    pub model_version: u64,
    pub planning_time: Duration,
    pub value: f32,
    pub random: bool,
}

#[derive(Debug, Clone)]
pub struct StatusReport {
    pub model_version: u64,
    pub transitions_stored: u64,
    pub updates_done: u64,
    pub updates_due: u64,
    pub losses: Losses,
    pub plan_p50_us: u64,
    pub plan_p99_us: u64,
    pub plans_served: u64,
    pub trainer_state: String,
}

/// Latencies of the most recent plans, for status percentiles.
struct LatencyWindow {
    samples: Vec<u64>,
    next: usize,
}

const LATENCY_WINDOW: usize = 1024;

impl LatencyWindow {
    fn record(&mut self, us: u64) {
        if self.samples.len() < LATENCY_WINDOW {
            self.samples.push(us);
        } else {
            self.samples[self.next] = us;
        }
        self.next = (self.next + 1) % LATENCY_WINDOW;
    }

    /// Nearest-rank percentiles of the window, from one sorted copy.
    fn percentiles<const N: usize>(&self, qs: [f64; N]) -> [u64; N] {
        let mut s = self.samples.clone();
        s.sort_unstable();
        qs.map(|q| if s.is_empty() { 0 } else { s[((q * s.len() as f64).ceil() as usize).clamp(1, s.len()) - 1] })
    }
}

struct PlannerState {
    warm_start: Option<Vec<f32>>,
    rng: Pcg64,
}

pub struct Session {
    pub id: String,
    pub spec: SessionSpec,
    training: Arc<TrainingShared>,
    trainer: Mutex<Option<JoinHandle<()>>>,
    planner: Mutex<PlannerState>,
    latencies: Mutex<LatencyWindow>,
    plans_served: AtomicU64,
}

impl Session {
    /// Builds the agent and starts its trainer thread.
    pub fn start(id: String, spec: SessionSpec) -> anyhow::Result<Arc<Self>> {
        let mut init_rng = Pcg64::seed_from_u64(spec.seed);
        let model = WorldModel::new(spec.obs_dim, spec.act_dim, &spec.config, &mut init_rng)?;
        let t = &spec.config.training;
        let replay = ReplayBuffer::new(
            t.replay_capacity as usize,
            spec.config.planner.horizon as usize,
            spec.obs_dim,
            spec.act_dim,
            t.per_alpha,
            t.per_beta,
        );
        let training = TrainingShared::new(spec.config.clone(), replay, model.snapshot(0, 0)?);
        let thread_shared = training.clone();
        let seed = spec.seed;
        let handle = std::thread::Builder::new()
            .name(format!("trainer-{id}"))
            .spawn(move || {
                crate::sched::enter_trainer_thread();
                run_trainer(thread_shared, model, seed)
            })?;
        Ok(Arc::new(Self {
            id,
            planner: Mutex::new(PlannerState { warm_start: None, rng: Pcg64::seed_from_u64(spec.seed ^ 0x706c_616e) }),
            spec,
            training,
            trainer: Mutex::new(Some(handle)),
            latencies: Mutex::new(LatencyWindow { samples: Vec::new(), next: 0 }),
            plans_served: AtomicU64::new(0),
        }))
    }

    pub fn config(&self) -> &AgentConfig {
        &self.spec.config
    }

    /// The model plans use now.
    pub fn current_snapshot(&self) -> Arc<Snapshot> {
        self.training.snapshot.load_full()
    }

    pub fn progress(&self) -> tokio::sync::watch::Receiver<Progress> {
        self.training.progress.subscribe()
    }

    pub fn updates_due_for(&self, stored: u64) -> u64 {
        self.spec.config.training.updates_due(stored)
    }

    pub fn normalize_action(&self, action: &[f32]) -> Vec<f32> {
        action
            .iter()
            .zip(self.spec.action_low.iter().zip(&self.spec.action_high))
            .map(|(a, (lo, hi))| 2.0 * (a - lo) / (hi - lo) - 1.0)
            .collect()
    }

    fn denormalize_action(&self, action: &[f32]) -> Vec<f32> {
        action
            .iter()
            .zip(self.spec.action_low.iter().zip(&self.spec.action_high))
            .map(|(a, (lo, hi))| (lo + (a + 1.0) * 0.5 * (hi - lo)).clamp(*lo, *hi))
            .collect()
    }

    /// Appends validated transitions; returns the number now stored.
    pub fn store(&self, transitions: impl IntoIterator<Item = StoredTransition>) -> u64 {
        let stored = {
            let mut replay = self.training.replay.lock();
            for t in transitions {
                replay.push(t);
            }
            replay.stored()
        };
        self.training.notify_stored(stored);
        stored
    }

    /// Plans one action (blocking; run it on the compute pool).
    pub fn plan(&self, observation: &[f32], episode_start: bool, explore: bool, deadline: Option<Instant>) -> Result<PlanResult, PlanError> {
        let started = Instant::now();
        let snapshot = self.training.snapshot.load_full();
        let stored = self.training.progress.borrow().stored;
        let cfg = &self.spec.config;
        // Take what this plan needs and release the lock: plans of one session may overlap.
        let (warm, mut rng) = {
            let mut st = self.planner.lock();
            if episode_start {
                st.warm_start = None;
            }
            (st.warm_start.clone(), Pcg64::seed_from_u64(st.rng.next_u64()))
        };
        let result = if explore && stored < cfg.training.seed_steps as u64 {
            let action = self.spec.action_low.iter().zip(&self.spec.action_high).map(|(lo, hi)| rng.random_range(*lo..*hi)).collect();
            PlanResult { action, model_version: snapshot.version, planning_time: Duration::ZERO, value: 0.0, random: true }
        } else {
            let req = PlanRequest {
                observation,
                warm_start: warm.as_deref(),
                std_floor: cfg.planner.std_floor(stored),
                explore,
                deadline,
            };
            let out = plan::plan(&snapshot, &cfg.planner, &req, &mut rng)?;
            self.planner.lock().warm_start = Some(out.mean);
            PlanResult {
                action: self.denormalize_action(&out.action),
                model_version: snapshot.version,
                planning_time: Duration::ZERO,
                value: out.value,
                random: false,
            }
        };
        let elapsed = started.elapsed();
        self.latencies.lock().record(elapsed.as_micros() as u64);
        self.plans_served.fetch_add(1, Ordering::Relaxed);
        Ok(PlanResult { planning_time: elapsed, ..result })
    }

    pub fn status(&self) -> StatusReport {
        let p = *self.training.progress.borrow();
        let [plan_p50_us, plan_p99_us] = self.latencies.lock().percentiles([0.5, 0.99]);
        StatusReport {
            model_version: self.training.snapshot.load().version,
            transitions_stored: p.stored,
            updates_done: self.training.updates_done.load(Ordering::SeqCst),
            updates_due: self.updates_due_for(p.stored),
            losses: *self.training.losses.lock(),
            plan_p50_us,
            plan_p99_us,
            plans_served: self.plans_served.load(Ordering::Relaxed),
            trainer_state: self.training.state.lock().to_string(),
        }
    }

    /// Stops the trainer and waits for it to finish its current update.
    pub fn shutdown(&self) {
        self.training.stop();
        if let Some(h) = self.trainer.lock().take() {
            let _ = h.join();
        }
    }
}

#[derive(Debug, thiserror::Error)]
pub enum RegistryError {
    #[error("a session named {0:?} already exists with a different spec")]
    AlreadyExists(String),
    #[error("the server holds its maximum of {0} sessions")]
    Full(usize),
    #[error("could not start the session: {0}")]
    Start(#[from] anyhow::Error),
}

/// Every live session, by id and by name.
pub struct Registry {
    max_sessions: usize,
    inner: RwLock<RegistryInner>,
}

#[derive(Default)]
struct RegistryInner {
    by_id: HashMap<String, Arc<Session>>,
    by_name: HashMap<String, String>,
}

impl Registry {
    pub fn new(max_sessions: usize) -> Self {
        Self { max_sessions, inner: RwLock::new(RegistryInner::default()) }
    }

    /// Returns the session and whether it was created now (false: an identical one existed).
    pub fn create(&self, spec: SessionSpec) -> Result<(Arc<Session>, bool), RegistryError> {
        let mut inner = self.inner.write();
        if let Some(id) = inner.by_name.get(&spec.name) {
            let existing = inner.by_id[id].clone();
            return if existing.spec == spec { Ok((existing, false)) } else { Err(RegistryError::AlreadyExists(spec.name)) };
        }
        if inner.by_id.len() >= self.max_sessions {
            return Err(RegistryError::Full(self.max_sessions));
        }
        let id = uuid::Uuid::new_v4().to_string();
        let name = spec.name.clone();
        let session = Session::start(id.clone(), spec)?;
        inner.by_name.insert(name, id.clone());
        inner.by_id.insert(id, session.clone());
        Ok((session, true))
    }

    pub fn get(&self, id: &str) -> Option<Arc<Session>> {
        self.inner.read().by_id.get(id).cloned()
    }

    pub fn list(&self) -> Vec<Arc<Session>> {
        let mut v: Vec<_> = self.inner.read().by_id.values().cloned().collect();
        v.sort_by(|a, b| a.spec.name.cmp(&b.spec.name));
        v
    }

    pub fn remove(&self, id: &str) -> Option<Arc<Session>> {
        let mut inner = self.inner.write();
        let s = inner.by_id.remove(id)?;
        inner.by_name.remove(&s.spec.name);
        drop(inner);
        s.shutdown();
        Some(s)
    }

    pub fn shutdown_all(&self) {
        let sessions: Vec<_> = self.inner.write().by_id.drain().map(|(_, s)| s).collect();
        for s in sessions {
            s.shutdown();
        }
    }
}
