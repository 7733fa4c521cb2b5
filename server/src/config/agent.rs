//! One session's agent settings: the reference's defaults and validation with field-named
//! errors. The wire form of these settings is `rpc::convert`'s.

use serde::{Deserialize, Serialize};

use crate::gp::KernelKind;

/// A configuration value the server refuses, with the dotted name of the offending field.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("{field}: {reason}")]
pub struct ConfigError {
    pub field: String,
    pub reason: String,
}

impl ConfigError {
    pub fn new(field: impl Into<String>, reason: impl Into<String>) -> Self {
        Self { field: field.into(), reason: reason.into() }
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "lowercase")]
pub enum Mode {
    /// Training runs freely; plans never wait for it.
    #[default]
    Realtime,
    /// A plan waits until every update due for the transitions received so far is done.
    Lockstep,
    /// Serving a model as it is: no updates, no refits, plans never wait. Transitions are
    /// still stored (and logged), and the updates they are owed run once the mode changes.
    Frozen,
}

/// When gradient updates are owed.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum UpdateSchedule {
    /// The initial block when seeding ends, then `updates_per_step` as each transition
    /// arrives: the next plan sees every update its data allows.
    #[default]
    PerStep,
    /// The reference's: nothing while an episode runs; when an episode that began after
    /// seeding ends, the initial block the first time, then `updates_per_step` × its length.
    /// The episode that begins as seeding ends is planned with the untrained model.
    BetweenEpisodes,
}

impl UpdateSchedule {
    pub fn parse(s: &str) -> Option<Self> {
        match s {
            "per_step" => Some(Self::PerStep),
            "between_episodes" => Some(Self::BetweenEpisodes),
            _ => None,
        }
    }

    pub fn as_str(self) -> &'static str {
        match self {
            Self::PerStep => "per_step",
            Self::BetweenEpisodes => "between_episodes",
        }
    }
}

/// The priority a sequence enters the prioritized replay with.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum NewSequencePriority {
    /// The largest priority any sequence has had (TD-MPC's): a new sequence stays as likely
    /// as the worst TD error ever seen until its first update.
    #[default]
    MaxSeen,
    /// The largest priority held now (the reference's `_priorities[:idx].max()`), which falls
    /// as the held TD errors do.
    MaxHeld,
}

impl NewSequencePriority {
    pub fn parse(s: &str) -> Option<Self> {
        match s {
            "max_seen" => Some(Self::MaxSeen),
            "max_held" => Some(Self::MaxHeld),
            _ => None,
        }
    }

    pub fn as_str(self) -> &'static str {
        match self {
            Self::MaxSeen => "max_seen",
            Self::MaxHeld => "max_held",
        }
    }
}

/// MPPI settings. Std values are in half-ranges of the action bounds: the planner works in
/// actions normalised to [-1, 1] and maps to the true bounds only at its edge.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct PlannerConfig {
    pub iterations: u32,
    pub num_samples: u32,
    pub num_policy_trajectories: u32,
    pub num_elites: u32,
    pub temperature: f32,
    pub momentum: f32,
    pub horizon: u32,
    pub max_std: f32,
    pub min_std: f32,
    pub std_schedule_start: f32,
    pub std_schedule_end: f32,
    pub std_schedule_steps: u32,
    pub discount: f32,
    /// Whether the policy-prior trajectories are rolled through the corrected model (the
    /// reference rolls them through the MLPs alone and corrects only the returns).
    pub correct_policy_prior: bool,
    /// Whether an exploring plan's action (the drawn elite's first action plus noise of its
    /// std) is clipped into the bounds. The reference returns it unclipped, leaving the env to
    /// clip what it applies (its control costs are then on the unclipped action), and trains
    /// on the unclipped value.
    pub clip_action: bool,
    /// Whether the exploration floor holds through each episode at the schedule's value where
    /// the newest episode that brought updates began (the schedule's start before any), as the
    /// reference refreshes its std only inside its updates, with the step its episode began
    /// at. `false`: the schedule at the transitions stored, step by step.
    pub hold_std_floor: bool,
}

impl Default for PlannerConfig {
    fn default() -> Self {
        Self {
            iterations: 6,
            num_samples: 512,
            num_policy_trajectories: 25,
            num_elites: 64,
            temperature: 0.5,
            momentum: 0.1,
            horizon: 5,
            max_std: 2.0,
            min_std: 0.05,
            std_schedule_start: 0.5,
            std_schedule_end: 0.05,
            std_schedule_steps: 2000,
            discount: 0.99,
            correct_policy_prior: false,
            clip_action: true,
            hold_std_floor: false,
        }
    }
}

impl PlannerConfig {
    /// Lower clamp of the MPPI std after `env_steps` steps: the reference's linear schedule.
    pub fn std_floor(&self, env_steps: u64) -> f32 {
        let frac = if self.std_schedule_steps == 0 { 1.0 } else { (env_steps as f64 / self.std_schedule_steps as f64).min(1.0) as f32 };
        self.std_schedule_start + (self.std_schedule_end - self.std_schedule_start) * frac
    }
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ModelConfig {
    pub hidden_dim: u32,
}

impl Default for ModelConfig {
    fn default() -> Self {
        Self { hidden_dim: 256 }
    }
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct TrainingConfig {
    pub batch_size: u32,
    pub learning_rate: f32,
    pub grad_clip_norm: f32,
    pub tau: f32,
    pub rho: f32,
    pub reward_coef: f32,
    pub value_coef: f32,
    pub consistency_coef: f32,
    pub per_alpha: f32,
    pub per_beta: f32,
    pub seed_steps: u32,
    /// Updates due the moment seeding ends; `None` means "as many as seed steps".
    pub initial_updates: Option<u32>,
    pub updates_per_step: f32,
    pub replay_capacity: u32,
    pub update_schedule: UpdateSchedule,
    /// The loss as the reference's code computes it rather than as its report writes it: its
    /// four per-sample accumulators are one tensor (`(torch.zeros(n),) * 4`), so the loss is
    /// (consistency_coef + reward_coef + value_coef) · clamp(consistency + reward + value +
    /// the L1 priority term), and that whole sum is each sequence's new priority.
    pub summed_losses: bool,
    pub new_sequence_priority: NewSequencePriority,
}

impl Default for TrainingConfig {
    fn default() -> Self {
        Self {
            batch_size: 256,
            learning_rate: 1e-3,
            grad_clip_norm: 10.0,
            tau: 0.01,
            rho: 0.5,
            reward_coef: 0.5,
            value_coef: 0.1,
            consistency_coef: 2.0,
            per_alpha: 0.6,
            per_beta: 0.4,
            seed_steps: 800,
            initial_updates: None,
            updates_per_step: 1.0,
            replay_capacity: 1_000_000,
            update_schedule: UpdateSchedule::PerStep,
            summed_losses: false,
            new_sequence_priority: NewSequencePriority::MaxSeen,
        }
    }
}

impl TrainingConfig {
    pub fn initial_updates(&self) -> u32 {
        self.initial_updates.unwrap_or(self.seed_steps)
    }

    /// Gradient updates the per-step schedule owes once `stored` transitions have arrived:
    /// none while seeding, the initial block when seeding ends, then `updates_per_step` per
    /// further step (the reference's counts, owed per step instead of per episode block).
    pub fn updates_due_per_step(&self, stored: u64) -> u64 {
        let seed = self.seed_steps as u64;
        if stored < seed.max(1) {
            return 0;
        }
        self.initial_updates() as u64 + ((stored - seed) as f64 * self.updates_per_step as f64).floor() as u64
    }
}

/// The GP correction (report §3.2). Defaults are the reference's (`default.yaml`), except
/// the kernel: "none" keeps a session the plain TD-MPC baseline unless it asks for a GP.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct GpConfig {
    /// "none", "rbf", "matern12", "matern32", "matern52", "sm" or "sm<Q>" (Q in 1..=16).
    pub kernel: String,
    pub num_inducing_points: u32,
    pub error_tolerance: f64,
    pub mll_subsample: u32,
    /// 0: no farthest-point preselection.
    pub fps_candidates: u32,
    /// 0: refit after every episode (the reference); N: every N stored transitions.
    pub refit_every: u32,
    pub learning_rate: f64,
    pub hyper_steps_per_update: u32,
    pub per_output_inducing: bool,
    /// Start each input's ARD lengthscale at that input's standard deviation in the first
    /// hyperparameter step's subsample (false: GPyTorch's 0.693 for every input, the
    /// reference's, which on raw inputs of unequal scales starts far from any fit).
    pub lengthscales_from_data: bool,
    /// Adam steps each positive hyperparameter (output scale, lengthscales, noise above its
    /// floor) in GPyTorch's raw coordinate softplus⁻¹(θ), as the reference does (false: in
    /// log θ, where a step scales θ by the same factor at every size).
    pub softplus_hyperparameters: bool,
    /// Deep kernel learning: features per output from a shared extractor (0: the GPs take
    /// the raw state-action row; the reference's DKL uses 3, its `pendulum_dkl_2d` 2).
    pub dkl_latent_dim: u32,
    /// The extractor's hidden width.
    pub dkl_hidden_dim: u32,
    /// L2 penalty on the extractor's parameters in its Adam step (the reference: 1e-4 when
    /// enabled, else 0).
    pub dkl_weight_decay: f64,
}

impl Default for GpConfig {
    fn default() -> Self {
        Self {
            kernel: "none".into(),
            num_inducing_points: 256,
            error_tolerance: 1e-6,
            mll_subsample: 256,
            fps_candidates: 0,
            refit_every: 0,
            learning_rate: 1e-3,
            hyper_steps_per_update: 1,
            per_output_inducing: false,
            lengthscales_from_data: false,
            softplus_hyperparameters: false,
            dkl_latent_dim: 0,
            dkl_hidden_dim: 256,
            dkl_weight_decay: 0.0,
        }
    }
}

impl GpConfig {
    /// The kernel, or `None` for the uncorrected baseline.
    pub fn kernel_kind(&self) -> Option<KernelKind> {
        if self.kernel.eq_ignore_ascii_case("none") {
            None
        } else {
            KernelKind::parse(&self.kernel)
        }
    }

    pub fn enabled(&self) -> bool {
        self.kernel_kind().is_some()
    }

    /// Refits owed once `stored` transitions (of which `episodes_ended` closed an episode, at
    /// or after seeding) are in: the cadence counted from the end of seeding.
    pub fn refits_due(&self, stored: u64, episodes_ended: u64, seed_steps: u64) -> u64 {
        if !self.enabled() {
            return 0;
        }
        match self.refit_every {
            0 => episodes_ended,
            n if stored >= seed_steps.max(1) => 1 + (stored - seed_steps.max(1)) / n as u64,
            _ => 0,
        }
    }

    fn validate(&self) -> Result<(), ConfigError> {
        check(
            self.kernel.eq_ignore_ascii_case("none") || KernelKind::parse(&self.kernel).is_some(),
            "gp.kernel",
            format!("must be none, rbf, matern12, matern32, matern52, sm or sm<Q> with Q in 1..={}, got {:?}", crate::gp::MAX_SM_COMPONENTS, self.kernel),
        )?;
        check((1..=4096).contains(&self.num_inducing_points), "gp.num_inducing_points", format!("must be in 1..=4096, got {}", self.num_inducing_points))?;
        check(
            self.error_tolerance.is_finite() && (0.0..1.0).contains(&self.error_tolerance),
            "gp.error_tolerance",
            format!("must be a finite number in [0, 1), got {}", self.error_tolerance),
        )?;
        check((2..=8192).contains(&self.mll_subsample), "gp.mll_subsample", format!("must be in 2..=8192, got {}", self.mll_subsample))?;
        check(
            self.fps_candidates == 0 || (self.num_inducing_points..=1_000_000).contains(&self.fps_candidates),
            "gp.fps_candidates",
            format!("must be 0 or in num_inducing_points..=1000000, got {}", self.fps_candidates),
        )?;
        check(
            self.learning_rate.is_finite() && (1e-9..=1.0).contains(&self.learning_rate),
            "gp.learning_rate",
            format!("must be a finite number in [1e-9, 1], got {}", self.learning_rate),
        )?;
        check(self.hyper_steps_per_update <= 64, "gp.hyper_steps_per_update", format!("must be at most 64, got {}", self.hyper_steps_per_update))?;
        check(self.dkl_latent_dim <= 32, "gp.dkl_latent_dim", format!("must be in 0..=32, got {}", self.dkl_latent_dim))?;
        check((1..=2048).contains(&self.dkl_hidden_dim), "gp.dkl_hidden_dim", format!("must be in 1..=2048, got {}", self.dkl_hidden_dim))?;
        check(
            self.dkl_weight_decay.is_finite() && (0.0..=1.0).contains(&self.dkl_weight_decay),
            "gp.dkl_weight_decay",
            format!("must be a finite number in [0, 1], got {}", self.dkl_weight_decay),
        )?;
        check(
            self.dkl_latent_dim == 0 || self.per_output_inducing,
            "gp.per_output_inducing",
            "must be true with gp.dkl_latent_dim > 0: each output's GP works in a feature space of its own, so it needs inducing points of its own",
        )?;
        Ok(())
    }
}

/// Everything one session's agent runs with.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, Default)]
#[serde(default, deny_unknown_fields)]
pub struct AgentConfig {
    pub planner: PlannerConfig,
    pub model: ModelConfig,
    pub training: TrainingConfig,
    pub mode: Mode,
    pub gp: GpConfig,
}

fn check(ok: bool, field: &str, reason: impl Into<String>) -> Result<(), ConfigError> {
    if ok {
        Ok(())
    } else {
        Err(ConfigError::new(field, reason))
    }
}

fn finite_in(v: f32, lo: f32, hi: f32, field: &str) -> Result<(), ConfigError> {
    check(v.is_finite() && v >= lo && v <= hi, field, format!("must be a finite number in [{lo}, {hi}], got {v}"))
}

impl AgentConfig {
    /// Checks every field; the error names the first offending one as `section.field`.
    pub fn validate(&self) -> Result<(), ConfigError> {
        let p = &self.planner;
        check((1..=64).contains(&p.iterations), "planner.iterations", format!("must be in 1..=64, got {}", p.iterations))?;
        check((1..=65_536).contains(&p.num_samples), "planner.num_samples", format!("must be in 1..=65536, got {}", p.num_samples))?;
        check(p.num_policy_trajectories <= 65_536, "planner.num_policy_trajectories", "must be at most 65536")?;
        check(
            p.num_elites >= 1 && p.num_elites <= p.num_samples + p.num_policy_trajectories,
            "planner.num_elites",
            format!("must be in 1..=num_samples+num_policy_trajectories, got {}", p.num_elites),
        )?;
        finite_in(p.temperature, 1e-6, 1e6, "planner.temperature")?;
        finite_in(p.momentum, 0.0, 0.999, "planner.momentum")?;
        check((1..=64).contains(&p.horizon), "planner.horizon", format!("must be in 1..=64, got {}", p.horizon))?;
        finite_in(p.max_std, 1e-4, 100.0, "planner.max_std")?;
        finite_in(p.min_std, 0.0, 100.0, "planner.min_std")?;
        finite_in(p.std_schedule_start, 0.0, p.max_std, "planner.std_schedule_start")?;
        finite_in(p.std_schedule_end, 0.0, p.max_std, "planner.std_schedule_end")?;
        finite_in(p.discount, 0.0, 1.0, "planner.discount")?;
        check((8..=4096).contains(&self.model.hidden_dim), "model.hidden_dim", format!("must be in 8..=4096, got {}", self.model.hidden_dim))?;
        let t = &self.training;
        check((1..=65_536).contains(&t.batch_size), "training.batch_size", format!("must be in 1..=65536, got {}", t.batch_size))?;
        finite_in(t.learning_rate, 1e-9, 1.0, "training.learning_rate")?;
        finite_in(t.grad_clip_norm, 1e-6, 1e9, "training.grad_clip_norm")?;
        finite_in(t.tau, 0.0, 1.0, "training.tau")?;
        finite_in(t.rho, 0.0, 1.0, "training.rho")?;
        finite_in(t.reward_coef, 0.0, 1e6, "training.reward_coef")?;
        finite_in(t.value_coef, 0.0, 1e6, "training.value_coef")?;
        finite_in(t.consistency_coef, 0.0, 1e6, "training.consistency_coef")?;
        finite_in(t.per_alpha, 0.0, 1.0, "training.per_alpha")?;
        finite_in(t.per_beta, 0.0, 1.0, "training.per_beta")?;
        finite_in(t.updates_per_step, 0.0, 1000.0, "training.updates_per_step")?;
        check(
            t.replay_capacity as u64 >= (p.horizon as u64 + 1) && t.replay_capacity <= 100_000_000,
            "training.replay_capacity",
            format!("must be in horizon+1..=100000000, got {}", t.replay_capacity),
        )?;
        self.gp.validate()
    }

    /// Reads a TOML agent configuration (the files under `configs/`).
    pub fn from_toml(text: &str) -> Result<Self, ConfigError> {
        let cfg: AgentConfig = toml::from_str(text).map_err(|e| ConfigError::new("config", e.to_string().lines().collect::<Vec<_>>().join(" ")))?;
        cfg.validate()?;
        Ok(cfg)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn defaults_are_the_reference_configuration_and_valid() {
        let c = AgentConfig::default();
        c.validate().unwrap();
        assert_eq!((c.planner.iterations, c.planner.num_samples, c.planner.num_elites), (6, 512, 64));
        assert_eq!(c.training.seed_steps, 800);
        assert!((c.planner.std_floor(0) - 0.5).abs() < 1e-7);
        assert!((c.planner.std_floor(1000) - 0.275).abs() < 1e-6);
        assert!((c.planner.std_floor(5000) - 0.05).abs() < 1e-7);
    }

    #[test]
    fn update_schedule_matches_the_reference_block_counts() {
        let t = TrainingConfig::default();
        assert_eq!(t.updates_due_per_step(799), 0);
        assert_eq!(t.updates_due_per_step(800), 800);
        // Pendulum: 16 episodes of 200 steps -> 3000 updates by the last episode's start.
        assert_eq!(t.updates_due_per_step(3000), 3000);
        let reacher = TrainingConfig { seed_steps: 100, initial_updates: Some(400), updates_per_step: 2.0, ..t };
        assert_eq!(reacher.updates_due_per_step(150), 500);
    }

    #[test]
    fn gp_settings_round_trip_validate_and_schedule() {
        let mut c = AgentConfig::default();
        assert!(!c.gp.enabled());
        c.gp.kernel = "matern32".into();
        c.gp.num_inducing_points = 1024;
        c.gp.fps_candidates = 4096;
        assert_eq!(c.gp.kernel_kind(), Some(KernelKind::Matern32));
        c.validate().unwrap();
        let err = AgentConfig::from_toml("[gp]\nkernel = \"cubic\"\n").unwrap_err();
        assert_eq!(err.field, "gp.kernel");
        let err = AgentConfig::from_toml("[gp]\nkernel = \"rbf\"\nnum_inducing_points = 512\nfps_candidates = 100\n").unwrap_err();
        assert_eq!(err.field, "gp.fps_candidates");
        let bad = AgentConfig { gp: GpConfig { error_tolerance: f64::NAN, ..c.gp.clone() }, ..c.clone() };
        assert_eq!(bad.validate().unwrap_err().field, "gp.error_tolerance");
        let dkl = AgentConfig { gp: GpConfig { dkl_latent_dim: 3, ..c.gp.clone() }, ..c.clone() };
        assert_eq!(dkl.validate().unwrap_err().field, "gp.per_output_inducing", "each output's features need inducing points of their own");
        let dkl = AgentConfig { gp: GpConfig { dkl_latent_dim: 3, per_output_inducing: true, ..c.gp.clone() }, ..c.clone() };
        assert!(dkl.validate().is_ok());
        for (gp, field) in [
            (GpConfig { dkl_latent_dim: 33, ..dkl.gp.clone() }, "gp.dkl_latent_dim"),
            (GpConfig { dkl_hidden_dim: 0, ..dkl.gp.clone() }, "gp.dkl_hidden_dim"),
            (GpConfig { dkl_weight_decay: -1e-4, ..dkl.gp.clone() }, "gp.dkl_weight_decay"),
            (GpConfig { dkl_weight_decay: f64::INFINITY, ..dkl.gp.clone() }, "gp.dkl_weight_decay"),
        ] {
            assert_eq!(AgentConfig { gp, ..c.clone() }.validate().unwrap_err().field, field);
        }
        // Cadence: per episode end by default, else every N transitions after seeding.
        assert_eq!(c.gp.refits_due(3000, 11, 800), 11);
        let every = GpConfig { kernel: "rbf".into(), refit_every: 500, ..GpConfig::default() };
        assert_eq!(every.refits_due(799, 3, 800), 0);
        assert_eq!(every.refits_due(800, 4, 800), 1);
        assert_eq!(every.refits_due(1799, 4, 800), 2);
        assert_eq!(GpConfig::default().refits_due(3000, 11, 800), 0);
    }
}
