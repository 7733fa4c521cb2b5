//! Background training: the replay buffer ([`replay`]), the trainer thread that turns stored
//! transitions into gradient updates and GP refits and publishes each new model as an
//! immutable snapshot ([`trainer`]; the GP's side in [`gp`]), and the state they share with
//! the RPC side ([`TrainingShared`]).
//!
//! With a GP correction, a snapshot's MLP weights and correction always belong together:
//! once the first refit is published, new weights reach the planner only with the refit
//! fitted to their residuals (so within an episode the planner's model is fixed, as in the
//! reference, whose updates all run between episodes).

pub mod gp;
pub mod replay;
pub mod schedule;
pub mod trainer;

pub use trainer::{run_trainer, run_trainer_with};

use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::Arc;

use arc_swap::ArcSwap;
use parking_lot::{Condvar, Mutex};
use rand::SeedableRng;
use tokio::sync::watch;

use crate::config::AgentConfig;
use crate::world::model_error::HeldOutError;
use crate::world::{Losses, Snapshot, WorldModel};
use gp::{GpCheckpoint, GpFitter, GpStatus};
use replay::ReplayBuffer;
use schedule::Episodes;

/// Publish at least this often in updates, so real-time plans see progress during long
/// blocks (the first block after seeding is 800 updates on Pendulum).
pub(crate) const PUBLISH_EVERY: u64 = 50;

/// The trainer's position when it hands a checkpoint to be saved.
pub struct TrainerPosition<'a> {
    /// Version of the published snapshot the model's weights are.
    pub version: u64,
    pub updates_done: u64,
    pub stored: u64,
    pub losses: Losses,
    pub rng: &'a rand_pcg::Pcg64,
    /// The published correction's provenance, once one is live (the model's weights are then
    /// those it was fitted to).
    pub gp: Option<&'a GpCheckpoint>,
}

/// A GP fitter a restore handed over: its saved state, and the checkpoint whose correction it
/// rebuilt and published (`None` if that failed: the trainer then refits when one is owed).
pub struct RestoredGp {
    pub fitter: GpFitter,
    pub published: Option<GpCheckpoint>,
}

/// Periodic checkpoints of the trainer's state. The session supplies where they go; the
/// trainer only decides when (always of a just-published model, so a restored snapshot is
/// exactly one that was served).
pub struct Checkpointing {
    /// Checkpoint after a publication once this many updates have passed since the last one
    /// (and once more when the trainer stops).
    pub every_updates: u64,
    pub save: Box<dyn FnMut(&WorldModel, &TrainerPosition) -> anyhow::Result<()> + Send>,
}

/// The latest checkpoint, for status.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct CheckpointStatus {
    pub version: u64,
    pub updates: u64,
    /// Set when the latest attempt failed (the previous checkpoint stays the one restored).
    pub error: Option<String>,
    /// Updates at the latest attempt: after a failure the next try waits another period.
    pub attempted: u64,
}

/// What lockstep waiters watch.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct Progress {
    pub stored: u64,
    pub updates_done: u64,
    /// The trainer owes updates but the replay holds no complete sequence to sample yet.
    pub starved: bool,
    /// The episode ends stored so far, as the schedules count them.
    pub episodes: Episodes,
    /// GP refits attempted (successful or not).
    pub refits_done: u64,
    /// Counted episodes whose held-out model error has been measured.
    pub episodes_diagnosed: u64,
}

impl Progress {
    /// Whether the trainer owes nothing for what has been stored: the lockstep condition.
    pub fn caught_up(&self, cfg: &AgentConfig) -> bool {
        self.starved
            || (self.updates_done >= self.updates_due(cfg) && self.refits_done >= self.refits_due(cfg) && self.episodes_diagnosed >= self.episodes.ended)
    }

    pub fn updates_due(&self, cfg: &AgentConfig) -> u64 {
        schedule::updates_due(&cfg.training, self.stored, &self.episodes)
    }

    pub fn refits_due(&self, cfg: &AgentConfig) -> u64 {
        schedule::refits_due(cfg, self.stored, &self.episodes)
    }
}

/// A fault a test arms (one-shot) to check that what it breaks never reaches the planner.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Fault {
    /// The next model to be published gets a NaN weight.
    NonFiniteWeights,
    /// The next refit's inducing-point Cholesky fails as an indefinite K_ZZ would.
    FailingCholesky,
    /// The next gradient update panics, as a bug in a training step would.
    Panic,
}

#[derive(Debug, Clone, PartialEq)]
pub enum TrainerState {
    Seeding,
    Training,
    Idle,
    Frozen,
    Failed(String),
}

impl std::fmt::Display for TrainerState {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            TrainerState::Seeding => write!(f, "seeding"),
            TrainerState::Training => write!(f, "training"),
            TrainerState::Idle => write!(f, "idle"),
            TrainerState::Frozen => write!(f, "frozen"),
            TrainerState::Failed(why) => write!(f, "failed: {why}"),
        }
    }
}

/// State shared by the RPC side and the session's trainer thread. The trainer ([`trainer`])
/// is its one writer, but for a restore setting where a restored session stood
/// ([`Self::restore_position`], [`Self::restore_gp`]) and ingestion adding to the replay
/// ([`Self::replay`], [`Self::notify_stored`]); everything else reads it through the methods
/// below. No lock here is held by the trainer during a gradient step, so neither plans nor
/// ingestion ever wait for one.
pub struct TrainingShared {
    config: AgentConfig,
    replay: Mutex<ReplayBuffer>,
    /// The model plans use: swapped whole, only through [`Self::publish`].
    snapshot: ArcSwap<Snapshot>,
    progress: watch::Sender<Progress>,
    losses: Mutex<Losses>,
    state: Mutex<TrainerState>,
    updates_done: AtomicU64,
    gp_status: Mutex<Option<GpStatus>>,
    held_out: Mutex<Option<HeldOutError>>,
    faults: Mutex<Vec<Fault>>,
    /// Why the latest refused publication was refused (kept until a later one succeeds).
    refused: Mutex<Option<String>>,
    checkpoint: Mutex<CheckpointStatus>,
    pub(crate) wake: Condvar,
    pub(crate) wake_lock: Mutex<()>,
    /// Raised by [`Self::stop`]; shared with the GP refit, which stops at its next stage.
    pub(crate) shutdown: Arc<AtomicBool>,
    /// A frozen session trains nothing until it is thawed.
    frozen: AtomicBool,
}

impl TrainingShared {
    pub fn new(config: AgentConfig, replay: ReplayBuffer, initial: Snapshot) -> Arc<Self> {
        let (progress, _) = watch::channel(Progress::default());
        let frozen = config.mode == crate::config::Mode::Frozen;
        let gp_status = config.gp.kernel_kind().map(|_| GpStatus { kernel: config.gp.kernel.clone(), last_mll: f64::NAN, ..GpStatus::default() });
        Arc::new(Self {
            config,
            replay: Mutex::new(replay),
            snapshot: ArcSwap::from_pointee(initial),
            progress,
            losses: Mutex::new(Losses::default()),
            state: Mutex::new(TrainerState::Seeding),
            updates_done: AtomicU64::new(0),
            gp_status: Mutex::new(gp_status),
            held_out: Mutex::new(None),
            faults: Mutex::new(Vec::new()),
            refused: Mutex::new(None),
            checkpoint: Mutex::new(CheckpointStatus::default()),
            frozen: AtomicBool::new(frozen),
            wake: Condvar::new(),
            wake_lock: Mutex::new(()),
            shutdown: Arc::new(AtomicBool::new(false)),
        })
    }

    pub fn updates_due(&self) -> u64 {
        self.progress.borrow().updates_due(&self.config)
    }

    pub fn config(&self) -> &AgentConfig {
        &self.config
    }

    /// The replay, which ingestion appends to (then [`Self::notify_stored`]) and refits read.
    pub fn replay(&self) -> &Mutex<ReplayBuffer> {
        &self.replay
    }

    pub fn progress(&self) -> Progress {
        *self.progress.borrow()
    }

    pub fn subscribe(&self) -> watch::Receiver<Progress> {
        self.progress.subscribe()
    }

    pub fn updates_done(&self) -> u64 {
        self.updates_done.load(Ordering::SeqCst)
    }

    pub fn losses(&self) -> Losses {
        *self.losses.lock()
    }

    pub fn gp_status(&self) -> Option<GpStatus> {
        self.gp_status.lock().clone()
    }

    /// The latest held-out model error (none before the first counted episode ends).
    pub fn held_out(&self) -> Option<HeldOutError> {
        self.held_out.lock().clone()
    }

    pub fn checkpoint_status(&self) -> CheckpointStatus {
        self.checkpoint.lock().clone()
    }

    /// The trainer's state as status reports it, with why the latest publication was refused.
    pub fn state_line(&self) -> String {
        match &*self.refused.lock() {
            None => self.state.lock().to_string(),
            Some(why) => format!("{} (publication refused: {why})", self.state.lock()),
        }
    }

    /// Where a restored session stood: its updates, latest losses and checkpoint, and the
    /// episode ends of its log (the replay already holds the log's transitions; their
    /// held-out errors are not measured again).
    pub fn restore_position(&self, updates: u64, losses: Losses, checkpoint: Option<CheckpointStatus>, episodes: Episodes) {
        self.updates_done.store(updates, Ordering::SeqCst);
        *self.losses.lock() = losses;
        if let Some(c) = checkpoint {
            *self.checkpoint.lock() = c;
        }
        let stored = self.replay.lock().stored();
        self.progress.send_modify(|pr| {
            pr.stored = stored;
            pr.updates_done = updates;
            pr.episodes = episodes;
            pr.episodes_diagnosed = episodes.ended;
        });
    }

    /// A restored correction: its status and the refits behind it.
    pub fn restore_gp(&self, status: GpStatus, refits_done: u64) {
        *self.gp_status.lock() = Some(status);
        self.progress.send_modify(|p| p.refits_done = refits_done);
    }

    /// Why a saved correction could not be rebuilt (status shows it as the GP's last error).
    pub fn record_gp_error(&self, note: &str) {
        if let Some(st) = self.gp_status.lock().as_mut() {
            st.last_error = note.to_owned();
        }
    }

    /// The model plans use now.
    pub fn snapshot(&self) -> Arc<Snapshot> {
        self.snapshot.load_full()
    }

    /// Makes `snap` the model every later plan uses. The one place a snapshot is published:
    /// the trainer after an update or a refit, and a restore rebuilding the served correction.
    pub fn publish(&self, snap: Snapshot) {
        debug_assert!(snap.is_finite(), "a non-finite snapshot reached publication");
        self.snapshot.store(Arc::new(snap));
    }

    /// Records the transitions stored so far and their episode ends, and wakes the trainer.
    /// Ingestion calls it under the replay's lock, so the counts only grow.
    pub fn notify_stored(&self, stored: u64, episodes: Episodes) {
        self.progress.send_modify(|p| {
            p.stored = stored;
            p.episodes = episodes;
        });
        let _guard = self.wake_lock.lock();
        self.wake.notify_one();
    }

    /// Freezes (no updates, refits or measurements) or thaws the trainer, and wakes it.
    pub fn set_frozen(&self, frozen: bool) {
        self.frozen.store(frozen, Ordering::SeqCst);
        let _guard = self.wake_lock.lock();
        self.wake.notify_one();
    }

    pub fn is_frozen(&self) -> bool {
        self.frozen.load(Ordering::SeqCst)
    }

    /// Arms `fault` for the trainer's next publication or refit (fault-injection tests).
    pub fn inject(&self, fault: Fault) {
        self.faults.lock().push(fault);
    }

    pub(crate) fn take_fault(&self, fault: Fault) -> bool {
        let mut f = self.faults.lock();
        let hit = f.iter().position(|x| *x == fault);
        hit.map(|i| f.remove(i)).is_some()
    }

    /// The injected NaN of [`Fault::NonFiniteWeights`], if armed.
    pub(crate) fn maybe_poison(&self, snap: &mut Snapshot) {
        if self.take_fault(Fault::NonFiniteWeights) {
            snap.dynamics.layers[0].bias[0] = f32::NAN;
        }
    }

    pub fn stop(&self) {
        self.shutdown.store(true, Ordering::SeqCst);
        let _guard = self.wake_lock.lock();
        self.wake.notify_all();
    }
}

/// The trainer's RNG for a session seed (before any checkpoint restores a later state).
pub fn trainer_rng(seed: u64) -> rand_pcg::Pcg64 {
    rand_pcg::Pcg64::seed_from_u64(seed ^ 0x7261_696e_6572)
}

impl Checkpointing {
    pub(crate) fn save(&mut self, shared: &TrainingShared, model: &WorldModel, version: u64, done: u64, rng: &rand_pcg::Pcg64, gp: Option<&GpCheckpoint>) {
        let pos = TrainerPosition { version, updates_done: done, stored: shared.progress.borrow().stored, losses: *shared.losses.lock(), rng, gp };
        let started = std::time::Instant::now();
        let result = (self.save)(model, &pos);
        let mut st = shared.checkpoint.lock();
        match result {
            Ok(()) => {
                tracing::debug!(version, updates = done, ms = started.elapsed().as_millis() as u64, "checkpoint saved");
                *st = CheckpointStatus { version, updates: done, error: None, attempted: done };
            }
            Err(e) => {
                tracing::error!(version, updates = done, error = %e, "checkpoint failed; the previous one stays");
                st.error = Some(format!("checkpoint at {done} updates failed: {e}"));
                st.attempted = done;
            }
        }
    }
}
