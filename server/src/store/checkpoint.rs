//! Model checkpoints: one safetensors file per checkpoint, holding every tensor training
//! continues from (see [`crate::world::WorldModel::export_state`]) and, in the file's
//! `__metadata__`, a JSON [`CheckpointMeta`] (trainer position, optimiser steps, RNG state)
//! and a CRC-32 over that JSON and every tensor ([`super::signed_file`]).
//!
//! Extending it: a new part of the model adds its tensors under its own name prefix and its
//! scalars as one entry of [`CheckpointMeta::extra`]; both are covered by the CRC and are
//! carried through save and load untouched by the code here. The GP correction is the entry
//! `"gp"` (its fitter's state, `crate::session::durable` reads and writes it; the caches are
//! rebuilt from it, not stored). Bump [`FORMAT`] only for a change old readers must refuse.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use rand_pcg::Pcg64;
use serde::{Deserialize, Serialize};

use super::signed_file;
use crate::world::NamedTensor;

pub const FORMAT: u32 = 1;
const META_KEY: &str = "gpmpc.checkpoint";

/// Where training stood when the checkpoint was taken.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CheckpointMeta {
    pub format: u32,
    /// Version of the published snapshot these weights are (restored as the current one).
    pub model_version: u64,
    pub updates_done: u64,
    /// Transitions the replay held (for operators; the log is the source of truth).
    pub transitions_stored: u64,
    /// Latest losses: reward, value, dynamics, policy.
    pub losses: [f32; 4],
    /// Adam step count per network.
    pub adam_steps: BTreeMap<String, i32>,
    /// The trainer's RNG, so a restored trainer draws what the uninterrupted one would have.
    pub trainer_rng: Option<Pcg64>,
    /// Sections owned by other parts of the model (e.g. `"gp"`), stored as given.
    #[serde(default)]
    pub extra: BTreeMap<String, serde_json::Value>,
}

#[derive(Debug, Clone, PartialEq)]
pub struct Checkpoint {
    pub meta: CheckpointMeta,
    pub tensors: Vec<NamedTensor>,
}

/// The checkpoint as safetensors bytes.
pub fn encode(ck: &Checkpoint) -> anyhow::Result<Vec<u8>> {
    let meta_json = serde_json::to_string(&ck.meta)?;
    signed_file::encode(META_KEY, meta_json, &ck.tensors).map_err(anyhow::Error::msg)
}

/// Reads and verifies a checkpoint; the error says what is wrong with it.
pub fn decode(bytes: &[u8]) -> Result<Checkpoint, String> {
    let (meta_json, tensors) = signed_file::decode(bytes, META_KEY)?;
    let meta: CheckpointMeta = serde_json::from_str(&meta_json).map_err(|e| format!("{META_KEY}: {e}"))?;
    if meta.format != FORMAT {
        return Err(format!("format {} (this server reads {FORMAT})", meta.format));
    }
    Ok(Checkpoint { meta, tensors })
}

/// A session's `checkpoints/` folder: `ckpt-<updates>.safetensors`, newest kept.
pub struct CheckpointDir {
    dir: PathBuf,
    keep: usize,
}

impl CheckpointDir {
    pub fn new(dir: PathBuf, keep: usize) -> Self {
        Self { dir, keep: keep.max(1) }
    }

    fn files(&self) -> std::io::Result<Vec<(u64, PathBuf)>> {
        let mut out = Vec::new();
        for entry in std::fs::read_dir(&self.dir)? {
            let path = entry?.path();
            let name = path.file_name().and_then(|n| n.to_str()).unwrap_or_default();
            if let Some(n) = name.strip_prefix("ckpt-").and_then(|r| r.strip_suffix(".safetensors")).and_then(|n| n.parse().ok()) {
                out.push((n, path));
            }
        }
        out.sort();
        Ok(out)
    }

    /// Writes the checkpoint durably (temporary file, fsync, rename, fsync of the folder), then
    /// removes all but the newest `keep`.
    pub fn save(&self, ck: &Checkpoint) -> anyhow::Result<PathBuf> {
        let path = self.dir.join(format!("ckpt-{:012}.safetensors", ck.meta.updates_done));
        super::write_atomic(&path, &encode(ck)?)?;
        let files = self.files()?;
        for (_, old) in files.iter().take(files.len().saturating_sub(self.keep)) {
            if let Err(e) = std::fs::remove_file(old) {
                tracing::warn!(path = %old.display(), error = %e, "could not remove an old checkpoint");
            }
        }
        Ok(path)
    }

    /// The newest checkpoint that reads, verifies and that `accept` takes, with the problems
    /// of each newer one that did not (left on disk for inspection).
    pub fn load_latest(&self, mut accept: impl FnMut(&Checkpoint) -> Result<(), String>) -> (Option<(Checkpoint, PathBuf)>, Vec<String>) {
        let mut problems = Vec::new();
        let files = match self.files() {
            Ok(f) => f,
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => return (None, problems),
            Err(e) => {
                problems.push(format!("{}: {e}", self.dir.display()));
                return (None, problems);
            }
        };
        // A checkpoint being written when the server died: never renamed, never complete.
        if let Ok(entries) = std::fs::read_dir(&self.dir) {
            for path in entries.flatten().map(|e| e.path()).filter(|p| p.extension().is_some_and(|x| x == "tmp")) {
                let _ = std::fs::remove_file(path);
            }
        }
        for (_, path) in files.into_iter().rev() {
            let name = path.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
            let loaded = std::fs::read(&path).map_err(|e| e.to_string()).and_then(|b| decode(&b)).and_then(|ck| accept(&ck).map(|()| ck));
            match loaded {
                Ok(ck) => return (Some((ck, path)), problems),
                Err(why) => problems.push(format!("checkpoint {name} skipped: {why}")),
            }
        }
        (None, problems)
    }

    pub fn dir(&self) -> &Path {
        &self.dir
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{RngCore, SeedableRng};

    fn sample(updates: u64) -> Checkpoint {
        let mut rng = Pcg64::seed_from_u64(3);
        rng.next_u64();
        Checkpoint {
            meta: CheckpointMeta {
                format: FORMAT,
                model_version: 4,
                updates_done: updates,
                transitions_stored: 120,
                losses: [0.5, 1.0, 0.25, -3.0],
                adam_steps: [("dynamics".to_string(), 7)].into(),
                trainer_rng: Some(rng),
                extra: [("gp".to_string(), serde_json::json!({"lengthscale": [0.5, 2.0]}))].into(),
            },
            tensors: vec![
                NamedTensor { name: "dynamics.0.weight".into(), shape: vec![2, 3], data: vec![1.0, -2.0, 3.5, f32::MIN_POSITIVE, 0.0, 6.0] },
                NamedTensor { name: "gp.inducing".into(), shape: vec![1], data: vec![9.0] },
            ],
        }
    }

    #[test]
    fn round_trip_keeps_everything_including_extensions_and_rng() {
        let ck = sample(40);
        let back = decode(&encode(&ck).unwrap()).unwrap();
        assert_eq!(back, ck);
        let (mut a, mut b) = (ck.meta.trainer_rng.clone().unwrap(), back.meta.trainer_rng.unwrap());
        assert_eq!(a.next_u64(), b.next_u64());
    }

    #[test]
    fn any_flipped_byte_is_detected() {
        let bytes = encode(&sample(1)).unwrap();
        for i in (0..bytes.len()).step_by(7) {
            let mut bad = bytes.clone();
            bad[i] ^= 0x10;
            // A flip may leave valid JSON and valid tensors: the checksum must catch it then.
            if let Ok(ck) = decode(&bad) {
                panic!("byte {i} flipped and still decoded: {ck:?}");
            }
        }
    }

    #[test]
    fn the_newest_good_checkpoint_wins_and_old_ones_are_pruned() {
        let dir = std::env::temp_dir().join(format!("gpmpc-ckpt-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).unwrap();
        let cd = CheckpointDir::new(dir.clone(), 2);
        for u in [10, 20, 30] {
            cd.save(&sample(u)).unwrap();
        }
        let names: Vec<u64> = cd.files().unwrap().into_iter().map(|(n, _)| n).collect();
        assert_eq!(names, vec![20, 30]);
        let (got, problems) = cd.load_latest(|_| Ok(()));
        assert_eq!((got.unwrap().0.meta.updates_done, problems.len()), (30, 0));
        // An interrupted write leaves only a temporary file: ignored, then removed.
        std::fs::write(dir.join("ckpt-000000000040.tmp"), b"half a checkpoint").unwrap();
        let (got, problems) = cd.load_latest(|_| Ok(()));
        assert_eq!((got.unwrap().0.meta.updates_done, problems.len()), (30, 0));
        assert!(!dir.join("ckpt-000000000040.tmp").exists());
        // Corrupt the newest: the one before it is used, and the problem is named.
        let newest = dir.join("ckpt-000000000030.safetensors");
        let mut b = std::fs::read(&newest).unwrap();
        let n = b.len();
        b[n - 3] ^= 1;
        std::fs::write(&newest, b).unwrap();
        let (got, problems) = cd.load_latest(|_| Ok(()));
        assert_eq!(got.unwrap().0.meta.updates_done, 20);
        assert!(problems[0].contains("ckpt-000000000030") && problems[0].contains("checksum"), "{problems:?}");
        // One the caller refuses (wrong shapes for its session, say) is skipped too.
        let (got, problems) = cd.load_latest(|_| Err("shape".into()));
        assert!(got.is_none() && problems.len() == 2);
        let _ = std::fs::remove_dir_all(&dir);
    }
}
