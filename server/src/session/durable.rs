//! Sessions kept on disk: a new session's folder, its transition log, its trainer's
//! checkpoints, and restoring every session of the data directory at start (its replay from
//! the log, its model and trainer position from the newest good checkpoint).

use std::sync::atomic::Ordering;
use std::sync::Arc;

use parking_lot::Mutex;
use rand::SeedableRng;
use rand_pcg::Pcg64;

use super::{Registry, Session, SessionSpec};
use crate::store::checkpoint::FORMAT;
use crate::store::{
    decode_transition, Checkpoint, CheckpointDir, CheckpointMeta, DurabilityConfig, FsyncPolicy, LogError, LogWriter, SessionDir, Store,
};
use crate::train::replay::ReplayBuffer;
use crate::train::{trainer_rng, CheckpointStatus, Checkpointing, TrainerPosition, TrainingShared};
use crate::world::{Losses, ModelState, WorldModel};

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
}

pub(super) struct Position {
    updates: u64,
    losses: Losses,
    checkpoint: Option<CheckpointStatus>,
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
    Ok(Parts { model, replay, version, updates, position: Position { updates, losses, checkpoint }, rng, checkpointing, durable })
}

/// Sets the trainer's shared counters to where the restored session stood.
pub(super) fn restore_position(training: &TrainingShared, p: &Position) {
    training.updates_done.store(p.updates, Ordering::SeqCst);
    *training.losses.lock() = p.losses;
    if let Some(c) = &p.checkpoint {
        *training.checkpoint.lock() = c.clone();
    }
    let stored = training.replay.lock().stored();
    training.progress.send_modify(|pr| {
        pr.stored = stored;
        pr.updates_done = p.updates;
    });
}

fn checkpointer(dir: CheckpointDir, every: u64) -> Checkpointing {
    Checkpointing {
        every_updates: every.max(1),
        save: Box::new(move |model: &WorldModel, pos: &TrainerPosition| {
            let state = model.export_state();
            let l = pos.losses;
            let meta = CheckpointMeta {
                format: FORMAT,
                model_version: pos.version,
                updates_done: pos.updates_done,
                transitions_stored: pos.stored,
                losses: [l.reward, l.value, l.dynamics, l.policy],
                adam_steps: state.adam_steps.into_iter().collect(),
                trainer_rng: Some(pos.rng.clone()),
                extra: Default::default(),
            };
            dir.save(&Checkpoint { meta, tensors: state.tensors })?;
            Ok(())
        }),
    }
}

/// Reads one session folder back: spec, replay (cutting a torn log tail), newest good
/// checkpoint. Problems that lose nothing acknowledged are reported, not fatal.
fn restore_one(dir: SessionDir, config: &DurabilityConfig) -> anyhow::Result<Arc<Session>> {
    let spec: SessionSpec = dir.read_spec()?;
    spec.config.validate().map_err(|e| anyhow::anyhow!("spec.json: config.{e}"))?;
    anyhow::ensure!(
        spec.action_low.len() == spec.act_dim && spec.action_high.len() == spec.act_dim,
        "spec.json: action bounds do not have action_dim entries"
    );
    let mut replay = Session::new_replay(&spec);
    let (ds, da) = (spec.obs_dim, spec.act_dim);
    let opened = dir.open_log(|record| {
        replay.push(decode_transition(record, ds, da)?);
        Ok(())
    })?;
    let mut notes = vec![format!("restored {} transitions", opened.records)];
    if let Some(torn) = &opened.torn {
        tracing::warn!(session = %dir.id, log = %dir.log_path().display(), kept = opened.records, offset = torn.offset,
            dropped_bytes = torn.dropped_bytes, reason = %torn.reason, "torn or corrupt log tail truncated");
        notes.push(format!("transitions.log: torn tail of {torn}; {} good records kept", opened.records));
    }
    let mut model = fresh_model(&spec)?;
    let (checkpoint, problems) = dir.checkpoints(config.keep_checkpoints).load_latest(|ck| model.import_state(&model_state(ck)));
    for p in &problems {
        tracing::warn!(session = %dir.id, "{p}");
    }
    notes.extend(problems);
    let checkpoint = match checkpoint {
        Some((ck, path)) => {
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
    let launch = Launch { model: Some(model), replay: Some(replay), checkpoint, disk: Some(OnDisk { dir, log: opened.writer, config: config.clone(), recovery }) };
    Session::launch(id, spec, launch)
}

impl Registry {
    /// Starts a new session: on disk first (its folder, log and spec, all fsynced), so that
    /// an acknowledged creation survives a crash.
    pub(super) fn start_new(&self, id: String, spec: SessionSpec) -> anyhow::Result<Arc<Session>> {
        let Some(d) = &self.durability else {
            return Session::start(id, spec);
        };
        let (dir, log) = d.store.create_session(&id, &spec)?;
        let disk = OnDisk { dir, log, config: d.config.clone(), recovery: "created on this run".into() };
        Session::launch(id.clone(), spec, Launch { disk: Some(disk), ..Launch::default() }).inspect_err(|_| {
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
    /// be read is logged and left on disk as it is; the others are restored.
    pub fn restore_all(&self) -> anyhow::Result<usize> {
        let Some(d) = &self.durability else {
            return Ok(0);
        };
        let mut restored = 0;
        for dir in d.store.sessions()? {
            let id = dir.id.clone();
            match restore_one(dir, &d.config) {
                Ok(session) => {
                    let mut inner = self.inner.write();
                    if inner.by_name.contains_key(&session.spec.name) {
                        tracing::error!(session = %id, name = %session.spec.name, "two stored sessions have this name; this one is not restored");
                        drop(inner);
                        session.shutdown();
                        continue;
                    }
                    inner.by_name.insert(session.spec.name.clone(), id.clone());
                    inner.by_id.insert(id, session);
                    restored += 1;
                }
                Err(e) => tracing::error!(session = %id, error = %format!("{e:#}"), "session not restored; its files are left as they are"),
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
    use crate::train::replay::StoredTransition;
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
        StoredTransition { episode: i / 20, step: i % 20, obs: vec![x.sin(), x.cos()], action: vec![(x * 3.0).sin()], reward: -x.sin().abs(), next_obs: vec![(x + 0.1).sin(), (x + 0.1).cos()], terminated: false, truncated: false }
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
}
