//! Durable state on local disk, so a restart (or a crash) loses nothing acknowledged. Owns
//! the layout of the data directory and the formats of its files; knows nothing of
//! networking or of how sessions run.
//!
//! ```text
//! <data_dir>/sessions/<session id>/
//!     spec.json                          what CreateSession was given (name, dims, bounds, seed, config)
//!     transitions.log                    every accepted transition, in order (log.rs)
//!     checkpoints/ckpt-<updates>.safetensors   the newest model checkpoints (checkpoint.rs)
//! ```
//!
//! A session folder without `spec.json` is a creation that never completed (and was never
//! acknowledged); a `<id>.deleted` folder is a deletion that did not finish. Both are removed
//! at start.

pub mod checkpoint;
pub mod log;
pub mod signed_file;

use std::fs::File;
use std::io::Write;
use std::path::{Path, PathBuf};

use serde::de::DeserializeOwned;
use serde::Serialize;

use crate::transition::StoredTransition;
pub use checkpoint::{Checkpoint, CheckpointDir, CheckpointMeta};
pub use log::{LogError, LogWriter, TornTail};

pub use crate::config::{DurabilityConfig, FsyncPolicy};

const SPEC_FILE: &str = "spec.json";
const LOG_FILE: &str = "transitions.log";
const CHECKPOINT_DIR: &str = "checkpoints";
const DELETED_SUFFIX: &str = ".deleted";

/// Writes `bytes` to `path` so that a crash leaves either the old file or the whole new one.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> std::io::Result<()> {
    let tmp = path.with_extension("tmp");
    {
        let mut f = File::create(&tmp)?;
        f.write_all(bytes)?;
        f.sync_all()?;
    }
    std::fs::rename(&tmp, path)?;
    sync_dir(path.parent().unwrap_or(Path::new(".")))
}

/// Makes a folder's entries (new, renamed or removed files) durable.
pub fn sync_dir(dir: &Path) -> std::io::Result<()> {
    File::open(dir)?.sync_all()
}

/// The data directory.
#[derive(Debug, Clone)]
pub struct Store {
    sessions: PathBuf,
}

/// One session's folder.
#[derive(Debug, Clone)]
pub struct SessionDir {
    pub id: String,
    path: PathBuf,
}

impl Store {
    /// Opens (creating if needed) the data directory, and finishes interrupted creations and
    /// deletions.
    pub fn open(data_dir: &Path) -> anyhow::Result<Store> {
        let sessions = data_dir.join("sessions");
        std::fs::create_dir_all(&sessions).map_err(|e| anyhow::anyhow!("data_dir {}: {e}", data_dir.display()))?;
        let store = Store { sessions };
        for entry in std::fs::read_dir(&store.sessions)? {
            let path = entry?.path();
            let name = path.file_name().and_then(|n| n.to_str()).unwrap_or_default().to_string();
            let unfinished = name.ends_with(DELETED_SUFFIX) || (path.is_dir() && !path.join(SPEC_FILE).exists());
            if unfinished && path.is_dir() {
                tracing::info!(folder = %path.display(), "removing an interrupted session creation or deletion");
                std::fs::remove_dir_all(&path)?;
            }
        }
        sync_dir(&store.sessions)?;
        Ok(store)
    }

    /// Every complete session folder, by id.
    pub fn sessions(&self) -> anyhow::Result<Vec<SessionDir>> {
        let mut out = Vec::new();
        for entry in std::fs::read_dir(&self.sessions)? {
            let path = entry?.path();
            if path.is_dir() && path.join(SPEC_FILE).exists() {
                let id = path.file_name().and_then(|n| n.to_str()).unwrap_or_default().to_string();
                out.push(SessionDir { id, path });
            }
        }
        out.sort_by(|a, b| a.id.cmp(&b.id));
        Ok(out)
    }

    /// Creates a session's folder: its empty log and checkpoint folder, then its spec (last:
    /// its presence marks the creation complete). Everything is fsynced before returning.
    pub fn create_session<S: Serialize>(&self, id: &str, spec: &S) -> anyhow::Result<(SessionDir, LogWriter)> {
        let path = self.sessions.join(id);
        std::fs::create_dir(&path)?;
        std::fs::create_dir(path.join(CHECKPOINT_DIR))?;
        let log = LogWriter::create(&path.join(LOG_FILE))?;
        write_atomic(&path.join(SPEC_FILE), &serde_json::to_vec_pretty(spec)?)?;
        sync_dir(&self.sessions)?;
        Ok((SessionDir { id: id.to_string(), path }, log))
    }

    /// Removes a session's folder (renamed first, so a crash midway cannot resurrect it).
    pub fn delete_session(&self, id: &str) -> std::io::Result<()> {
        let path = self.sessions.join(id);
        let doomed = self.sessions.join(format!("{id}{DELETED_SUFFIX}"));
        std::fs::rename(&path, &doomed)?;
        sync_dir(&self.sessions)?;
        std::fs::remove_dir_all(&doomed)
    }
}

impl SessionDir {
    pub fn read_spec<S: DeserializeOwned>(&self) -> anyhow::Result<S> {
        let path = self.path.join(SPEC_FILE);
        let text = std::fs::read(&path).map_err(|e| anyhow::anyhow!("{}: {e}", path.display()))?;
        serde_json::from_slice(&text).map_err(|e| anyhow::anyhow!("{}: {e}", path.display()))
    }

    pub fn log_path(&self) -> PathBuf {
        self.path.join(LOG_FILE)
    }

    /// Opens the log, creating an empty one if it is missing.
    pub fn open_log(&self, visit: impl FnMut(&[u8]) -> Result<(), String>) -> Result<log::Opened, LogError> {
        let path = self.log_path();
        if !path.exists() {
            return Ok(log::Opened { writer: LogWriter::create(&path)?, records: 0, torn: None });
        }
        LogWriter::open(&path, visit)
    }

    pub fn checkpoints(&self, keep: usize) -> CheckpointDir {
        let dir = self.path.join(CHECKPOINT_DIR);
        let _ = std::fs::create_dir_all(&dir);
        CheckpointDir::new(dir, keep)
    }

    pub fn path(&self) -> &Path {
        &self.path
    }
}

const TRANSITION_RECORD: u8 = 1;

/// A transition as one log record: kind byte 1, episode, step (u64 LE), reward (f32 LE),
/// flags (u8: bit 0 terminated, bit 1 truncated), then observation, normalised action and
/// next observation (f32 LE).
pub fn encode_transition(t: &StoredTransition, out: &mut Vec<u8>) {
    out.clear();
    out.push(TRANSITION_RECORD);
    out.extend_from_slice(&t.episode.to_le_bytes());
    out.extend_from_slice(&t.step.to_le_bytes());
    out.extend_from_slice(&t.reward.to_le_bytes());
    out.push(t.terminated as u8 | (t.truncated as u8) << 1);
    for v in t.obs.iter().chain(&t.action).chain(&t.next_obs) {
        out.extend_from_slice(&v.to_le_bytes());
    }
}

/// The inverse of [`encode_transition`] for a session of these dimensions.
pub fn decode_transition(bytes: &[u8], obs_dim: usize, act_dim: usize) -> Result<StoredTransition, String> {
    let want = 1 + 8 + 8 + 4 + 1 + 4 * (2 * obs_dim + act_dim);
    if bytes.len() != want || bytes[0] != TRANSITION_RECORD {
        return Err(format!(
            "a transition record of this session has {want} bytes and kind {TRANSITION_RECORD}; got {} bytes, kind {:?}",
            bytes.len(),
            bytes.first()
        ));
    }
    let u64_at = |i: usize| u64::from_le_bytes(bytes[i..i + 8].try_into().expect("8 bytes"));
    let floats = |from: usize, n: usize| -> Vec<f32> {
        (0..n).map(|k| f32::from_le_bytes(bytes[from + 4 * k..from + 4 * k + 4].try_into().expect("4 bytes"))).collect()
    };
    let flags = bytes[21];
    if flags > 3 {
        return Err(format!("flags byte {flags}"));
    }
    let (terminated, truncated) = (flags & 1 != 0, flags & 2 != 0);
    let v = 22;
    let t = StoredTransition {
        episode: u64_at(1),
        step: u64_at(9),
        reward: f32::from_le_bytes(bytes[17..21].try_into().expect("4 bytes")),
        terminated,
        truncated,
        obs: floats(v, obs_dim),
        action: floats(v + 4 * obs_dim, act_dim),
        next_obs: floats(v + 4 * (obs_dim + act_dim), obs_dim),
    };
    // What entered the replay was validated finite; anything else here is corruption.
    if !(t.reward.is_finite() && t.obs.iter().chain(&t.action).chain(&t.next_obs).all(|x| x.is_finite())) {
        return Err("non-finite value".into());
    }
    Ok(t)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn transitions_round_trip_and_wrong_dims_are_refused() {
        let t = StoredTransition {
            episode: 3,
            step: 41,
            obs: vec![1.0, -2.5, 0.125],
            action: vec![-1.0],
            reward: -7.25,
            next_obs: vec![0.0, 1e-30, 3.0],
            terminated: true,
            truncated: true,
        };
        let mut buf = Vec::new();
        encode_transition(&t, &mut buf);
        assert_eq!(decode_transition(&buf, 3, 1).unwrap(), t);
        assert!(decode_transition(&buf, 2, 1).is_err());
        assert!(decode_transition(&buf[..buf.len() - 1], 3, 1).is_err());
        let mut nan = buf.clone();
        nan[22..26].copy_from_slice(&f32::NAN.to_le_bytes());
        assert!(decode_transition(&nan, 3, 1).unwrap_err().contains("non-finite"));
    }

    #[test]
    fn interrupted_creations_and_deletions_are_cleaned_at_open() {
        let dir = std::env::temp_dir().join(format!("gpmpc-store-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        let store = Store::open(&dir).unwrap();
        let (sd, _log) = store.create_session("a", &serde_json::json!({"name": "a"})).unwrap();
        assert_eq!(sd.read_spec::<serde_json::Value>().unwrap()["name"], "a");
        store.create_session("b", &serde_json::json!({"name": "b"})).unwrap();
        std::fs::remove_file(dir.join("sessions/b/spec.json")).unwrap();
        std::fs::create_dir_all(dir.join("sessions/c.deleted")).unwrap();
        let store = Store::open(&dir).unwrap();
        let ids: Vec<String> = store.sessions().unwrap().into_iter().map(|s| s.id).collect();
        assert_eq!(ids, vec!["a"]);
        assert!(!dir.join("sessions/b").exists() && !dir.join("sessions/c.deleted").exists());
        store.delete_session("a").unwrap();
        assert!(store.sessions().unwrap().is_empty());
        let _ = std::fs::remove_dir_all(&dir);
    }
}
