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

/// The trainer loop: one gradient update at a time while updates are due.
pub fn run_trainer(shared: Arc<TrainingShared>, mut model: WorldModel, seed: u64) {
    let mut rng = rand_pcg::Pcg64::seed_from_u64(seed ^ 0x7261_696e_6572);
    let mut version = shared.snapshot.load().version;
    let batch_size = shared.config.training.batch_size as usize;
    loop {
        if shared.shutdown.load(Ordering::SeqCst) {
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
