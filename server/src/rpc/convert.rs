//! The wire form of the agent settings: a request's `AgentConfig` over the defaults, and the
//! settings back as the request form and as `EffectiveConfig`. The learning core's types know
//! nothing of protobuf; this is the one place that maps them.

use gpmpc_proto::v1 as pb;

use crate::config::{AgentConfig, ConfigError, Mode, NewSequencePriority, UpdateSchedule};

/// Applies the planner fields set in a request.
fn apply_planner(d: &mut crate::config::PlannerConfig, p: &pb::PlannerConfig) {
    macro_rules! set { ($($f:ident),*) => { $( if let Some(v) = p.$f { d.$f = v; } )* } }
    set!(
        iterations,
        num_samples,
        num_policy_trajectories,
        num_elites,
        temperature,
        momentum,
        horizon,
        max_std,
        min_std,
        std_schedule_start,
        std_schedule_end,
        std_schedule_steps,
        discount,
        correct_policy_prior,
        clip_action,
        hold_std_floor
    );
}

/// The first field set in a request message, by its name (the fields of `model`, `training`
/// and `gp` that a serving session refuses to change).
macro_rules! first_set {
    ($m:expr, $prefix:literal: $($f:ident),*) => {
        None$(.or_else(|| $m.$f.is_some().then(|| concat!($prefix, ".", stringify!($f)))))*
    };
}

impl AgentConfig {
    /// This configuration with the changes a serving session accepts: planner fields (not
    /// the horizon, which the world model trains on) and the mode (unspecified: unchanged).
    /// Any set field of `model`, `training` or `gp` is refused by name.
    pub fn with_runtime_changes(&self, c: &pb::AgentConfig) -> Result<Self, ConfigError> {
        let fixed = c.model.as_ref().and_then(|m| first_set!(m, "model": hidden_dim))
            .or_else(|| c.training.as_ref().and_then(|t| first_set!(t, "training": batch_size, learning_rate, grad_clip_norm, tau, rho, reward_coef, value_coef, consistency_coef, per_alpha, per_beta, seed_steps, initial_updates, updates_per_step, replay_capacity, update_schedule, summed_losses, new_sequence_priority)))
            .or_else(|| c.gp.as_ref().and_then(|g| first_set!(g, "gp": kernel, num_inducing_points, error_tolerance, mll_subsample, fps_candidates, refit_every, learning_rate, hyper_steps_per_update, per_output_inducing, lengthscales_from_data, softplus_hyperparameters, dkl_latent_dim, dkl_hidden_dim, dkl_weight_decay)));
        if let Some(field) = fixed {
            return Err(ConfigError::new(field, "cannot change while the session serves (it shapes or trains the model); create a new session for it"));
        }
        let mut cfg = self.clone();
        if let Some(p) = &c.planner {
            if p.horizon.is_some_and(|h| h != self.planner.horizon) {
                return Err(ConfigError::new("planner.horizon", "cannot change while the session serves: the world model trains on sequences of this horizon"));
            }
            apply_planner(&mut cfg.planner, p);
        }
        cfg.mode = match pb::Mode::try_from(c.mode) {
            Ok(pb::Mode::Unspecified) => self.mode,
            Ok(pb::Mode::Realtime) => Mode::Realtime,
            Ok(pb::Mode::Lockstep) => Mode::Lockstep,
            Ok(pb::Mode::Frozen) => Mode::Frozen,
            Err(_) => return Err(ConfigError::new("mode", format!("unknown mode {}", c.mode))),
        };
        cfg.validate()?;
        Ok(cfg)
    }

    /// Applies the fields set in a request over the defaults.
    pub fn from_proto(c: Option<&pb::AgentConfig>) -> Result<Self, ConfigError> {
        let mut cfg = AgentConfig::default();
        if let Some(c) = c {
            if let Some(p) = &c.planner {
                apply_planner(&mut cfg.planner, p);
            }
            if let Some(m) = &c.model {
                if let Some(v) = m.hidden_dim {
                    cfg.model.hidden_dim = v;
                }
            }
            if let Some(t) = &c.training {
                let d = &mut cfg.training;
                macro_rules! set { ($($f:ident),*) => { $( if let Some(v) = t.$f { d.$f = v; } )* } }
                set!(
                    batch_size,
                    learning_rate,
                    grad_clip_norm,
                    tau,
                    rho,
                    reward_coef,
                    value_coef,
                    consistency_coef,
                    per_alpha,
                    per_beta,
                    seed_steps,
                    updates_per_step,
                    replay_capacity,
                    summed_losses
                );
                if t.initial_updates.is_some() {
                    d.initial_updates = t.initial_updates;
                }
                if let Some(s) = &t.update_schedule {
                    d.update_schedule = UpdateSchedule::parse(s)
                        .ok_or_else(|| ConfigError::new("training.update_schedule", format!("must be per_step or between_episodes, got {s:?}")))?;
                }
                if let Some(s) = &t.new_sequence_priority {
                    d.new_sequence_priority = NewSequencePriority::parse(s)
                        .ok_or_else(|| ConfigError::new("training.new_sequence_priority", format!("must be max_seen or max_held, got {s:?}")))?;
                }
            }
            if let Some(g) = &c.gp {
                let d = &mut cfg.gp;
                macro_rules! set { ($($f:ident),*) => { $( if let Some(v) = g.$f { d.$f = v; } )* } }
                set!(
                    num_inducing_points,
                    error_tolerance,
                    mll_subsample,
                    fps_candidates,
                    refit_every,
                    learning_rate,
                    hyper_steps_per_update,
                    per_output_inducing,
                    lengthscales_from_data,
                    softplus_hyperparameters,
                    dkl_latent_dim,
                    dkl_hidden_dim,
                    dkl_weight_decay
                );
                if let Some(k) = &g.kernel {
                    d.kernel = k.clone();
                }
            }
            cfg.mode = match pb::Mode::try_from(c.mode) {
                Ok(pb::Mode::Unspecified) | Ok(pb::Mode::Realtime) => Mode::Realtime,
                Ok(pb::Mode::Lockstep) => Mode::Lockstep,
                Ok(pb::Mode::Frozen) => Mode::Frozen,
                Err(_) => return Err(ConfigError::new("mode", format!("unknown mode {}", c.mode))),
            };
        }
        cfg.validate()?;
        Ok(cfg)
    }

    /// The request form of this configuration, every field set (what a client sends).
    pub fn to_proto(&self) -> pb::AgentConfig {
        let p = &self.planner;
        let t = &self.training;
        pb::AgentConfig {
            planner: Some(pb::PlannerConfig {
                iterations: Some(p.iterations),
                num_samples: Some(p.num_samples),
                num_policy_trajectories: Some(p.num_policy_trajectories),
                num_elites: Some(p.num_elites),
                temperature: Some(p.temperature),
                momentum: Some(p.momentum),
                horizon: Some(p.horizon),
                max_std: Some(p.max_std),
                min_std: Some(p.min_std),
                std_schedule_start: Some(p.std_schedule_start),
                std_schedule_end: Some(p.std_schedule_end),
                std_schedule_steps: Some(p.std_schedule_steps),
                discount: Some(p.discount),
                correct_policy_prior: Some(p.correct_policy_prior),
                clip_action: Some(p.clip_action),
                hold_std_floor: Some(p.hold_std_floor),
            }),
            model: Some(pb::ModelConfig { hidden_dim: Some(self.model.hidden_dim) }),
            training: Some(pb::TrainingConfig {
                batch_size: Some(t.batch_size),
                learning_rate: Some(t.learning_rate),
                grad_clip_norm: Some(t.grad_clip_norm),
                tau: Some(t.tau),
                rho: Some(t.rho),
                reward_coef: Some(t.reward_coef),
                value_coef: Some(t.value_coef),
                consistency_coef: Some(t.consistency_coef),
                per_alpha: Some(t.per_alpha),
                per_beta: Some(t.per_beta),
                seed_steps: Some(t.seed_steps),
                initial_updates: Some(t.initial_updates()),
                updates_per_step: Some(t.updates_per_step),
                replay_capacity: Some(t.replay_capacity),
                update_schedule: Some(t.update_schedule.as_str().to_string()),
                summed_losses: Some(t.summed_losses),
                new_sequence_priority: Some(t.new_sequence_priority.as_str().to_string()),
            }),
            mode: self.mode_proto() as i32,
            gp: Some(pb::GpConfig {
                kernel: Some(self.gp.kernel.clone()),
                num_inducing_points: Some(self.gp.num_inducing_points),
                error_tolerance: Some(self.gp.error_tolerance),
                mll_subsample: Some(self.gp.mll_subsample),
                fps_candidates: Some(self.gp.fps_candidates),
                refit_every: Some(self.gp.refit_every),
                learning_rate: Some(self.gp.learning_rate),
                hyper_steps_per_update: Some(self.gp.hyper_steps_per_update),
                per_output_inducing: Some(self.gp.per_output_inducing),
                lengthscales_from_data: Some(self.gp.lengthscales_from_data),
                softplus_hyperparameters: Some(self.gp.softplus_hyperparameters),
                dkl_latent_dim: Some(self.gp.dkl_latent_dim),
                dkl_hidden_dim: Some(self.gp.dkl_hidden_dim),
                dkl_weight_decay: Some(self.gp.dkl_weight_decay),
            }),
        }
    }

    pub fn mode_proto(&self) -> pb::Mode {
        match self.mode {
            Mode::Realtime => pb::Mode::Realtime,
            Mode::Lockstep => pb::Mode::Lockstep,
            Mode::Frozen => pb::Mode::Frozen,
        }
    }

    pub fn to_effective(&self) -> pb::EffectiveConfig {
        let p = &self.planner;
        let t = &self.training;
        pb::EffectiveConfig {
            iterations: p.iterations,
            num_samples: p.num_samples,
            num_policy_trajectories: p.num_policy_trajectories,
            num_elites: p.num_elites,
            temperature: p.temperature,
            momentum: p.momentum,
            horizon: p.horizon,
            max_std: p.max_std,
            min_std: p.min_std,
            std_schedule_start: p.std_schedule_start,
            std_schedule_end: p.std_schedule_end,
            std_schedule_steps: p.std_schedule_steps,
            discount: p.discount,
            correct_policy_prior: p.correct_policy_prior,
            clip_action: p.clip_action,
            hold_std_floor: p.hold_std_floor,
            hidden_dim: self.model.hidden_dim,
            batch_size: t.batch_size,
            learning_rate: t.learning_rate,
            grad_clip_norm: t.grad_clip_norm,
            tau: t.tau,
            rho: t.rho,
            reward_coef: t.reward_coef,
            value_coef: t.value_coef,
            consistency_coef: t.consistency_coef,
            per_alpha: t.per_alpha,
            per_beta: t.per_beta,
            seed_steps: t.seed_steps,
            initial_updates: t.initial_updates(),
            updates_per_step: t.updates_per_step,
            replay_capacity: t.replay_capacity,
            update_schedule: t.update_schedule.as_str().to_string(),
            summed_losses: t.summed_losses,
            new_sequence_priority: t.new_sequence_priority.as_str().to_string(),
            mode: self.mode_proto() as i32,
            gp_kernel: self.gp.kernel.clone(),
            gp_num_inducing_points: self.gp.num_inducing_points,
            gp_error_tolerance: self.gp.error_tolerance,
            gp_mll_subsample: self.gp.mll_subsample,
            gp_fps_candidates: self.gp.fps_candidates,
            gp_refit_every: self.gp.refit_every,
            gp_learning_rate: self.gp.learning_rate,
            gp_hyper_steps_per_update: self.gp.hyper_steps_per_update,
            gp_per_output_inducing: self.gp.per_output_inducing,
            gp_lengthscales_from_data: self.gp.lengthscales_from_data,
            gp_softplus_hyperparameters: self.gp.softplus_hyperparameters,
            gp_dkl_latent_dim: self.gp.dkl_latent_dim,
            gp_dkl_hidden_dim: self.gp.dkl_hidden_dim,
            gp_dkl_weight_decay: self.gp.dkl_weight_decay,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::gp::KernelKind;

    #[test]
    fn proto_round_trip_and_field_named_errors() {
        let mut c = AgentConfig::default();
        c.mode = Mode::Lockstep;
        c.planner.horizon = 7;
        c.training.summed_losses = true;
        c.training.new_sequence_priority = NewSequencePriority::MaxHeld;
        let back = AgentConfig::from_proto(Some(&c.to_proto())).unwrap();
        assert_eq!(back.planner.horizon, 7);
        assert_eq!(back.mode, Mode::Lockstep);
        assert!(back.training.summed_losses);
        assert_eq!(back.training.new_sequence_priority, NewSequencePriority::MaxHeld);
        let mut bad = c.to_proto();
        bad.training.as_mut().unwrap().new_sequence_priority = Some("max".into());
        assert_eq!(AgentConfig::from_proto(Some(&bad)).unwrap_err().field, "training.new_sequence_priority");
        let mut bad = c.to_proto();
        bad.planner.as_mut().unwrap().temperature = Some(f32::NAN);
        let err = AgentConfig::from_proto(Some(&bad)).unwrap_err();
        assert_eq!(err.field, "planner.temperature");
        let err = AgentConfig::from_toml("[planner]\nhorizon = 0\n").unwrap_err();
        assert_eq!(err.field, "planner.horizon");
        let err = AgentConfig::from_toml("[planner]\nhorizn = 3\n").unwrap_err();
        assert!(err.reason.contains("horizn"), "{err}");
    }

    #[test]
    fn gp_settings_round_trip() {
        let mut c = AgentConfig::default();
        c.gp.kernel = "matern32".into();
        c.gp.num_inducing_points = 1024;
        c.gp.fps_candidates = 4096;
        let back = AgentConfig::from_proto(Some(&c.to_proto())).unwrap();
        assert_eq!(back.gp, c.gp);
        assert_eq!(back.gp.kernel_kind(), Some(KernelKind::Matern32));
        let mut bad = c.to_proto();
        bad.gp.as_mut().unwrap().error_tolerance = Some(f64::NAN);
        assert_eq!(AgentConfig::from_proto(Some(&bad)).unwrap_err().field, "gp.error_tolerance");
    }
}
