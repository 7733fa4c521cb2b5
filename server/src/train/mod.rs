//! Background training: the replay buffer and the trainer thread that turns stored
//! transitions into gradient updates and publishes each new model as an immutable snapshot.

pub mod replay;

use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::Arc;
use std::time::Duration;

use arc_swap::ArcSwap;
use parking_lot::{Condvar, Mutex};
use rand::SeedableRng;
use tokio::sync::watch;

use crate::config::AgentConfig;
use crate::world::{Losses, Snapshot, WorldModel};
use replay::ReplayBuffer;

/// Publish at least this often in updates, so real-time plans see progress during long
/// blocks (the first block after seeding is 800 updates on Pendulum).
const PUBLISH_EVERY: u64 = 50;

/// The trainer's position when it hands a checkpoint to be saved.
pub struct TrainerPosition<'a> {
    /// Version of the published snapshot the model's weights are.
    pub version: u64,
    pub updates_done: u64,
    pub stored: u64,
    pub losses: Losses,
    pub rng: &'a rand_pcg::Pcg64,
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
}

#[derive(Debug, Clone, PartialEq)]
pub enum TrainerState {
    Seeding,
    Training,
    Idle,
    Failed(String),
}

impl std::fmt::Display for TrainerState {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            TrainerState::Seeding => write!(f, "seeding"),
            TrainerState::Training => write!(f, "training"),
            TrainerState::Idle => write!(f, "idle"),
            TrainerState::Failed(why) => write!(f, "failed: {why}"),
        }
    }
}

/// State shared by the RPC side and the session's trainer thread. No lock here is held by
/// the trainer during a gradient step, so neither plans nor ingestion ever wait for one.
pub struct TrainingShared {
    pub config: AgentConfig,
    pub replay: Mutex<ReplayBuffer>,
    pub snapshot: ArcSwap<Snapshot>,
    pub progress: watch::Sender<Progress>,
    pub losses: Mutex<Losses>,
    pub state: Mutex<TrainerState>,
    pub updates_done: AtomicU64,
    pub checkpoint: Mutex<CheckpointStatus>,
    wake: Condvar,
    wake_lock: Mutex<()>,
    shutdown: AtomicBool,
}

impl TrainingShared {
    pub fn new(config: AgentConfig, replay: ReplayBuffer, initial: Snapshot) -> Arc<Self> {
        let (progress, _) = watch::channel(Progress::default());
        Arc::new(Self {
            config,
            replay: Mutex::new(replay),
            snapshot: ArcSwap::from_pointee(initial),
            progress,
            losses: Mutex::new(Losses::default()),
            state: Mutex::new(TrainerState::Seeding),
            updates_done: AtomicU64::new(0),
            checkpoint: Mutex::new(CheckpointStatus::default()),
            wake: Condvar::new(),
            wake_lock: Mutex::new(()),
            shutdown: AtomicBool::new(false),
        })
    }

    pub fn updates_due(&self) -> u64 {
        self.config.training.updates_due(self.progress.borrow().stored)
    }

    /// Records newly stored transitions and wakes the trainer.
    pub fn notify_stored(&self, stored: u64) {
        self.progress.send_modify(|p| p.stored = stored);
        let _guard = self.wake_lock.lock();
        self.wake.notify_one();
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

/// The trainer loop: one gradient update at a time while updates are due.
pub fn run_trainer(shared: Arc<TrainingShared>, model: WorldModel, seed: u64) {
    run_trainer_with(shared, model, trainer_rng(seed), None)
}

impl Checkpointing {
    fn save(&mut self, shared: &TrainingShared, model: &WorldModel, version: u64, done: u64, rng: &rand_pcg::Pcg64) {
        let pos = TrainerPosition { version, updates_done: done, stored: shared.progress.borrow().stored, losses: *shared.losses.lock(), rng };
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

/// [`run_trainer`] from a given RNG state, checkpointing when `checkpointing` is given.
/// The starting version and update count are the shared snapshot's and `updates_done`.
pub fn run_trainer_with(shared: Arc<TrainingShared>, mut model: WorldModel, mut rng: rand_pcg::Pcg64, mut checkpointing: Option<Checkpointing>) {
    let mut version = shared.snapshot.load().version;
    let batch_size = shared.config.training.batch_size as usize;
    loop {
        if shared.shutdown.load(Ordering::SeqCst) {
            if let Some(ck) = checkpointing.as_mut() {
                let done = shared.updates_done.load(Ordering::SeqCst);
                if done > shared.checkpoint.lock().updates {
                    // Publish what the updates since the last publication made, so that the
                    // checkpoint is of a served model.
                    let current = shared.snapshot.load_full();
                    if current.updates < done {
                        match model.snapshot(version + 1, done) {
                            Ok(snap) if snap.is_finite() => {
                                version += 1;
                                shared.snapshot.store(Arc::new(snap));
                            }
                            _ => return,
                        }
                    }
                    ck.save(&shared, &model, version, done, &rng);
                }
            }
            return;
        }
        let done = shared.updates_done.load(Ordering::SeqCst);
        let due = shared.updates_due();
        if done >= due {
            let stored = shared.progress.borrow().stored;
            *shared.state.lock() = if stored < shared.config.training.seed_steps as u64 { TrainerState::Seeding } else { TrainerState::Idle };
            let mut guard = shared.wake_lock.lock();
            if shared.updates_due() <= done && !shared.shutdown.load(Ordering::SeqCst) {
                shared.wake.wait_for(&mut guard, Duration::from_millis(200));
            }
            continue;
        }
        let sampled = shared.replay.lock().sample(batch_size, &mut rng);
        let Some((batch, slots)) = sampled else {
            shared.progress.send_modify(|p| p.starved = true);
            let mut guard = shared.wake_lock.lock();
            shared.wake.wait_for(&mut guard, Duration::from_millis(200));
            continue;
        };
        if matches!(*shared.state.lock(), TrainerState::Seeding | TrainerState::Idle) {
            *shared.state.lock() = TrainerState::Training;
        }
        let outcome = match model.update(&batch, &mut rng) {
            Ok(o) => o,
            Err(e) => {
                tracing::error!(error = %e, "training step failed; the trainer stops");
                *shared.state.lock() = TrainerState::Failed(format!("training step: {e}"));
                return;
            }
        };
        shared.replay.lock().update_priorities(&slots, &outcome.priorities);
        *shared.losses.lock() = outcome.losses;
        let done = done + 1;
        shared.updates_done.store(done, Ordering::SeqCst);
        if done == due || done % PUBLISH_EVERY == 0 {
            match model.snapshot(version + 1, done) {
                Ok(snap) if snap.is_finite() && outcome.losses.is_finite() => {
                    version += 1;
                    shared.snapshot.store(Arc::new(snap));
                    if let Some(ck) = checkpointing.as_mut() {
                        let last = { let st = shared.checkpoint.lock(); st.updates.max(st.attempted) };
                        if done >= last + ck.every_updates {
                            ck.save(&shared, &model, version, done, &rng);
                        }
                    }
                }
                Ok(_) => {
                    tracing::warn!(updates = done, "model has non-finite weights or losses; not published");
                    *shared.state.lock() = TrainerState::Failed("non-finite model; last good snapshot kept".into());
                }
                Err(e) => tracing::error!(error = %e, "snapshot export failed"),
            }
        }
        // After publication, so a lockstep waiter released here plans with the new model.
        shared.progress.send_modify(|p| {
            p.updates_done = done;
            p.starved = false;
        });
    }
}
