//! One controller's world: its spec, replay and trainer, the current model snapshot, and the
//! planner's warm start. The registry owns every session by id, and (with a data directory)
//! keeps each one on disk and restores them all at start ([`durable`]).

pub mod durable;
pub mod model_file;

use std::collections::HashMap;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::Arc;
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use parking_lot::{Mutex, RwLock};
use rand::{Rng, RngCore, SeedableRng};
use rand_pcg::Pcg64;

use crate::config::{AgentConfig, PlannerConfig, TrainingConfig};
use crate::cost::{Budget, OverBudget, SessionCost};
use crate::plan::{self, PlanError, PlanRequest};
use crate::store::LogError;
use crate::train::gp::GpStatus;
use crate::train::replay::ReplayBuffer;
use crate::train::schedule::{self, Episodes};
use crate::train::{Fault, Progress, TrainingShared};
use crate::transition::{ActionBounds, StoredTransition};
use crate::world::model_error::HeldOutError;
use crate::world::{Losses, Snapshot};
use durable::{Durable, Launch};

/// What a controller declares when it creates a session (persisted as its `spec.json`).
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct SessionSpec {
    pub name: String,
    pub obs_dim: usize,
    pub act_dim: usize,
    pub action_low: Vec<f32>,
    pub action_high: Vec<f32>,
    pub seed: u64,
    pub config: AgentConfig,
}

impl SessionSpec {
    pub fn bounds(&self) -> ActionBounds<'_> {
        ActionBounds { low: &self.action_low, high: &self.action_high }
    }
}

#[derive(Debug, Clone)]
pub struct PlanResult {
    /// In the session's true action bounds.
    pub action: Vec<f32>,
    /// The chosen sequence (`horizon × act_dim`, row-major by step, in the true bounds), its
    /// first step `action`; only `action` while seeding.
    pub sequence: Vec<f32>,
    /// The model's predictions along the sequence (MLPs + correction): states after each step
    /// (`horizon × obs_dim`) and each step's reward; empty while seeding.
    pub predicted_states: Vec<f32>,
    pub predicted_rewards: Vec<f32>,
    pub model_version: u64,
    pub planning_time: Duration,
    pub value: f32,
    pub random: bool,
    /// MPPI iterations finished (0 for a seed action or the policy's fallback).
    pub iterations: u32,
    /// A best-effort plan that stopped early: fewer iterations than configured.
    pub cut_short: bool,
}

/// When a plan must stop, and what it does then.
#[derive(Debug, Clone, Copy, Default)]
pub struct PlanLimits<'a> {
    /// Past it the plan fails (DeadlineExceeded).
    pub deadline: Option<Instant>,
    /// At it the plan stops and answers with what it has.
    pub best_effort_by: Option<Instant>,
    /// Raised when nobody waits for the answer any more: the plan stops at its next step.
    pub abandoned: Option<&'a AtomicBool>,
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
    /// Best-effort plans answered with fewer iterations than configured.
    pub plans_cut_short: u64,
    pub trainer_state: String,
    /// `None` for a session without a GP correction.
    pub gp: Option<GpStatus>,
    /// The served model's error on the newest counted episode (`None` before one ends).
    pub held_out: Option<HeldOutError>,
    /// Version and updates of the latest checkpoint (0 without a data directory).
    pub checkpoint_version: u64,
    pub checkpoint_updates: u64,
    /// What the last start restored, and any storage problem since (empty without a data
    /// directory).
    pub durability: String,
}

/// Latencies of the most recent plans, for status percentiles.
struct LatencyWindow {
    samples: Vec<u64>,
    next: usize,
}

const LATENCY_WINDOW: usize = 1024;

/// How long stopping a session waits for its trainer to reach a check of its stop flag.
pub const TRAINER_STOP_GRACE: Duration = Duration::from_millis(800);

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
    /// What the session was created with (its identity; persisted).
    pub spec: SessionSpec,
    /// The settings it runs now (see [`Self::config`]).
    settings: arc_swap::ArcSwap<AgentConfig>,
    training: Arc<TrainingShared>,
    /// The trainer thread and the signal it sends when it ends.
    trainer: Mutex<Option<(JoinHandle<()>, std::sync::mpsc::Receiver<()>)>>,
    planner: Mutex<PlannerState>,
    latencies: Mutex<LatencyWindow>,
    plans_served: AtomicU64,
    plans_cut_short: AtomicU64,
    /// For an imported model: the planning step its exporter had reached (the exploration
    /// schedule and the end of seeding count on from it). `None`: trained here.
    imported_steps: Option<u64>,
    /// Running mean of one MPPI iteration's time (ns; 0 before the first plan), what a
    /// best-effort plan budgets its iterations by.
    iteration_ns: AtomicU64,
    /// Plans of this session admitted and not yet answered (the per-session admission bound).
    pub plans_in_flight: std::sync::atomic::AtomicUsize,
    /// Raised once when the registry removes this session: wakes whatever waits on it.
    deleted: tokio::sync::watch::Sender<bool>,
    durable: Option<Durable>,
}

impl Session {
    /// Builds the agent and starts its trainer thread (in memory only).
    pub fn start(id: String, spec: SessionSpec) -> anyhow::Result<Arc<Self>> {
        Self::launch(id, spec, Launch::default())
    }

    fn new_replay(spec: &SessionSpec) -> ReplayBuffer {
        let t = &spec.config.training;
        ReplayBuffer::new(
            t.replay_capacity as usize,
            spec.config.planner.horizon as usize,
            spec.obs_dim,
            spec.act_dim,
            t.per_alpha,
            t.per_beta,
            t.new_sequence_priority,
        )
    }

    /// Starts the session from what `launch` gives (a restored replay, model and position, a
    /// log to append to), or fresh where it gives nothing.
    fn launch(id: String, spec: SessionSpec, mut launch: Launch) -> anyhow::Result<Arc<Self>> {
        let imported = launch.imported.take();
        let mut parts = durable::prepare(&id, &spec, launch)?;
        let training = TrainingShared::new(spec.config.clone(), parts.replay, parts.model.snapshot(parts.version, parts.updates)?);
        durable::restore_position(&training, &parts.position);
        let imported_steps = imported.map(|(snapshot, steps)| {
            if let (Some(c), Some(status)) = (&snapshot.correction, training.gp_status()) {
                training.restore_gp(GpStatus { active: true, num_inducing: c.num_inducing().iter().map(|&m| m as u32).collect(), ..status }, 0);
            }
            training.publish(snapshot);
            steps
        });
        let (restored_gp, gp_note) = durable::restore_gp(&spec, &training, parts.gp.take());
        if let (Some(d), Some(note)) = (parts.durable.as_mut(), gp_note) {
            tracing::info!(session = %id, "{note}");
            d.recovery = format!("{}; {note}", d.recovery);
        }
        let thread_shared = training.clone();
        let (model, rng, checkpointing, spec_seed) = (parts.model, parts.rng, parts.checkpointing, spec.seed);
        let lockstep = spec.config.mode == crate::config::Mode::Lockstep;
        let (finished_tx, finished) = std::sync::mpsc::sync_channel::<()>(1);
        let handle = std::thread::Builder::new().name(format!("trainer-{id}")).spawn(move || {
            // A lockstep plan waits for its trainer, so lowering the trainer's priority would
            // only slow the plans down: only real-time sessions' training yields to planning.
            if !lockstep {
                crate::sched::enter_trainer_thread();
            }
            crate::train::run_trainer_with(thread_shared, model, rng, checkpointing, spec_seed, restored_gp);
            let _ = finished_tx.send(());
        })?;
        Ok(Arc::new(Self {
            id,
            planner: Mutex::new(PlannerState { warm_start: None, rng: Pcg64::seed_from_u64(spec.seed ^ 0x706c_616e) }),
            settings: arc_swap::ArcSwap::from_pointee(spec.config.clone()),
            spec,
            training,
            trainer: Mutex::new(Some((handle, finished))),
            latencies: Mutex::new(LatencyWindow { samples: Vec::new(), next: 0 }),
            plans_served: AtomicU64::new(0),
            plans_cut_short: AtomicU64::new(0),
            iteration_ns: AtomicU64::new(0),
            imported_steps,
            plans_in_flight: std::sync::atomic::AtomicUsize::new(0),
            deleted: tokio::sync::watch::channel(false).0,
            durable: parts.durable,
        }))
    }

    /// The settings the session runs now: its spec's, with what UpdateSession changed since
    /// (planner settings and mode).
    pub fn config(&self) -> Arc<AgentConfig> {
        self.settings.load_full()
    }

    /// The model this session serves, as a model file (see [`model_file`]), with its current
    /// settings as the spec's configuration.
    pub fn export_model(&self) -> Result<Vec<u8>, String> {
        let spec = SessionSpec { config: (*self.config()).clone(), ..self.spec.clone() };
        let steps = self.training.progress().stored + self.imported_steps.unwrap_or(0);
        model_file::encode(&spec, &self.training.snapshot(), steps)
    }

    /// Whether the session serves an imported model (which carries no training state).
    pub fn is_imported(&self) -> bool {
        self.imported_steps.is_some()
    }

    /// Makes `cfg` the session's settings (validated and priced by [`Registry::update`]).
    fn apply_settings(&self, cfg: AgentConfig) {
        self.training.set_frozen(cfg.mode == crate::config::Mode::Frozen);
        self.settings.store(Arc::new(cfg));
    }

    /// The model plans use now.
    pub fn current_snapshot(&self) -> Arc<Snapshot> {
        self.training.snapshot()
    }

    pub fn progress(&self) -> tokio::sync::watch::Receiver<Progress> {
        self.training.subscribe()
    }

    /// Resolves once `want` transitions are stored and the trainer owes no update for them
    /// (what a lockstep plan waits for); `Err(Deleted)` as soon as the session is deleted.
    pub async fn wait_for_lockstep(&self, want: u64) -> Result<(), Deleted> {
        let mut progress = self.progress();
        let mut deleted = self.deleted.subscribe();
        let config = &self.spec.config;
        tokio::select! {
            waited = progress.wait_for(|p| p.stored >= want && p.caught_up(config)) => waited.map(|_| ()).map_err(|_| Deleted),
            _ = deleted.wait_for(|d| *d) => Err(Deleted),
        }
    }

    /// Appends validated transitions to the log (with a data directory) and the replay;
    /// returns the number now stored. A transition the log refuses enters neither.
    pub fn store(&self, transitions: impl IntoIterator<Item = StoredTransition>) -> Result<u64, LogError> {
        let training = &self.spec.config.training;
        // The log's lock is taken first and held across the replay push, so that the log's
        // order is the replay's (sequences are sampled across neighbouring transitions).
        let mut log = self.durable.as_ref().map(|d| d.log.lock());
        let mut record = Vec::new();
        let mut failed = None;
        let stored = {
            let mut replay = self.training.replay().lock();
            let mut episodes = self.training.progress().episodes;
            for t in transitions {
                if let Some(log) = log.as_mut() {
                    crate::store::encode_transition(&t, &mut record);
                    if let Err(e) = log.append(&record) {
                        failed = Some(e);
                        break;
                    }
                }
                push_counting_episodes(&mut replay, &mut episodes, t, training);
            }
            // Under the replay's lock: concurrent streams publish their counts in order.
            self.training.notify_stored(replay.stored(), episodes);
            replay.stored()
        };
        drop(log);
        match failed {
            Some(e) => Err(e),
            None => Ok(stored),
        }
    }

    /// Makes every transition stored so far durable, as the fsync policy says (blocking).
    pub fn sync(&self) -> Result<(), LogError> {
        match &self.durable {
            Some(d) => d.sync(),
            None => Ok(()),
        }
    }

    /// Plans one action (blocking; run it on the compute pool).
    pub fn plan(&self, observation: &[f32], episode_start: bool, explore: bool, limits: PlanLimits<'_>) -> Result<PlanResult, PlanError> {
        let started = Instant::now();
        let snapshot = self.training.snapshot();
        let cfg = self.config();
        let (stored, std_floor) = self.exploration(&cfg);
        // Take what this plan needs and release the lock: plans of one session may overlap.
        let (warm, mut rng) = {
            let mut st = self.planner.lock();
            if episode_start {
                st.warm_start = None;
            }
            (st.warm_start.clone(), Pcg64::seed_from_u64(st.rng.next_u64()))
        };
        let result = if explore && stored < cfg.training.seed_steps as u64 {
            self.seed_action(&snapshot, &mut rng)
        } else {
            let req = PlanRequest {
                observation,
                warm_start: warm.as_deref(),
                std_floor,
                explore,
                deadline: limits.deadline,
                abandoned: limits.abandoned,
                best_effort_by: limits.best_effort_by,
                iteration_estimate: self.iteration_estimate(),
            };
            let out = plan::plan(&snapshot, &cfg.planner, &req, &mut rng)?;
            if let Some(t) = out.iteration_time {
                self.record_iteration_time(t);
            }
            let result = self.planned(&snapshot, observation, &out, &cfg.planner);
            self.planner.lock().warm_start = Some(out.mean);
            result
        };
        let elapsed = started.elapsed();
        self.latencies.lock().record(elapsed.as_micros() as u64);
        self.plans_served.fetch_add(1, Ordering::Relaxed);
        Ok(PlanResult { planning_time: elapsed, ..result })
    }

    /// Plans for several observations at once on the current model, their rollouts in shared
    /// products ([`plan::plan_batch`]): each as an episode start (no warm start is used or
    /// kept) with the next draw of the session's stream, so the answers equal that many
    /// single plans with `episode_start`, one after another.
    pub fn plan_batch(&self, observations: &[Vec<f32>], explore: bool, limits: PlanLimits<'_>) -> Result<Vec<PlanResult>, PlanError> {
        let started = Instant::now();
        let snapshot = self.training.snapshot();
        let cfg = self.config();
        let (stored, std_floor) = self.exploration(&cfg);
        let mut rngs: Vec<Pcg64> = {
            let mut st = self.planner.lock();
            observations.iter().map(|_| Pcg64::seed_from_u64(st.rng.next_u64())).collect()
        };
        let results: Vec<PlanResult> = if explore && stored < cfg.training.seed_steps as u64 {
            rngs.iter_mut().map(|rng| self.seed_action(&snapshot, rng)).collect()
        } else {
            let reqs: Vec<PlanRequest<'_>> = observations
                .iter()
                .map(|o| PlanRequest {
                    observation: o,
                    warm_start: None,
                    std_floor,
                    explore,
                    deadline: limits.deadline,
                    abandoned: limits.abandoned,
                    best_effort_by: None,
                    iteration_estimate: None,
                })
                .collect();
            let outs = plan::plan_batch(&snapshot, &cfg.planner, &reqs, &mut rngs)?;
            outs.iter().zip(observations).map(|(out, o)| self.planned(&snapshot, o, out, &cfg.planner)).collect()
        };
        let elapsed = started.elapsed();
        self.latencies.lock().record(elapsed.as_micros() as u64);
        self.plans_served.fetch_add(results.len() as u64, Ordering::Relaxed);
        Ok(results.into_iter().map(|r| PlanResult { planning_time: elapsed, ..r }).collect())
    }

    /// The transitions stored and the exploration floor a plan clamps its std at, both counted
    /// on from the exporter's steps for an imported model.
    fn exploration(&self, cfg: &AgentConfig) -> (u64, f32) {
        let progress = self.training.progress();
        let imported = self.imported_steps.unwrap_or(0);
        let clock = schedule::std_schedule_clock(&cfg.planner, progress.stored, &progress.episodes);
        (progress.stored + imported, cfg.planner.std_floor(clock + imported))
    }

    /// A uniform action inside the bounds: what a plan answers while seeding.
    fn seed_action(&self, snapshot: &Snapshot, rng: &mut Pcg64) -> PlanResult {
        let action: Vec<f32> = self.spec.action_low.iter().zip(&self.spec.action_high).map(|(lo, hi)| rng.random_range(*lo..*hi)).collect();
        PlanResult {
            sequence: action.clone(),
            action,
            predicted_states: Vec::new(),
            predicted_rewards: Vec::new(),
            model_version: snapshot.version,
            planning_time: Duration::ZERO,
            value: 0.0,
            random: true,
            iterations: 0,
            cut_short: false,
        }
    }

    /// What one plan of this session costs: the products of its rollouts (flops) and its
    /// workspace (bytes), what a batch is checked against per observation.
    pub fn plan_cost(&self) -> (f64, f64) {
        let c = crate::cost::SessionCost::of(self.spec.obs_dim, self.spec.act_dim, &self.config(), 1);
        (c.plan_flops, c.plan_bytes)
    }

    /// What one MPPI iteration of this session has been taking (none before its first plan).
    pub fn iteration_estimate(&self) -> Option<Duration> {
        Some(self.iteration_ns.load(Ordering::Relaxed)).filter(|&ns| ns > 0).map(Duration::from_nanos)
    }

    fn record_iteration_time(&self, t: Duration) {
        let ns = t.as_nanos().min(u64::MAX as u128) as u64;
        let old = self.iteration_ns.load(Ordering::Relaxed);
        // A running mean that follows a changed model (a GP correction, a busier machine)
        // within a few plans.
        let new = if old == 0 { ns } else { (old * 3 + ns) / 4 };
        self.iteration_ns.store(new, Ordering::Relaxed);
    }

    /// The policy's own action for `observation` and its sequence through the current model:
    /// what a best-effort plan answers when MPPI has no time at all.
    pub fn policy_action(&self, observation: &[f32]) -> PlanResult {
        let snapshot = self.training.snapshot();
        let cfg = self.config();
        self.planned(&snapshot, observation, &plan::policy_fallback(&snapshot, &cfg.planner, observation), &cfg.planner)
    }

    /// A planner outcome in the session's bounds, with the model's predictions along it;
    /// `planner` is the configuration the plan ran with.
    fn planned(&self, snapshot: &Snapshot, observation: &[f32], out: &plan::PlanOutcome, planner: &PlannerConfig) -> PlanResult {
        let (predicted_states, predicted_rewards) = plan::predict_along(snapshot, observation, &out.sequence);
        let bounds = self.spec.bounds();
        let clip = planner.clip_action;
        PlanResult {
            action: bounds.denormalize(&out.action, clip),
            sequence: out.sequence.chunks_exact(self.spec.act_dim).flat_map(|a| bounds.denormalize(a, clip)).collect(),
            predicted_states,
            predicted_rewards,
            model_version: snapshot.version,
            planning_time: Duration::ZERO,
            value: out.value,
            random: false,
            iterations: out.iterations,
            cut_short: out.iterations < planner.iterations,
        }
    }

    pub fn status(&self) -> StatusReport {
        let p = self.training.progress();
        let [plan_p50_us, plan_p99_us] = self.latencies.lock().percentiles([0.5, 0.99]);
        let ck = self.training.checkpoint_status();
        StatusReport {
            model_version: self.training.snapshot().version,
            transitions_stored: p.stored,
            updates_done: self.training.updates_done(),
            updates_due: p.updates_due(&self.spec.config),
            losses: self.training.losses(),
            plan_p50_us,
            plan_p99_us,
            plans_served: self.plans_served.load(Ordering::Relaxed),
            plans_cut_short: self.plans_cut_short.load(Ordering::Relaxed),
            trainer_state: self.training.state_line(),
            gp: self.training.gp_status(),
            held_out: self.training.held_out(),
            checkpoint_version: ck.version,
            checkpoint_updates: ck.updates,
            durability: match (&self.durable, &ck.error) {
                (Some(d), Some(e)) => format!("{}; {e}", d.recovery),
                (Some(d), None) => d.recovery.clone(),
                (None, _) => String::new(),
            },
        }
    }

    /// Counts a best-effort plan answered early.
    pub fn count_cut_short(&self) {
        self.plans_cut_short.fetch_add(1, Ordering::Relaxed);
    }

    /// Arms a one-shot trainer fault (fault-injection tests; not reachable over the API).
    pub fn inject_fault(&self, fault: Fault) {
        self.training.inject(fault);
    }

    /// Whether the trainer owes nothing for what is stored (the lockstep condition).
    pub fn caught_up(&self) -> bool {
        self.training.progress().caught_up(&self.spec.config)
    }

    /// Marks the session deleted (its waiters are answered) and stops its trainer.
    fn delete(&self) {
        self.deleted.send_replace(true);
        self.shutdown();
    }

    /// Stops the trainer and waits up to [`TRAINER_STOP_GRACE`] for it to finish its current
    /// update or refit stage; a trainer still busy then is left to stop at its next check
    /// (it holds nothing the registry needs), so neither deletion nor shutdown waits on it.
    pub fn shutdown(&self) {
        self.shutdown_by(Instant::now() + TRAINER_STOP_GRACE);
    }

    /// [`Self::shutdown`], waiting for the trainer until `deadline` at most.
    pub fn shutdown_by(&self, deadline: Instant) {
        self.training.stop();
        if let Some((handle, finished)) = self.trainer.lock().take() {
            match finished.recv_timeout(deadline.saturating_duration_since(Instant::now())) {
                Ok(()) | Err(std::sync::mpsc::RecvTimeoutError::Disconnected) => {
                    let _ = handle.join();
                }
                Err(std::sync::mpsc::RecvTimeoutError::Timeout) => {
                    tracing::warn!(session = %self.id, "the trainer is still inside a step; it stops at its next check");
                }
            }
        }
    }
}

/// The session was deleted while something waited on it.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Deleted;

#[derive(Debug, thiserror::Error)]
pub enum RegistryError {
    #[error("a session named {0:?} already exists with a different spec")]
    AlreadyExists(String),
    #[error("a session named {0:?} is being created; retry")]
    BeingCreated(String),
    #[error("the server holds its maximum of {0} sessions")]
    Full(usize),
    #[error(transparent)]
    OverBudget(#[from] OverBudget),
    #[error("the server is shutting down")]
    ShuttingDown,
    #[error("could not start the session: {0}")]
    Start(#[from] anyhow::Error),
}

/// Pushes `t` into `replay` and counts it in `episodes`, which the update and refit schedules
/// read (as transitions arrive, and again when a restore replays the log).
fn push_counting_episodes(replay: &mut ReplayBuffer, episodes: &mut Episodes, t: StoredTransition, training: &TrainingConfig) {
    let ends = t.terminated || t.truncated;
    replay.push(t);
    episodes.record(ends, replay.stored(), training);
}

/// Every live session, by id and by name, and what they cost together.
pub struct Registry {
    max_sessions: usize,
    budget: Budget,
    /// Plans one session may run at once (what its planner workspace is counted for).
    concurrent_plans: usize,
    inner: RwLock<RegistryInner>,
    durability: Option<durable::Durability>,
    /// Set by [`Self::shutdown_all`]: creations still building are dropped, not inserted.
    closed: AtomicBool,
}

#[derive(Default)]
struct RegistryInner {
    by_id: HashMap<String, (Arc<Session>, f64)>,
    by_name: HashMap<String, String>,
    /// Names being created (their networks initialised off the lock), with their bytes.
    pending: HashMap<String, f64>,
}

impl RegistryInner {
    fn committed_bytes(&self) -> f64 {
        self.by_id.values().map(|(_, b)| b).sum::<f64>() + self.pending.values().sum::<f64>()
    }
}

impl Registry {
    pub fn new(max_sessions: usize) -> Self {
        Self::with_durability(max_sessions, None)
    }

    /// A registry that keeps its sessions on disk (restore them with [`Self::restore_all`]).
    pub fn with_durability(max_sessions: usize, durability: Option<durable::Durability>) -> Self {
        Self {
            max_sessions,
            budget: Budget::unlimited(),
            concurrent_plans: 1,
            inner: RwLock::new(RegistryInner::default()),
            durability,
            closed: AtomicBool::new(false),
        }
    }

    /// Admits sessions only within `budget`, counting each one's planner workspace for
    /// `concurrent_plans` plans at once.
    pub fn with_budget(mut self, budget: Budget, concurrent_plans: usize) -> Self {
        self.budget = budget;
        self.concurrent_plans = concurrent_plans.max(1);
        self
    }

    /// What a session of `spec` costs here, refused if it is over the per-session budget.
    fn cost_of(&self, spec: &SessionSpec) -> Result<SessionCost, OverBudget> {
        let cost = SessionCost::of(spec.obs_dim, spec.act_dim, &spec.config, self.concurrent_plans);
        self.budget.admit(&cost)?;
        Ok(cost)
    }

    /// Returns the session and whether it was created now (false: an identical one existed).
    /// The networks are built outside every lock: lookups and other creations never wait for
    /// them, and a name being created is reserved (with its bytes) until it is in.
    pub fn create(&self, spec: SessionSpec) -> Result<(Arc<Session>, bool), RegistryError> {
        self.create_with(spec, None)
    }

    /// Creates a session named `name` serving the model `file` (its bytes, kept with the
    /// session's files) frozen; the spec is the file's with this name. Priced and refused as a
    /// creation is; a name already taken is [`RegistryError::AlreadyExists`].
    pub fn import(&self, name: String, file: model_file::ModelFile, bytes: &[u8]) -> Result<Arc<Session>, RegistryError> {
        let mut spec = file.spec;
        spec.name = name;
        spec.config.mode = crate::config::Mode::Frozen;
        if self.inner.read().by_name.contains_key(&spec.name) {
            return Err(RegistryError::AlreadyExists(spec.name));
        }
        match self.create_with(spec, Some((file.snapshot, file.steps, bytes)))? {
            (session, true) => Ok(session),
            (session, false) => Err(RegistryError::AlreadyExists(session.spec.name.clone())),
        }
    }

    fn create_with(&self, spec: SessionSpec, imported: Option<(Snapshot, u64, &[u8])>) -> Result<(Arc<Session>, bool), RegistryError> {
        let cost = self.cost_of(&spec)?;
        let name = spec.name.clone();
        {
            let mut inner = self.inner.write();
            if self.closed.load(Ordering::SeqCst) {
                return Err(RegistryError::ShuttingDown);
            }
            if let Some(id) = inner.by_name.get(&name) {
                let existing = inner.by_id[id].0.clone();
                return if existing.spec == spec { Ok((existing, false)) } else { Err(RegistryError::AlreadyExists(name)) };
            }
            if inner.pending.contains_key(&name) {
                return Err(RegistryError::BeingCreated(name));
            }
            if inner.by_id.len() + inner.pending.len() >= self.max_sessions {
                return Err(RegistryError::Full(self.max_sessions));
            }
            self.budget.admit_beside(&cost, inner.committed_bytes())?;
            inner.pending.insert(name.clone(), cost.bytes());
        }
        let id = uuid::Uuid::new_v4().to_string();
        let started = self.start_new(id.clone(), spec, imported);
        let mut inner = self.inner.write();
        inner.pending.remove(&name);
        let session = started?;
        if self.closed.load(Ordering::SeqCst) {
            drop(inner);
            session.shutdown();
            self.forget(&id);
            return Err(RegistryError::ShuttingDown);
        }
        inner.by_name.insert(name, id.clone());
        inner.by_id.insert(id, (session.clone(), cost.bytes()));
        Ok((session, true))
    }

    pub fn get(&self, id: &str) -> Option<Arc<Session>> {
        self.inner.read().by_id.get(id).map(|(s, _)| s.clone())
    }

    /// Makes `cfg` (the session's settings with runtime changes, validated) what session `id`
    /// runs, once it is priced as a creation would be; `Ok(None)` if there is no such session.
    pub fn update(&self, id: &str, cfg: AgentConfig) -> Result<Option<Arc<Session>>, RegistryError> {
        let Some(session) = self.get(id) else { return Ok(None) };
        let cost = SessionCost::of(session.spec.obs_dim, session.spec.act_dim, &cfg, self.concurrent_plans);
        self.budget.admit(&cost)?;
        let mut inner = self.inner.write();
        let others = inner.committed_bytes() - inner.by_id.get(id).map_or(0.0, |(_, bytes)| *bytes);
        self.budget.admit_beside(&cost, others)?;
        let Some(entry) = inner.by_id.get_mut(id) else { return Ok(None) };
        entry.1 = cost.bytes();
        session.apply_settings(cfg);
        Ok(Some(session))
    }

    pub fn list(&self) -> Vec<Arc<Session>> {
        let mut v: Vec<_> = self.inner.read().by_id.values().map(|(s, _)| s.clone()).collect();
        v.sort_by(|a, b| a.spec.name.cmp(&b.spec.name));
        v
    }

    /// Estimated bytes of every session held or being created.
    pub fn committed_bytes(&self) -> f64 {
        self.inner.read().committed_bytes()
    }

    pub fn remove(&self, id: &str) -> Option<Arc<Session>> {
        let mut inner = self.inner.write();
        let (s, _) = inner.by_id.remove(id)?;
        inner.by_name.remove(&s.spec.name);
        drop(inner);
        s.delete();
        self.forget(&s.id);
        Some(s)
    }

    /// Stops every trainer (each at its next check, a refit included) and refuses creations
    /// from now on.
    pub fn shutdown_all(&self) {
        self.closed.store(true, Ordering::SeqCst);
        let sessions: Vec<_> = self.inner.write().by_id.drain().map(|(_, (s, _))| s).collect();
        for s in &sessions {
            s.training.stop();
        }
        let deadline = Instant::now() + TRAINER_STOP_GRACE;
        for s in sessions {
            s.shutdown_by(deadline);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::Mode;

    /// A small lockstep agent on a toy 2-d system; `kernel` "none" for the MLP alone.
    fn session(kernel: &str) -> Arc<Session> {
        Session::start("t".into(), small_spec(kernel)).unwrap()
    }

    fn small_spec(kernel: &str) -> SessionSpec {
        let mut config = AgentConfig::default();
        config.mode = Mode::Lockstep;
        config.model.hidden_dim = 16;
        config.training.batch_size = 8;
        config.training.seed_steps = 20;
        config.planner.num_samples = 32;
        config.planner.num_policy_trajectories = 4;
        config.planner.num_elites = 8;
        config.gp.kernel = kernel.into();
        config.gp.num_inducing_points = 16;
        config.gp.mll_subsample = 16;
        SessionSpec { name: "t".into(), obs_dim: 2, act_dim: 1, action_low: vec![-2.0], action_high: vec![2.0], seed: 3, config }
    }

    /// One 20-step episode of s' = 0.9 s + 0.1 a, r = −|s|², truncated at its end; then waits
    /// until the trainer owes nothing.
    fn episode(s: &Session, e: u64) {
        s.store(transitions(e)).expect("in memory, nothing can refuse");
        wait_caught_up(s);
    }

    fn wait_caught_up(s: &Session) {
        let t0 = Instant::now();
        while !s.caught_up() {
            assert!(t0.elapsed() < Duration::from_secs(60), "trainer did not catch up");
            std::thread::sleep(Duration::from_millis(2));
        }
    }

    fn transitions(e: u64) -> Vec<StoredTransition> {
        (0..20u64)
            .map(|t| {
                let x = [(t as f32 * 0.3 + e as f32).sin(), (t as f32 * 0.2).cos()];
                let a = (t as f32 * 0.7).sin();
                StoredTransition {
                    episode: e,
                    step: t,
                    obs: x.to_vec(),
                    action: vec![a * 0.5],
                    reward: -(x[0] * x[0] + x[1] * x[1]),
                    next_obs: vec![0.9 * x[0] + 0.1 * a, 0.9 * x[1]],
                    terminated: false,
                    truncated: t == 19,
                }
            })
            .collect()
    }

    /// The reference's schedule: nothing owed while an episode runs; the initial block after
    /// the first episode that began once seeding was over, then one update per step of each
    /// later episode. Each counted episode's held-out error is measured on the model that
    /// planned it: the MLPs alone first, then with the correction of the previous refit.
    #[test]
    fn between_episodes_trains_only_at_episode_ends_and_measures_each_episode_held_out() {
        let mut spec = small_spec("rbf");
        spec.config.training.update_schedule = crate::config::UpdateSchedule::BetweenEpisodes;
        spec.config.training.initial_updates = Some(30);
        let s = Session::start("b".into(), spec).unwrap();
        episode(&s, 0);
        let st = s.status();
        assert_eq!((st.updates_due, st.updates_done), (0, 0), "a seed episode owes nothing");
        assert!(st.held_out.is_none());
        episode(&s, 1);
        let st = s.status();
        assert_eq!((st.updates_due, st.updates_done), (30, 30));
        let h = st.held_out.expect("measured");
        assert_eq!((h.episodes, h.transitions, h.horizon, h.model_version), (1, 20, 5, 0), "{h:?}");
        assert!(h.mlp.state_1.is_finite() && h.mlp.state_h.is_finite() && h.corrected.is_none(), "{h:?}");
        assert_eq!(st.gp.as_ref().map(|g| g.refits_done), Some(1));
        // Half an episode owes nothing more.
        let rest = transitions(2);
        s.store(rest[..10].to_vec()).unwrap();
        wait_caught_up(&s);
        assert_eq!(s.status().updates_due, 30);
        s.store(rest[10..].to_vec()).unwrap();
        wait_caught_up(&s);
        let st = s.status();
        assert_eq!((st.updates_due, st.updates_done), (50, 50));
        let h = st.held_out.expect("measured");
        assert_eq!(h.episodes, 2);
        let c = h.corrected.expect("the model that planned episode 2 carried the first refit's correction");
        assert!(c.state_1.is_finite() && c.reward_h.is_finite(), "{c:?}");
        assert_eq!(st.gp.map(|g| g.refits_done), Some(2));
        s.shutdown();
    }

    fn assert_plans_ok(s: &Session) {
        for _ in 0..5 {
            let p = s.plan(&[0.3, -0.2], false, true, PlanLimits::default()).unwrap();
            assert!(p.action.iter().all(|a| a.is_finite() && (-2.0..=2.0).contains(a)), "{:?}", p.action);
            assert!(p.value.is_finite());
        }
    }

    #[test]
    fn a_non_finite_model_is_never_published() {
        // MLP alone: the first publication after seeding is poisoned and refused.
        let s = session("none");
        s.inject_fault(Fault::NonFiniteWeights);
        episode(&s, 0);
        assert_eq!(s.current_snapshot().version, 0, "the poisoned model was published");
        assert!(s.status().trainer_state.contains("non-finite"), "{}", s.status().trainer_state);
        assert_plans_ok(&s);
        episode(&s, 1);
        assert!(s.current_snapshot().version >= 1 && s.current_snapshot().is_finite());
        s.shutdown();

        // With a GP: a refit published with poisoned weights is refused, the last good pair kept.
        let s = session("rbf");
        episode(&s, 0);
        let good = s.current_snapshot();
        assert!(good.correction.is_some());
        s.inject_fault(Fault::NonFiniteWeights);
        episode(&s, 1);
        let gp = s.status().gp.unwrap();
        assert_eq!(s.current_snapshot().version, good.version);
        assert_eq!((gp.refits_done, gp.refits_failed), (2, 1), "{gp:?}");
        assert!(gp.active && gp.last_error.contains("non-finite"), "{gp:?}");
        assert_plans_ok(&s);
        s.shutdown();
    }

    #[test]
    fn a_panicking_trainer_stops_its_session_training_not_the_process() {
        let s = session("none");
        s.inject_fault(Fault::Panic);
        let ts = (0..25u64).map(|t| StoredTransition {
            episode: 0,
            step: t,
            obs: vec![0.1 * t as f32, 0.0],
            action: vec![0.0],
            reward: 0.0,
            next_obs: vec![0.1 * t as f32, 0.1],
            terminated: false,
            truncated: false,
        });
        s.store(ts).unwrap();
        let t0 = Instant::now();
        while !s.status().trainer_state.contains("panicked") {
            assert!(t0.elapsed() < Duration::from_secs(30), "{}", s.status().trainer_state);
            std::thread::sleep(Duration::from_millis(5));
        }
        assert!(s.status().trainer_state.contains("injected fault"), "{}", s.status().trainer_state);
        assert!(crate::metrics::metrics().panics_caught.get() >= 1);
        assert_plans_ok(&s);
        s.shutdown();
    }

    #[test]
    fn a_failed_cholesky_keeps_the_last_good_snapshot_until_a_refit_succeeds() {
        let s = session("matern32");
        episode(&s, 0);
        let good = s.current_snapshot();
        assert!(good.correction.is_some() && s.status().gp.unwrap().active);
        s.inject_fault(Fault::FailingCholesky);
        episode(&s, 1);
        let gp = s.status().gp.unwrap();
        assert_eq!(s.current_snapshot().version, good.version, "a failed refit was published");
        assert!(Arc::ptr_eq(&s.current_snapshot(), &good));
        assert!(gp.last_error.contains("not positive definite"), "{gp:?}");
        assert_plans_ok(&s);
        episode(&s, 2);
        let gp = s.status().gp.unwrap();
        assert!(s.current_snapshot().version > good.version && gp.last_error.is_empty(), "{gp:?}");
        assert_eq!((gp.refits_done, gp.refits_failed), (3, 1));
        s.shutdown();
    }
}
