//! The trainer thread of one session: where gradient updates run, where a GP refit is
//! triggered and published, and when checkpoints are taken. `Trainer::run` reads the position
//! once per iteration and does one of: `refit_and_publish` (a refit is due and the updates
//! owed at its trigger are done), `wait_for_work` (nothing owed), `step` (one update, then a
//! publication on the cadence); `checkpoint_if_due` is the one checkpoint cadence of both
//! publications, `final_checkpoint` the one at shutdown.

use std::sync::atomic::Ordering;
use std::sync::Arc;
use std::time::Duration;

use super::gp::{GpCheckpoint, GpFitter, GpStatus};
use super::{trainer_rng, Checkpointing, Fault, Progress, RestoredGp, TrainerState, TrainingShared, PUBLISH_EVERY};
use crate::config::AgentConfig;
use crate::world::model_error::{prediction_error, HeldOutError};
use crate::world::WorldModel;

/// The trainer loop: one gradient update at a time while updates are due, and a GP refit
/// whenever one is due and the updates owed at its trigger are done.
pub fn run_trainer(shared: Arc<TrainingShared>, model: WorldModel, seed: u64) {
    run_trainer_with(shared, model, trainer_rng(seed), None, seed, None)
}

/// [`run_trainer`] from a given RNG state, checkpointing when `checkpointing` is given.
/// The starting version and update count are the shared snapshot's and `updates_done`;
/// `seed` (the session's) seeds the GP's own random stream unless `restored` brings a fitter.
pub fn run_trainer_with(
    shared: Arc<TrainingShared>,
    model: WorldModel,
    rng: rand_pcg::Pcg64,
    checkpointing: Option<Checkpointing>,
    seed: u64,
    restored: Option<RestoredGp>,
) {
    crate::simd::flush_denormals();
    let watched = shared.clone();
    let run = std::panic::AssertUnwindSafe(move || {
        if let Some(trainer) = Trainer::new(shared, model, rng, checkpointing, seed, restored) {
            trainer.run();
        }
    });
    // A panic stops this session's training (reported in its status), not the server: the
    // session keeps serving its last published model.
    if let Err(p) = std::panic::catch_unwind(run) {
        let why = crate::panic_message(&*p);
        crate::metrics::metrics().panics_caught.inc();
        tracing::error!(panic = %why, "a trainer panicked; the session serves its last model");
        *watched.state.lock() = TrainerState::Failed(format!("the trainer panicked: {why}"));
    }
}

/// What one iteration of the loop decided.
enum Next {
    /// Go round again.
    Again,
    /// The trainer stops (a failure already reported in its state).
    Stop,
}

/// Everything the trainer thread owns.
struct Trainer {
    shared: Arc<TrainingShared>,
    cfg: AgentConfig,
    model: WorldModel,
    rng: rand_pcg::Pcg64,
    checkpointing: Option<Checkpointing>,
    /// The session's own threads for its updates' row blocks and the GP's parallel work, at
    /// the trainer thread's nice value: training never queues in front of plans on the
    /// planning pool nor waits behind another session's refit.
    pool: rayon::ThreadPool,
    gp: Option<GpFitter>,
    /// Version of the latest published snapshot.
    version: u64,
    /// Whether a correction is live: then new weights reach the planner only with the refit
    /// fitted to them.
    gp_published: bool,
    /// The live correction's provenance, saved with checkpoints.
    gp_checkpoint: Option<GpCheckpoint>,
    /// Updates owed when the pending refit fell due: it runs once they are done, even if a
    /// real-time stream keeps more updates owed meanwhile.
    refit_trigger: Option<u64>,
}

impl Trainer {
    fn new(
        shared: Arc<TrainingShared>,
        model: WorldModel,
        rng: rand_pcg::Pcg64,
        checkpointing: Option<Checkpointing>,
        seed: u64,
        restored: Option<RestoredGp>,
    ) -> Option<Self> {
        let version = shared.snapshot().version;
        let cfg = shared.config.clone();
        let (restored_fitter, gp_checkpoint) = match restored {
            Some(r) => (Some(r.fitter), r.published),
            None => (None, None),
        };
        // As the trainer's own thread: a lockstep plan waits for its trainer, so only real-time
        // sessions' training runs below planning.
        let lockstep = cfg.mode == crate::config::Mode::Lockstep;
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(std::thread::available_parallelism().map_or(2, |n| n.get()))
            .thread_name(|i| format!("train-pool-{i}"))
            .start_handler(move |_| {
                crate::simd::flush_denormals();
                if !lockstep {
                    crate::sched::enter_trainer_thread();
                }
            })
            .build();
        let pool = match pool {
            Ok(pool) => pool,
            Err(e) => {
                *shared.state.lock() = TrainerState::Failed(format!("could not start the training threads: {e}"));
                return None;
            }
        };
        let gp = cfg.gp.kernel_kind().map(|kind| {
            let mut fitter = restored_fitter.unwrap_or_else(|| GpFitter::new(kind, model.obs_dim(), model.act_dim(), &cfg.gp, seed));
            fitter.cancel_on(shared.shutdown.clone());
            fitter
        });
        let gp_published = gp_checkpoint.is_some();
        Some(Self { shared, cfg, model, rng, checkpointing, pool, gp, version, gp_published, gp_checkpoint, refit_trigger: None })
    }

    fn run(mut self) {
        loop {
            if self.shared.shutdown.load(Ordering::SeqCst) {
                self.final_checkpoint();
                return;
            }
            if self.shared.is_frozen() {
                self.wait_while_frozen();
                continue;
            }
            // One reading of the position per iteration, which every decision below uses.
            let done = self.shared.updates_done.load(Ordering::SeqCst);
            let due = self.shared.updates_due();
            let p = *self.shared.progress.borrow();
            if p.episodes_diagnosed < p.episodes.ended {
                self.measure_held_out(&p);
                continue;
            }
            let refits_due = p.refits_due(&self.cfg);
            if self.refit_is_due(&p, refits_due, done) {
                self.refit_and_publish(done, refits_due);
                continue;
            }
            if done >= due {
                self.wait_for_work(done, p.stored);
                continue;
            }
            if let Next::Stop = self.step(done, due) {
                return;
            }
        }
    }

    /// Measures the served model on the newest counted episode, before any update learns from
    /// it (under the between-episodes schedule; per step, the MLPs have trained on all but its
    /// last transitions, the correction on none). Reads the model and the replay only: a
    /// seeded run trains exactly as without it.
    fn measure_held_out(&mut self, p: &Progress) {
        let model = self.shared.snapshot();
        let rows = p.episodes.last.and_then(|(first, end)| {
            let replay = self.shared.replay.lock();
            replay.slots_of(first, end).map(|slots| replay.gp_rows(&slots))
        });
        if let Some((x, y)) = rows {
            let horizon = self.cfg.planner.horizon as usize;
            let mlp = prediction_error(&model, x.as_ref(), y.as_ref(), horizon, false);
            let corrected = model.correction.as_ref().and_then(|_| prediction_error(&model, x.as_ref(), y.as_ref(), horizon, true));
            if let Some(mlp) = mlp {
                *self.shared.held_out.lock() = Some(HeldOutError {
                    episodes: p.episodes.ended,
                    transitions: x.nrows() as u64,
                    horizon: horizon.min(x.nrows()),
                    model_version: model.version,
                    mlp,
                    corrected,
                });
            }
        }
        let ended = p.episodes.ended;
        self.shared.progress.send_modify(|q| q.episodes_diagnosed = ended);
    }

    /// Whether a refit is owed and the updates owed at its trigger are done (or the replay
    /// cannot supply them).
    fn refit_is_due(&mut self, p: &Progress, refits_due: u64, done: u64) -> bool {
        if self.gp.is_none() {
            return false;
        }
        let trigger_due = *self.refit_trigger.get_or_insert(p.updates_due(&self.cfg));
        if p.refits_done >= refits_due {
            self.refit_trigger = None;
            return false;
        }
        if done >= trigger_due || p.starved {
            self.refit_trigger = None;
            return true;
        }
        false
    }

    /// Refits the GP on the residuals of the current weights and publishes weights and
    /// correction together; a failed or non-finite refit is reported and never published.
    fn refit_and_publish(&mut self, done: u64, refits_due: u64) {
        let Some(fitter) = self.gp.as_mut() else { return };
        let pool = &self.pool;
        let shared = &self.shared;
        let snap = self.model.snapshot(self.version + 1, done);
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
        let mut published = false;
        match outcome {
            Ok((mut snap, (correction, report, stored))) => {
                snap.correction = Some(Arc::new(correction));
                shared.maybe_poison(&mut snap);
                if snap.is_finite() {
                    self.version += 1;
                    st.active = true;
                    st.num_inducing = report.num_inducing.iter().map(|&m| m as u32).collect();
                    st.last_refit_s = report.total_s;
                    crate::metrics::observe_gp_refit(Duration::from_secs_f64(report.total_s));
                    st.refit_transitions = stored;
                    (st.noise, st.outputscale, st.lengthscales) = fitter.hyperparameters();
                    st.last_error.clear();
                    tracing::info!(version = self.version, transitions = stored, seconds = report.total_s, inducing = ?st.num_inducing, "GP refit published");
                    shared.publish(snap);
                    self.gp_published = true;
                    self.gp_checkpoint = Some(GpCheckpoint { fitter_before_refit, refit_stored: stored, refits_done: refits_due, status: st.clone() });
                    published = true;
                } else {
                    st.refits_failed += 1;
                    st.last_error = "non-finite weights with the refit; last good snapshot kept".into();
                    tracing::warn!("refit produced a non-finite model; not published");
                }
            }
            Err(e) => {
                st.refits_failed += 1;
                st.last_error = format!("refit failed: {e}; {}", if self.gp_published { "last good snapshot kept" } else { "planning with the MLP alone" });
                tracing::warn!(error = %e, "GP refit failed; not published");
            }
        }
        drop(status);
        if published {
            self.checkpoint_if_due(done);
        }
        self.shared.progress.send_modify(|p| p.refits_done = refits_due);
    }

    /// One gradient update, the `done + 1`-th of `due` owed, then a publication on the
    /// cadence.
    fn step(&mut self, done: u64, due: u64) -> Next {
        let shared = self.shared.clone();
        let sampled = shared.replay.lock().sample(self.cfg.training.batch_size as usize, &mut self.rng);
        let Some((batch, slots)) = sampled else {
            shared.progress.send_modify(|p| p.starved = true);
            let mut guard = shared.wake_lock.lock();
            shared.wake.wait_for(&mut guard, Duration::from_millis(200));
            return Next::Again;
        };
        if matches!(*shared.state.lock(), TrainerState::Seeding | TrainerState::Idle | TrainerState::Frozen) {
            *shared.state.lock() = TrainerState::Training;
        }
        if shared.take_fault(Fault::Panic) {
            panic!("injected fault: a training step panicked");
        }
        let outcome = match self.pool.install(|| self.model.update(&batch, &mut self.rng)) {
            Ok(o) => o,
            Err(e) => {
                tracing::error!(error = %e, "training step failed; the trainer stops");
                *shared.state.lock() = TrainerState::Failed(format!("training step: {e}"));
                return Next::Stop;
            }
        };
        shared.replay.lock().update_priorities(&slots, &outcome.priorities);
        *shared.losses.lock() = outcome.losses;
        if let Some(fitter) = self.gp.as_mut() {
            self.pool.install(|| fitter.hyper_steps(&shared.replay, &self.model));
        }
        let done = done + 1;
        shared.updates_done.store(done, Ordering::SeqCst);
        // Once a correction is live, weights travel only with the refit fitted to them.
        if !self.gp_published && (done == due || done.is_multiple_of(PUBLISH_EVERY)) {
            self.publish_weights(done, outcome.losses.is_finite());
        }
        // After publication, so a lockstep waiter released here plans with the new model.
        shared.progress.send_modify(|p| {
            p.updates_done = done;
            p.starved = false;
        });
        Next::Again
    }

    /// Publishes the MLP weights after `done` updates, unless they or the losses are not
    /// finite (then the last good snapshot stays and status says why).
    fn publish_weights(&mut self, done: u64, losses_finite: bool) {
        let shared = self.shared.clone();
        let snap = self.model.snapshot(self.version + 1, done).map(|mut s| {
            shared.maybe_poison(&mut s);
            s
        });
        match snap {
            Ok(snap) if snap.is_finite() && losses_finite => {
                self.version += 1;
                shared.publish(snap);
                *shared.refused.lock() = None;
                self.checkpoint_if_due(done);
            }
            Ok(_) => {
                tracing::warn!(updates = done, "model has non-finite weights or losses; not published");
                *shared.refused.lock() = Some(format!("model after {done} updates was non-finite; last good snapshot kept"));
            }
            Err(e) => tracing::error!(error = %e, "snapshot export failed"),
        }
    }

    /// Frozen: report it and sleep until woken (thawed, stopped) or 200 ms pass.
    fn wait_while_frozen(&self) {
        let shared = &self.shared;
        *shared.state.lock() = TrainerState::Frozen;
        let mut guard = shared.wake_lock.lock();
        if shared.is_frozen() && !shared.shutdown.load(Ordering::SeqCst) {
            shared.wake.wait_for(&mut guard, Duration::from_millis(200));
        }
    }

    /// Nothing owed: report the state and sleep until transitions arrive (or 200 ms pass).
    fn wait_for_work(&self, done: u64, stored: u64) {
        let shared = &self.shared;
        *shared.state.lock() = if stored < self.cfg.training.seed_steps as u64 { TrainerState::Seeding } else { TrainerState::Idle };
        let mut guard = shared.wake_lock.lock();
        let has_gp = self.gp.is_some();
        let owed = |s: &TrainingShared| {
            let p = *s.progress.borrow();
            s.updates_due() > done || (has_gp && p.refits_done < p.refits_due(&self.cfg)) || p.episodes_diagnosed < p.episodes.ended
        };
        if !owed(shared) && !shared.shutdown.load(Ordering::SeqCst) {
            shared.wake.wait_for(&mut guard, Duration::from_millis(200));
        }
    }

    /// Checkpoints the model just published once `every_updates` have passed since the last
    /// checkpoint (or the last failed attempt).
    fn checkpoint_if_due(&mut self, done: u64) {
        let Some(ck) = self.checkpointing.as_mut() else { return };
        let last = {
            let st = self.shared.checkpoint.lock();
            st.updates.max(st.attempted)
        };
        if done >= last + ck.every_updates {
            ck.save(&self.shared, &self.model, self.version, done, &self.rng, self.gp_checkpoint.as_ref());
        }
    }

    /// At shutdown: a last checkpoint of the served model, if updates passed since the last.
    fn final_checkpoint(&mut self) {
        let Some(ck) = self.checkpointing.as_mut() else { return };
        let shared = &self.shared;
        let done = shared.updates_done.load(Ordering::SeqCst);
        if done <= shared.checkpoint.lock().updates {
            return;
        }
        // Publish what the updates since the last publication made, so that the checkpoint is
        // of a served model.
        let current = shared.snapshot();
        if current.updates < done && self.gp_published {
            // Weights travel only with their refit: checkpoint the served model's position
            // instead of publishing unfitted weights.
            return;
        }
        if current.updates < done {
            match self.model.snapshot(self.version + 1, done) {
                Ok(snap) if snap.is_finite() => {
                    self.version += 1;
                    shared.publish(snap);
                }
                _ => return,
            }
        }
        ck.save(shared, &self.model, self.version, done, &self.rng, self.gp_checkpoint.as_ref());
    }
}
