//! The TD-MPC world model without encoder: dynamics (s,a)→s', reward (s,a)→r, twin Q with
//! Polyak-averaged targets, and a deterministic policy (report §3.1).
//!
//! Training lives here ([`WorldModel::update`], over the networks of [`mlp`]); each published
//! [`Snapshot`] carries plain copies of the weights for the planner's forward pass in
//! [`infer`].

pub mod correction;
pub mod infer;
pub mod mlp;
pub mod model_error;
mod nets;

pub use mlp::NamedTensor;
pub use nets::{Batch, Losses, ModelState, UpdateOutcome, WorldModel};

use std::sync::Arc;

use correction::Correction;
use infer::InferenceMlp;

/// One immutable published model. Planners hold an `Arc` of it for the whole plan; the
/// trainer replaces the session's current one atomically.
#[derive(Debug, Clone)]
pub struct Snapshot {
    /// 0 for the untrained initial model, then +1 per publication.
    pub version: u64,
    /// Gradient updates behind these weights.
    pub updates: u64,
    pub obs_dim: usize,
    pub act_dim: usize,
    pub dynamics: InferenceMlp,
    pub reward: InferenceMlp,
    pub q1: InferenceMlp,
    pub q2: InferenceMlp,
    pub policy: InferenceMlp,
    /// The GP correction fitted to the residuals of exactly these dynamics and reward
    /// weights; `None`: plan with the MLP alone.
    pub correction: Option<Arc<Correction>>,
}

impl Snapshot {
    /// Whether every weight is finite (a model that is not is never published).
    pub fn is_finite(&self) -> bool {
        [&self.dynamics, &self.reward, &self.q1, &self.q2, &self.policy].iter().all(|m| m.is_finite()) && self.correction.as_ref().is_none_or(|c| c.is_finite())
    }
}
