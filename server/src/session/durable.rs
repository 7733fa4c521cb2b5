//! Sessions kept on disk: a new session's folder, its transition log, its trainer's
//! checkpoints, and restoring every session of the data directory at start (its replay from
//! the log, its model and trainer position from the newest good checkpoint).

use std::sync::Arc;

use parking_lot::Mutex;
use rand::SeedableRng;
use rand_pcg::Pcg64;

use super::{push_counting_episodes, Registry, Session, SessionSpec};
use crate::store::checkpoint::FORMAT;
use crate::store::{decode_transition, Checkpoint, CheckpointDir, CheckpointMeta, DurabilityConfig, FsyncPolicy, LogError, LogWriter, SessionDir, Store};
use crate::train::gp::{GpCheckpoint, GpFitter, GpStatus};
use crate::train::replay::ReplayBuffer;
use crate::train::schedule::Episodes;
use crate::train::{trainer_rng, CheckpointStatus, Checkpointing, RestoredGp, TrainerPosition, TrainingShared};
use crate::world::{Losses, ModelState, Snapshot, WorldModel};

/// The data directory and how to use it.
pub struct Durability {
    pub store: Store,
    pub config: DurabilityConfig,
}

/// A running session's files.
pub(super) struct Durable {
    pub(super) log: Mutex<LogWriter>,
    fsync: FsyncPolicy,
    /// What the start restored (for status).
    pub(super) recovery: String,
}

impl Durable {
    pub(super) fn sync(&self) -> Result<(), LogError> {
        let handle = {
            let mut log = self.log.lock();
            log.flush()?;
            if self.fsync == FsyncPolicy::Never {
                return Ok(());
            }
            log.sync_handle()?
        };
        // Outside the lock: other streams of this session keep appending meanwhile.
        if let Err(e) = handle.sync_data() {
            self.log.lock().poison(format!("fsync: {e}"));
            return Err(e.into());
        }
        Ok(())
    }
}

struct OnDisk {
    dir: SessionDir,
    log: LogWriter,
    config: DurabilityConfig,
    recovery: String,
}

/// What a session starts from; the defaults mean "fresh, in memory".
#[derive(Default)]
pub(super) struct Launch {
    model: Option<WorldModel>,
    replay: Option<ReplayBuffer>,
    checkpoint: Option<CheckpointMeta>,
    disk: Option<OnDisk>,
    /// The episode ends of the log, as the schedules count them.
    episodes: Episodes,
    /// The checkpoint's record of the correction it was served with.
    gp: Option<GpCheckpoint>,
    /// An imported model (it serves frozen) and the planning step its exporter had reached.
    pub(super) imported: Option<(Snapshot, u64)>,
}

/// The model file of an imported session, in its folder.
const MODEL_FILE: &str = "model.safetensors";

pub(super) struct Position {
    updates: u64,
    losses: Losses,
    checkpoint: Option<CheckpointStatus>,
    episodes: Episodes,
}

/// The checkpoint section of the GP correction: a JSON string, not a JSON value, because a
/// `serde_json::Value` cannot hold the 128-bit state of the fitter's PCG stream.
const GP_SECTION: &str = "gp";

fn gp_section(meta: &CheckpointMeta) -> Result<Option<GpCheckpoint>, String> {
    let Some(v) = meta.extra.get(GP_SECTION) else { return Ok(None) };
    let text = v.as_str().ok_or("not a string")?;
    serde_json::from_str(text).map(Some).map_err(|e| e.to_string())
}

pub(super) struct Parts {
    pub(super) model: WorldModel,
    pub(super) replay: ReplayBuffer,
    pub(super) version: u64,
    pub(super) updates: u64,
    pub(super) position: Position,
    pub(super) rng: Pcg64,
    pub(super) checkpointing: Option<Checkpointing>,
    pub(super) durable: Option<Durable>,
    /// The checkpoint's record of the correction it was served with.
    pub(super) gp: Option<GpCheckpoint>,
}

/// The untrained model of a session: what its seed makes.
fn fresh_model(spec: &SessionSpec) -> anyhow::Result<WorldModel> {
    WorldModel::new(spec.obs_dim, spec.act_dim, &spec.config, &mut Pcg64::seed_from_u64(spec.seed))
}

fn model_state(ck: &Checkpoint) -> ModelState {
    ModelState { tensors: ck.tensors.clone(), adam_steps: ck.meta.adam_steps.iter().map(|(k, v)| (k.clone(), *v)).collect() }
}

pub(super) fn prepare(_id: &str, spec: &SessionSpec, launch: Launch) -> anyhow::Result<Parts> {
    let model = match launch.model {
        Some(m) => m,
        None => fresh_model(spec)?,
    };
    let replay = launch.replay.unwrap_or_else(|| Session::new_replay(spec));
    let (version, updates, losses, rng, checkpoint) = match &launch.checkpoint {
        Some(m) => (
            m.model_version,
            m.updates_done,
            Losses { reward: m.losses[0], value: m.losses[1], dynamics: m.losses[2], policy: m.losses[3] },
            m.trainer_rng.clone().unwrap_or_else(|| trainer_rng(spec.seed)),
            Some(CheckpointStatus { version: m.model_version, updates: m.updates_done, error: None, attempted: m.updates_done }),
        ),
        None => (0, 0, Losses::default(), trainer_rng(spec.seed), None),
    };
    let checkpointing = launch.disk.as_ref().map(|d| checkpointer(d.dir.checkpoints(d.config.keep_checkpoints), d.config.checkpoint_every_updates));
    let durable = launch.disk.map(|d| Durable { log: Mutex::new(d.log), fsync: d.config.fsync, recovery: d.recovery });
    let position = Position { updates, losses, checkpoint, episodes: launch.episodes };
    Ok(Parts { model, replay, version, updates, position, rng, checkpointing, durable, gp: launch.gp })
}

/// Rebuilds the correction a checkpoint was served with: the saved fitter refits on the rows
/// the replay held then, against the restored weights (the ones it was fitted to), which
/// reproduces it bit for bit. Publishes it in place of the MLP-only snapshot, before anyone
/// can plan; returns the fitter for the trainer and a line for the recovery notes.
pub(super) fn restore_gp(spec: &SessionSpec, training: &TrainingShared, saved: Option<GpCheckpoint>) -> (Option<RestoredGp>, Option<String>) {
    let (Some(kind), Some(saved)) = (spec.config.gp.kernel_kind(), saved) else {
        return (None, None);
    };
    let failed = |note: String| {
        training.record_gp_error(&note);
        Some(note)
    };
    let mut fitter = GpFitter::new(kind, spec.obs_dim, spec.act_dim, &spec.config.gp, spec.seed);
    if let Err(e) = fitter.restore(&saved.fitter_before_refit) {
        return (None, failed(format!("GP state not restored ({e}); the GP starts again")));
    }
    let snapshot = training.snapshot();
    match fitter.refit_as_of(training.replay(), Some(saved.refit_stored), &snapshot, false) {
        Ok((correction, report, _)) => {
            let mut corrected = (*snapshot).clone();
            corrected.correction = Some(Arc::new(correction));
            training.publish(corrected);
            training.restore_gp(GpStatus { last_mll: fitter.last_mll.unwrap_or(f64::NAN), ..saved.status.clone() }, saved.refits_done);
            let note = format!("GP correction rebuilt from {} transitions in {:.2} s", saved.refit_stored, report.total_s);
            (Some(RestoredGp { fitter, published: Some(saved) }), Some(note))
        }
        Err(e) => {
            // Keep the saved hyperparameters (the failed refit advanced the fitter's stream);
            // the trainer refits as soon as one is owed, and plans use the MLP alone until then.
            let _ = fitter.restore(&saved.fitter_before_refit);
            let note = failed(format!("GP correction not rebuilt ({e}); planning with the MLP alone until the next refit"));
            (Some(RestoredGp { fitter, published: None }), note)
        }
    }
}

/// Sets the trainer's shared counters to where the restored session stood.
pub(super) fn restore_position(training: &TrainingShared, p: &Position) {
    training.restore_position(p.updates, p.losses, p.checkpoint.clone(), p.episodes);
}

fn checkpointer(dir: CheckpointDir, every: u64) -> Checkpointing {
    Checkpointing {
        every_updates: every.max(1),
        save: Box::new(move |model: &WorldModel, pos: &TrainerPosition| {
            let state = model.export_state();
            let l = pos.losses;
            let mut extra = std::collections::BTreeMap::new();
            if let Some(gp) = pos.gp {
                extra.insert(GP_SECTION.to_string(), serde_json::Value::String(serde_json::to_string(gp)?));
            }
            let meta = CheckpointMeta {
                format: FORMAT,
                model_version: pos.version,
                updates_done: pos.updates_done,
                transitions_stored: pos.stored,
                losses: [l.reward, l.value, l.dynamics, l.policy],
                adam_steps: state.adam_steps.into_iter().collect(),
                trainer_rng: Some(pos.rng.clone()),
                extra,
            };
            dir.save(&Checkpoint { meta, tensors: state.tensors })?;
            Ok(())
        }),
    }
}

/// Reads one session folder back: spec, replay (cutting a torn log tail), newest good
/// checkpoint. Problems that lose nothing acknowledged are reported, not fatal.
/// Rebuilds one stored session, once `admit` has accepted its spec (returning its bytes).
fn restore_one(dir: SessionDir, config: &DurabilityConfig, admit: impl FnOnce(&SessionSpec) -> anyhow::Result<f64>) -> anyhow::Result<(Arc<Session>, f64)> {
    let spec: SessionSpec = dir.read_spec()?;
    spec.config.validate().map_err(|e| anyhow::anyhow!("spec.json: config.{e}"))?;
    anyhow::ensure!(spec.action_low.len() == spec.act_dim && spec.action_high.len() == spec.act_dim, "spec.json: action bounds do not have action_dim entries");
    let bytes = admit(&spec).map_err(|e| anyhow::anyhow!("spec.json: {e}"))?;
    let mut replay = Session::new_replay(&spec);
    let (ds, da) = (spec.obs_dim, spec.act_dim);
    let mut episodes = Episodes::default();
    let opened = dir.open_log(|record| {
        push_counting_episodes(&mut replay, &mut episodes, decode_transition(record, ds, da)?, &spec.config.training);
        Ok(())
    })?;
    let mut notes = vec![format!("restored {} transitions", opened.records)];
    if let Some(torn) = &opened.torn {
        tracing::warn!(session = %dir.id, log = %dir.log_path().display(), kept = opened.records, offset = torn.offset,
            dropped_bytes = torn.dropped_bytes, reason = %torn.reason, "torn or corrupt log tail truncated");
        notes.push(format!("transitions.log: torn tail of {torn}; {} good records kept", opened.records));
    }
    // An imported model: its file is what the session serves (frozen; no checkpoints).
    let model_file = dir.path().join(MODEL_FILE);
    let imported = if model_file.exists() {
        let bytes = std::fs::read(&model_file).map_err(|e| anyhow::anyhow!("{}: {e}", model_file.display()))?;
        let file = super::model_file::decode(&bytes).map_err(|e| anyhow::anyhow!("{}: {e}", model_file.display()))?;
        Some((file.snapshot, file.steps))
    } else {
        None
    };
    let mut model = fresh_model(&spec)?;
    let (checkpoint, problems) = dir.checkpoints(config.keep_checkpoints).load_latest(|ck| model.import_state(&model_state(ck)));
    for p in &problems {
        tracing::warn!(session = %dir.id, "{p}");
    }
    notes.extend(problems);
    let mut gp = None;
    let checkpoint = match checkpoint {
        Some((ck, path)) => {
            match gp_section(&ck.meta) {
                Ok(section) => gp = section,
                Err(e) => notes.push(format!("checkpoint's {GP_SECTION} section unreadable ({e}); the GP starts again")),
            }
            notes.push(format!(
                "checkpoint {} (model version {}, {} updates)",
                path.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default(),
                ck.meta.model_version,
                ck.meta.updates_done
            ));
            Some(ck.meta)
        }
        None => {
            notes.push("no checkpoint: training starts again from the log".into());
            None
        }
    };
    let recovery = notes.join("; ");
    tracing::info!(session = %dir.id, name = %spec.name, "{recovery}");
    let id = dir.id.clone();
    let launch = Launch {
        model: Some(model),
        replay: Some(replay),
        checkpoint,
        disk: Some(OnDisk { dir, log: opened.writer, config: config.clone(), recovery }),
        episodes,
        gp,
        imported,
    };
    Ok((Session::launch(id, spec, launch)?, bytes))
}

impl Registry {
    /// Starts a new session: on disk first (its folder, log and spec, all fsynced; an
    /// imported model's file beside them), so that an acknowledged creation survives a crash.
    pub(super) fn start_new(&self, id: String, spec: SessionSpec, imported: Option<(Snapshot, u64, &[u8])>) -> anyhow::Result<Arc<Session>> {
        let launched = |disk| Launch { disk, imported: imported.as_ref().map(|(s, steps, _)| (s.clone(), *steps)), ..Launch::default() };
        let Some(d) = &self.durability else {
            return Session::launch(id, spec, launched(None));
        };
        let (dir, log) = d.store.create_session(&id, &spec)?;
        if let Some((_, _, bytes)) = &imported {
            if let Err(e) = crate::store::write_atomic(&dir.path().join(MODEL_FILE), bytes) {
                let _ = d.store.delete_session(&id);
                return Err(e.into());
            }
        }
        let disk = OnDisk { dir, log, config: d.config.clone(), recovery: "created on this run".into() };
        Session::launch(id.clone(), spec, launched(Some(disk))).inspect_err(|_| {
            let _ = d.store.delete_session(&id);
        })
    }

    /// Removes a deleted session's files.
    pub(super) fn forget(&self, id: &str) {
        if let Some(d) = &self.durability {
            if let Err(e) = d.store.delete_session(id) {
                tracing::error!(session = %id, error = %e, "could not remove the deleted session's files");
            }
        }
    }

    /// Restores every session of the data directory; returns how many. A session that cannot
    /// be read, whose spec this server would refuse (invalid, or over the budget), or whose
    /// start fails is skipped, logged and counted in `gpmpc_sessions_restore_failed_total`;
    /// its files are left as they are, and the others are restored.
    pub fn restore_all(&self) -> anyhow::Result<usize> {
        let Some(d) = &self.durability else {
            return Ok(0);
        };
        let mut restored = 0;
        for dir in d.store.sessions()? {
            let id = dir.id.clone();
            let admitted = |spec: &SessionSpec| -> anyhow::Result<f64> {
                let cost = self.cost_of(spec)?;
                self.budget.admit_beside(&cost, self.committed_bytes())?;
                Ok(cost.bytes())
            };
            // A panic while rebuilding one session (a bug, or files no check foresaw) skips
            // that session instead of taking the server down with it.
            let outcome = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| restore_one(dir, &d.config, admitted)))
                .unwrap_or_else(|p| Err(anyhow::anyhow!("restoring panicked: {}", crate::panic_message(&*p))));
            match outcome {
                Ok((session, bytes)) => {
                    let mut inner = self.inner.write();
                    if inner.by_name.contains_key(&session.spec.name) {
                        tracing::error!(session = %id, name = %session.spec.name, "two stored sessions have this name; this one is not restored");
                        drop(inner);
                        session.shutdown();
                        crate::metrics::metrics().sessions_restore_failed.inc();
                        continue;
                    }
                    inner.by_name.insert(session.spec.name.clone(), id.clone());
                    inner.by_id.insert(id, (session, bytes));
                    restored += 1;
                }
                Err(e) => {
                    tracing::error!(session = %id, error = %format!("{e:#}"), "session not restored; its files are left as they are");
                    crate::metrics::metrics().sessions_restore_failed.inc();
                }
            }
        }
        if restored > self.max_sessions {
            tracing::warn!(restored, max_sessions = self.max_sessions, "more sessions restored than limits.max_sessions; no new ones can be created");
        }
        Ok(restored)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::AgentConfig;
    use crate::transition::StoredTransition;
    use crate::world::Snapshot;
    use std::time::{Duration, Instant};

    fn spec() -> SessionSpec {
        let mut config = AgentConfig::default();
        config.model.hidden_dim = 16;
        config.training.batch_size = 8;
        config.training.seed_steps = 10;
        config.training.initial_updates = Some(10);
        config.planner.num_samples = 16;
        config.planner.num_elites = 4;
        config.planner.num_policy_trajectories = 2;
        SessionSpec { name: "restore".into(), obs_dim: 2, act_dim: 1, action_low: vec![-1.0], action_high: vec![1.0], seed: 5, config }
    }

    fn transition(i: u64) -> StoredTransition {
        let x = i as f32 * 0.1;
        StoredTransition {
            episode: i / 20,
            step: i % 20,
            obs: vec![x.sin(), x.cos()],
            action: vec![(x * 3.0).sin()],
            reward: -x.sin().abs(),
            next_obs: vec![(x + 0.1).sin(), (x + 0.1).cos()],
            terminated: false,
            truncated: false,
        }
    }

    fn registry(dir: &std::path::Path) -> Registry {
        let config = DurabilityConfig { checkpoint_every_updates: 7, ..DurabilityConfig::default() };
        Registry::with_durability(4, Some(Durability { store: Store::open(dir).unwrap(), config }))
    }

    fn weights(s: &Snapshot) -> Vec<(Vec<f32>, Vec<f32>)> {
        [&s.dynamics, &s.reward, &s.q1, &s.q2, &s.policy]
            .iter()
            .flat_map(|m| m.layers.iter())
            .map(|l| ((0..l.weight_t.ncols()).flat_map(|j| l.weight_t.col_as_slice(j).to_vec()).collect(), l.bias.clone()))
            .collect()
    }

    #[test]
    fn a_stopped_and_restored_session_has_the_published_weights_replay_and_position() {
        let dir = std::env::temp_dir().join(format!("gpmpc-restore-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        let reg = registry(&dir);
        let (s, created) = reg.create(spec()).unwrap();
        assert!(created);
        s.store((0..40).map(transition)).unwrap();
        s.sync().unwrap();
        let deadline = Instant::now() + Duration::from_secs(60);
        while s.status().updates_done < s.status().updates_due {
            assert!(Instant::now() < deadline, "{:?}", s.status().trainer_state);
            std::thread::sleep(Duration::from_millis(20));
        }
        let (before, status) = (s.current_snapshot(), s.status());
        assert!(before.version >= 1 && status.updates_done == 40);
        reg.shutdown_all();
        let ck = s.status();
        assert_eq!((ck.checkpoint_version, ck.checkpoint_updates), (before.version, 40), "a stop checkpoints the published model");

        let reg = registry(&dir);
        assert_eq!(reg.restore_all().unwrap(), 1);
        let r = reg.get(&s.id).expect("restored under its id");
        assert_eq!(r.spec, spec());
        let (after, st) = (r.current_snapshot(), r.status());
        assert_eq!((after.version, after.updates), (before.version, before.updates));
        assert_eq!(weights(&after), weights(&before), "the restored snapshot is the published one, bit for bit");
        assert_eq!((st.transitions_stored, st.updates_done, st.losses), (40, 40, status.losses));
        assert!(st.durability.contains("restored 40 transitions") && st.durability.contains("40 updates"), "{}", st.durability);
        // The replay is back: the trainer samples from it as soon as updates are due again.
        r.store((40..45).map(transition)).unwrap();
        let deadline = Instant::now() + Duration::from_secs(60);
        while r.status().updates_done < 45 {
            assert!(Instant::now() < deadline, "{:?}", r.status());
            std::thread::sleep(Duration::from_millis(20));
        }
        // Creating it again by name finds it; deleting it removes its folder.
        let (again, created) = reg.create(spec()).unwrap();
        assert!(!created && again.id == s.id);
        reg.remove(&s.id).unwrap();
        assert!(!dir.join("sessions").join(&s.id).exists());
        reg.shutdown_all();
        assert_eq!(registry(&dir).restore_all().unwrap(), 0);
        let _ = std::fs::remove_dir_all(&dir);
    }

    /// A lockstep RBF session on 20-step episodes (truncated at their ends), refitting at each.
    fn gp_spec() -> SessionSpec {
        let mut s = spec();
        s.name = "restore-gp".into();
        s.config.mode = crate::config::Mode::Lockstep;
        s.config.gp.kernel = "rbf".into();
        s.config.gp.num_inducing_points = 16;
        s.config.gp.mll_subsample = 16;
        // Uniform replay: checkpoints do not keep PER priorities (a restored buffer starts them
        // all at the maximum), so only uniform sampling continues exactly as before a stop.
        s.config.training.per_alpha = 0.0;
        s
    }

    fn episode_transition(i: u64) -> StoredTransition {
        StoredTransition { truncated: i % 20 == 19, ..transition(i) }
    }

    /// Stores episodes `from..to` (20 transitions each), waiting after each until the trainer
    /// owes nothing, so two sessions fed this way train identically.
    fn feed_episodes(s: &Session, episodes: std::ops::Range<u64>) {
        for e in episodes {
            s.store((e * 20..e * 20 + 20).map(episode_transition)).unwrap();
            s.sync().unwrap();
            let deadline = Instant::now() + Duration::from_secs(120);
            while !s.caught_up() {
                assert!(Instant::now() < deadline, "{:?}", s.status());
                std::thread::sleep(Duration::from_millis(10));
            }
        }
    }

    /// The correction and weights of a snapshot, bit for bit (Debug prints each f32 and f64 in
    /// its shortest round-trip form, so equal text is equal bits).
    fn model_bits(s: &Snapshot) -> (String, Vec<(Vec<f32>, Vec<f32>)>) {
        (format!("{:?}", s.correction.as_deref().expect("a published correction")), weights(s))
    }

    #[test]
    fn a_restored_gp_session_serves_the_same_correction_and_trains_on_as_if_never_stopped() {
        restores_the_served_correction_bit_for_bit(gp_spec(), "plain");
    }

    /// The same with deep kernel learning: the extractor, its Adam state and the features the
    /// correction was conditioned on all come back.
    #[test]
    fn a_restored_deep_kernel_session_serves_the_same_correction_and_trains_on_as_if_never_stopped() {
        let mut spec = gp_spec();
        spec.config.gp.dkl_latent_dim = 2;
        spec.config.gp.dkl_hidden_dim = 16;
        spec.config.gp.per_output_inducing = true;
        restores_the_served_correction_bit_for_bit(spec, "dkl");
    }

    fn restores_the_served_correction_bit_for_bit(spec: SessionSpec, tag: &str) {
        let dir = std::env::temp_dir().join(format!("gpmpc-restore-gp-{tag}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        let reg = registry(&dir);
        let (s, _) = reg.create(spec.clone()).unwrap();
        feed_episodes(&s, 0..2);
        let (before, status) = (s.current_snapshot(), s.status());
        let latent = spec.config.gp.dkl_latent_dim as usize;
        assert_eq!(before.correction.as_ref().and_then(|c| c.latent_dim()), (latent > 0).then_some(latent));
        let gp = status.gp.clone().unwrap();
        assert!(gp.active && gp.refits_done == 2 && gp.refits_failed == 0, "{gp:?}");
        reg.shutdown_all();
        let ck = s.status();
        assert_eq!((ck.checkpoint_version, ck.checkpoint_updates), (before.version, 40), "the checkpoint is of the corrected model: {}", ck.durability);

        let reg = registry(&dir);
        assert_eq!(reg.restore_all().unwrap(), 1);
        let r = reg.get(&s.id).unwrap();
        let after = r.current_snapshot();
        assert_eq!((after.version, after.updates), (before.version, before.updates));
        assert_eq!(model_bits(&after), model_bits(&before), "the restored session plans with the served correction");
        let st = r.status();
        assert_eq!(st.gp, status.gp, "GP status carried over");
        assert!(st.durability.contains("GP correction rebuilt from 40 transitions"), "{}", st.durability);
        assert!(r.caught_up(), "nothing is owed: the refit count and episode ends came back");

        // One more episode on the restored session and on one that never stopped: same model.
        let uninterrupted = Session::start("u".into(), spec).unwrap();
        feed_episodes(&uninterrupted, 0..3);
        feed_episodes(&r, 2..3);
        let (a, b) = (r.current_snapshot(), uninterrupted.current_snapshot());
        assert_eq!(r.status().gp.unwrap().refits_done, 3);
        assert_eq!((a.version, a.updates), (b.version, b.updates));
        assert_eq!(model_bits(&a), model_bits(&b), "a restore changes nothing that follows");
        uninterrupted.shutdown();
        reg.shutdown_all();
        let _ = std::fs::remove_dir_all(&dir);
    }
}
