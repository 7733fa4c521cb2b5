//! Background training: the replay buffer and the trainer thread that turns stored
//! transitions into gradient updates and GP refits, and publishes each new model as an
//! immutable snapshot.
//!
//! With a GP correction, a snapshot's MLP weights and correction always belong together:
//! once the first refit is published, new weights reach the planner only with the refit
//! fitted to their residuals (so within an episode the planner's model is fixed, as in the
//! reference, whose updates all run between episodes).

pub mod gp;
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
use gp::{GpCheckpoint, GpFitter, GpStatus};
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
    /// Episodes that ended once seeding was over (the default refit cadence counts them).
    pub episodes_ended: u64,
    /// GP refits attempted (successful or not).
    pub refits_done: u64,
}

impl Progress {
    /// Whether the trainer owes nothing for what has been stored: the lockstep condition.
    pub fn caught_up(&self, cfg: &AgentConfig) -> bool {
        self.starved || (self.updates_done >= cfg.training.updates_due(self.stored) && self.refits_done >= self.refits_due(cfg))
    }

    pub fn refits_due(&self, cfg: &AgentConfig) -> u64 {
        cfg.gp.refits_due(self.stored, self.episodes_ended, cfg.training.seed_steps as u64)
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
    /// The model plans use: swapped whole, only through [`Self::publish`].
    snapshot: ArcSwap<Snapshot>,
    pub progress: watch::Sender<Progress>,
    pub losses: Mutex<Losses>,
    pub state: Mutex<TrainerState>,
    pub updates_done: AtomicU64,
    pub gp_status: Mutex<Option<GpStatus>>,
    faults: Mutex<Vec<Fault>>,
    /// Why the latest refused publication was refused (kept until a later one succeeds).
    pub refused: Mutex<Option<String>>,
    pub checkpoint: Mutex<CheckpointStatus>,
    wake: Condvar,
    wake_lock: Mutex<()>,
    /// Raised by [`Self::stop`]; shared with the GP refit, which stops at its next stage.
    shutdown: Arc<AtomicBool>,
}

impl TrainingShared {
    pub fn new(config: AgentConfig, replay: ReplayBuffer, initial: Snapshot) -> Arc<Self> {
        let (progress, _) = watch::channel(Progress::default());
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
            faults: Mutex::new(Vec::new()),
            refused: Mutex::new(None),
            checkpoint: Mutex::new(CheckpointStatus::default()),
            wake: Condvar::new(),
            wake_lock: Mutex::new(()),
            shutdown: Arc::new(AtomicBool::new(false)),
        })
    }

    pub fn updates_due(&self) -> u64 {
        self.config.training.updates_due(self.progress.borrow().stored)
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

    /// Records newly stored transitions (`episodes_ended` more of which closed an episode after
    /// seeding) and wakes the trainer.
    pub fn notify_stored(&self, stored: u64, episodes_ended: u64) {
        self.progress.send_modify(|p| {
            p.stored = stored;
            p.episodes_ended += episodes_ended;
        });
        let _guard = self.wake_lock.lock();
        self.wake.notify_one();
    }

    /// Arms `fault` for the trainer's next publication or refit (fault-injection tests).
    pub fn inject(&self, fault: Fault) {
        self.faults.lock().push(fault);
    }

    fn take_fault(&self, fault: Fault) -> bool {
        let mut f = self.faults.lock();
        let hit = f.iter().position(|x| *x == fault);
        hit.map(|i| f.remove(i)).is_some()
    }

    /// The injected NaN of [`Fault::NonFiniteWeights`], if armed.
    fn maybe_poison(&self, snap: &mut Snapshot) {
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

/// The trainer loop: one gradient update at a time while updates are due, and a GP refit
/// whenever one is due and the updates owed at its trigger are done.
pub fn run_trainer(shared: Arc<TrainingShared>, model: WorldModel, seed: u64) {
    run_trainer_with(shared, model, trainer_rng(seed), None, seed, None)
}

impl Checkpointing {
    fn save(&mut self, shared: &TrainingShared, model: &WorldModel, version: u64, done: u64, rng: &rand_pcg::Pcg64, gp: Option<&GpCheckpoint>) {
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

/// [`run_trainer`] from a given RNG state, checkpointing when `checkpointing` is given.
/// The starting version and update count are the shared snapshot's and `updates_done`;
/// `seed` (the session's) seeds the GP's own random stream unless `restored` brings a fitter.
pub fn run_trainer_with(
    shared: Arc<TrainingShared>,
    mut model: WorldModel,
    mut rng: rand_pcg::Pcg64,
    mut checkpointing: Option<Checkpointing>,
    seed: u64,
    restored: Option<RestoredGp>,
) {
    crate::simd::flush_denormals();
    let mut version = shared.snapshot().version;
    let batch_size = shared.config.training.batch_size as usize;
    let cfg = shared.config.clone();
    let (restored_fitter, mut gp_checkpoint) = match restored {
        Some(r) => (Some(r.fitter), r.published),
        None => (None, None),
    };
    // The refit's parallel work runs on the session's own threads, so it never queues in front
    // of plans on the planning pool; the OS shares the cores.
    let mut gp = match cfg.gp.kernel_kind() {
        None => None,
        Some(kind) => {
            let pool = rayon::ThreadPoolBuilder::new()
                .num_threads(std::thread::available_parallelism().map_or(2, |n| n.get()))
                .thread_name(|i| format!("gp-refit-{i}"))
                .start_handler(|_| crate::simd::flush_denormals())
                .build();
            match pool {
                Ok(pool) => {
                    let mut fitter = restored_fitter.unwrap_or_else(|| GpFitter::new(kind, model.obs_dim(), model.act_dim(), &cfg.gp, seed));
                    fitter.cancel_on(shared.shutdown.clone());
                    Some((fitter, pool))
                }
                Err(e) => {
                    *shared.state.lock() = TrainerState::Failed(format!("could not start the refit threads: {e}"));
                    return;
                }
            }
        }
    };
    let mut gp_published = gp_checkpoint.is_some();
    // Stored transitions when the pending refit fell due: it runs once the updates owed for
    // them are done, even if a real-time stream keeps more updates owed meanwhile.
    let mut refit_trigger: Option<u64> = None;
    loop {
        if shared.shutdown.load(Ordering::SeqCst) {
            if let Some(ck) = checkpointing.as_mut() {
                let done = shared.updates_done.load(Ordering::SeqCst);
                if done > shared.checkpoint.lock().updates {
                    // Publish what the updates since the last publication made, so that the
                    // checkpoint is of a served model.
                    let current = shared.snapshot();
                    if current.updates < done && gp_published {
                        // Weights travel only with their refit: checkpoint the served model's
                        // position instead of publishing unfitted weights.
                        return;
                    }
                    if current.updates < done {
                        match model.snapshot(version + 1, done) {
                            Ok(snap) if snap.is_finite() => {
                                version += 1;
                                shared.publish(snap);
                            }
                            _ => return,
                        }
                    }
                    ck.save(&shared, &model, version, done, &rng, gp_checkpoint.as_ref());
                }
            }
            return;
        }
        let done = shared.updates_done.load(Ordering::SeqCst);
        let due = shared.updates_due();
        let p = *shared.progress.borrow();
        let refits_due = p.refits_due(&cfg);
        if let Some((fitter, pool)) = gp.as_mut() {
            let trigger = *refit_trigger.get_or_insert(p.stored);
            if p.refits_done >= refits_due {
                refit_trigger = None;
            } else if done >= cfg.training.updates_due(trigger) || p.starved {
                refit_trigger = None;
                let snap = model.snapshot(version + 1, done);
                let failing = shared.take_fault(Fault::FailingCholesky);
                let fitter_before_refit = fitter.state();
                let outcome = snap
                    .map_err(|e| e.to_string())
                    .and_then(|snap| pool.install(|| fitter.refit(&shared.replay, &snap, failing)).map(|r| (snap, r)).map_err(|e| e.to_string()));
                let mut status = shared.gp_status.lock();
                let st = status.get_or_insert_with(GpStatus::default);
                st.refits_done += 1;
                st.last_mll = fitter.last_mll.unwrap_or(f64::NAN);
                st.hyper_steps_failed = fitter.failed_steps;
                match outcome {
                    Ok((mut snap, (correction, report, stored))) => {
                        snap.correction = Some(Arc::new(correction));
                        shared.maybe_poison(&mut snap);
                        if snap.is_finite() {
                            version += 1;
                            st.active = true;
                            st.num_inducing = report.num_inducing.iter().map(|&m| m as u32).collect();
                            st.last_refit_s = report.total_s;
                            crate::metrics::observe_gp_refit(std::time::Duration::from_secs_f64(report.total_s));
                            st.refit_transitions = stored;
                            st.last_error.clear();
                            tracing::info!(version, transitions = stored, seconds = report.total_s, inducing = ?st.num_inducing, "GP refit published");
                            shared.publish(snap);
                            gp_published = true;
                            let provenance = GpCheckpoint { fitter_before_refit, refit_stored: stored, refits_done: refits_due, status: st.clone() };
                            let provenance = &*gp_checkpoint.insert(provenance);
                            if let Some(ck) = checkpointing.as_mut() {
                                let last = {
                                    let st = shared.checkpoint.lock();
                                    st.updates.max(st.attempted)
                                };
                                if done >= last + ck.every_updates {
                                    ck.save(&shared, &model, version, done, &rng, Some(provenance));
                                }
                            }
                        } else {
                            st.refits_failed += 1;
                            st.last_error = "non-finite weights with the refit; last good snapshot kept".into();
                            tracing::warn!("refit produced a non-finite model; not published");
                        }
                    }
                    Err(e) => {
                        st.refits_failed += 1;
                        st.last_error = format!("refit failed: {e}; {}", if gp_published { "last good snapshot kept" } else { "planning with the MLP alone" });
                        tracing::warn!(error = %e, "GP refit failed; not published");
                    }
                }
                drop(status);
                shared.progress.send_modify(|p| p.refits_done = refits_due);
                continue;
            }
        }
        if done >= due {
            let stored = p.stored;
            *shared.state.lock() = if stored < shared.config.training.seed_steps as u64 { TrainerState::Seeding } else { TrainerState::Idle };
            let mut guard = shared.wake_lock.lock();
            let owed = |s: &TrainingShared| {
                let p = *s.progress.borrow();
                s.updates_due() > done || (gp.is_some() && p.refits_done < p.refits_due(&cfg))
            };
            if !owed(&shared) && !shared.shutdown.load(Ordering::SeqCst) {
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
        if shared.take_fault(Fault::Panic) {
            panic!("injected fault: a training step panicked");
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
        if let Some((fitter, pool)) = gp.as_mut() {
            pool.install(|| fitter.hyper_steps(&shared.replay, &model));
        }
        let done = done + 1;
        shared.updates_done.store(done, Ordering::SeqCst);
        // Once a correction is live, weights travel only with the refit fitted to them.
        if !gp_published && (done == due || done.is_multiple_of(PUBLISH_EVERY)) {
            let snap = model.snapshot(version + 1, done).map(|mut s| {
                shared.maybe_poison(&mut s);
                s
            });
            match snap {
                Ok(snap) if snap.is_finite() && outcome.losses.is_finite() => {
                    version += 1;
                    shared.publish(snap);
                    *shared.refused.lock() = None;
                    if let Some(ck) = checkpointing.as_mut() {
                        let last = {
                            let st = shared.checkpoint.lock();
                            st.updates.max(st.attempted)
                        };
                        if done >= last + ck.every_updates {
                            ck.save(&shared, &model, version, done, &rng, None);
                        }
                    }
                }
                Ok(_) => {
                    tracing::warn!(updates = done, "model has non-finite weights or losses; not published");
                    *shared.refused.lock() = Some(format!("model after {done} updates was non-finite; last good snapshot kept"));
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
