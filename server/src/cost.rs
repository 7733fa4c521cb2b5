//! What a session will cost, computed from its spec before any of it is allocated, and the
//! budget an operator sets against it.
//!
//! Memory: the replay at capacity, the networks with their optimiser state, targets and
//! published copies, one update's activations, the GP's caches and the working set of a refit
//! at capacity, and the planner's workspace for the plans it may run at once. Work: the
//! floating-point operations of one plan, one update (with its GP hyperparameter steps), one
//! refit at capacity and the networks' initialisation. Each figure is an upper estimate of
//! what the code allocates or computes (the formulas are written next to the code they
//! bound and in docs/operators.md), so that a session the budget admits cannot exhaust the
//! machine later, when its replay has filled: a refusal at creation is cheap, an allocation
//! failure in a trainer aborts the process.

use crate::config::{AgentConfig, NewSequencePriority};
use crate::gp::KernelKind;

const F32: f64 = 4.0;
const F64: f64 = 8.0;

/// Parameters of one TD-MPC network `in → h → h → out` (weights and biases).
fn mlp_params(input: f64, hidden: f64, output: f64) -> f64 {
    input * hidden + hidden * hidden + hidden * output + 2.0 * hidden + output
}

/// The cost of one session, as [`SessionCost::of`] estimates it.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct SessionCost {
    pub replay_bytes: f64,
    /// Networks: weights, gradients, Adam moments, targets, published snapshots, and the
    /// activations of one update.
    pub model_bytes: f64,
    /// GP caches kept, plus the peak working set of a refit with the replay full.
    pub gp_bytes: f64,
    /// One plan's workspace times the plans of this session that may run at once.
    pub plan_bytes: f64,
    pub plan_flops: f64,
    pub update_flops: f64,
    pub refit_flops: f64,
    pub init_flops: f64,
}

impl SessionCost {
    /// Estimates the cost of a session with these dimensions and settings, whose plans may
    /// run `concurrent_plans` at a time.
    pub fn of(obs_dim: usize, act_dim: usize, cfg: &AgentConfig, concurrent_plans: usize) -> Self {
        let (ds, da) = (obs_dim as f64, act_dim as f64);
        let sa = ds + da;
        let h = cfg.model.hidden_dim as f64;
        let p = &cfg.planner;
        let t = &cfg.training;
        let horizon = p.horizon as f64;

        // Replay (train/replay.rs): per slot episode and step (u64), obs, action, next_obs
        // (f32), reward (f32), two flags; the PER tree's sums 2·next_pow2(capacity) f64, and
        // as many again for its maxima under `new_sequence_priority = max_held`.
        let capacity = t.replay_capacity as f64;
        let slot = 16.0 + (2.0 * ds + da + 1.0) * F32 + 2.0;
        let trees = if t.new_sequence_priority == NewSequencePriority::MaxHeld { 4.0 } else { 2.0 };
        let replay_bytes = capacity * slot + trees * (t.replay_capacity as u64).next_power_of_two() as f64 * F64;

        // Networks: dynamics, reward, twin Q, policy.
        let per_net = [mlp_params(sa, h, ds), mlp_params(sa, h, 1.0), mlp_params(sa, h, 1.0), mlp_params(sa, h, 1.0), mlp_params(ds, h, da)];
        let params: f64 = per_net.iter().sum();
        // Weights, gradients, two Adam moments, the Q targets, and two inference copies (the
        // published snapshot and the one being built).
        let param_bytes = params * F32 * 7.0;
        // One update rolls `horizon` steps of `batch` rows through every net, keeping each
        // layer's input and outputs for the backward pass (≈ 6 activations of width h per
        // net and step), and as many again for the gradients: buffers the model keeps from one
        // update to the next (about 72 MB at the default size, under this bound's 94 MB).
        let batch = t.batch_size as f64;
        let width = h.max(sa);
        let update_bytes = 2.0 * (horizon + 1.0) * batch * 5.0 * 6.0 * width * F32;
        let model_bytes = param_bytes + update_bytes;

        // One update: forward (2 flops per parameter and row) and backward (4) of every net
        // over the horizon's batch rows, the targets' and the policy's extra passes.
        let mut update_flops = 7.5 * batch * (horizon + 1.0) * params;
        // Orthogonal initialisation (modified Gram–Schmidt, world/mlp.rs): 2·short²·long per
        // weight matrix.
        let gram_schmidt = |a: f64, b: f64| 2.0 * a.min(b).powi(2) * a.max(b);
        let init_flops =
            [(sa, ds), (sa, 1.0), (sa, 1.0), (sa, 1.0), (ds, da)].iter().map(|&(i, o)| gram_schmidt(i, h) + gram_schmidt(h, h) + gram_schmidt(h, o)).sum();

        // Planning: the population's rollouts through dynamics and reward, the terminal
        // policy and twin Q, and the policy prior's rollout.
        let pop = (p.num_samples + p.num_policy_trajectories) as f64;
        let n_pi = p.num_policy_trajectories as f64;
        let iterations = p.iterations as f64;
        let f = |k: usize| 2.0 * per_net[k];
        let rollout_row = horizon * (f(0) + f(1)) + f(4) + f(2) + f(3);
        let mut plan_flops = iterations * pop * rollout_row + n_pi * (horizon * f(4) + (horizon - 1.0).max(0.0) * f(0));
        // Actions and the prior's (horizon × rows × da), the terminal noise (rows × da), and
        // per row block the activations of the widest layer, double-buffered, the state and
        // the returns.
        let mut one_plan_bytes = ((horizon * (pop + n_pi) + pop) * da + pop * (4.0 * width + ds + 4.0)) * F32;

        let mut gp_bytes = 0.0;
        let mut refit_flops = 0.0;
        if let Some(kind) = cfg.gp.kernel_kind() {
            let g = &cfg.gp;
            let outputs = ds + 1.0;
            let m = g.num_inducing_points as f64;
            // With deep kernel learning each output's kernel takes its L features.
            let latent = g.dkl_latent_dim as f64;
            let d = if latent > 0.0 { latent } else { sa };
            // Kernel parameters per output: ARD lengthscales and an outputscale, or Q
            // components of weight, d means and d scales for a spectral mixture.
            let kernel_params = match kind {
                KernelKind::SpectralMixture { q } => q as f64 * (1.0 + 2.0 * d),
                _ => d + 1.0,
            };
            let q_terms = match kind {
                KernelKind::SpectralMixture { q } => q as f64,
                _ => 1.0,
            };
            // A kernel entry costs ~3 flops per input dimension and component.
            let entry = 3.0 * d * q_terms + 10.0;
            let n = capacity;
            let candidates = if g.fps_candidates > 0 { (g.fps_candidates as f64).min(n) } else { n };
            // Kept: per output Z (m × d), a (m) in f64 and their f32 planner copy.
            let kept = outputs * m * (d + 1.0) * (F64 + F32);
            // Refit, replay full: inputs and residual targets (f64, gathered and centred), the
            // pivoted Cholesky's n_c × m factor with its 16-column speculation buffer and
            // residuals (one per output at once with per-output inducing sets), per output
            // K_ZZ, its factor and B (m² each) and a K_bZ block of 1,024 rows.
            let factors = if g.per_output_inducing { outputs } else { 1.0 };
            let refit_set = 2.0 * n * (d + outputs) * F64 + factors * candidates * (m + 20.0) * F64 + outputs * (3.0 * m * m + 2.0 * 1024.0 * m) * F64;
            // Hyperparameter steps on s points, every output at once: K̂, its factor and the
            // gradient's contraction matrix (s² each), and the kernel's parameter gradients.
            let s = g.mll_subsample as f64;
            let mll_set = outputs * (3.0 * s * s + s * kernel_params) * F64;
            gp_bytes = kept + refit_set.max(mll_set);
            refit_flops = candidates * m * (m + entry)
                + if g.fps_candidates > 0 { candidates * n * d * 3.0 } else { 0.0 }
                + outputs * (n * m * (entry + 2.0 * m) + m * m * m);
            // Per update: each hyperparameter step factors and differentiates an s × s Gram
            // matrix per output.
            update_flops += g.hyper_steps_per_update as f64 * outputs * (s * s * s / 3.0 + 2.0 * s * s * s + s * s * (entry + kernel_params * 4.0));
            // Planning: every rollout step adds the kernel row against Z for each output, and
            // so does each step of the policy prior's rollout where it is corrected.
            let corrected_rows = iterations * pop * horizon + if p.correct_policy_prior { n_pi * (horizon - 1.0).max(0.0) } else { 0.0 };
            plan_flops += corrected_rows * outputs * m * (entry + 2.0);
            // The correction's scratch: the population's kernel rows against Z.
            one_plan_bytes += pop * m * 2.0 * F32;
            if latent > 0.0 {
                // The extractor sa → H → B·L: its parameters with Adam's moments in f64 and the
                // planner's f32 copy; the refit's features of every stored row (computed in
                // blocks of 4,096 rows, whose hidden activations are kept for one block); one
                // forward and backward pass per hyperparameter step and one forward per rollout
                // step of the population.
                let h = g.dkl_hidden_dim as f64;
                let per_row = 2.0 * (sa * h + h * outputs * latent);
                gp_bytes += (sa * h + h + (h + 1.0) * outputs * latent) * (3.0 * F64 + F32) + n * outputs * latent * F64 + 2.0 * 4096.0 * h * F64;
                refit_flops += n * per_row;
                update_flops += g.hyper_steps_per_update as f64 * 3.0 * s * per_row;
                plan_flops += corrected_rows * per_row;
                one_plan_bytes += pop * (h + outputs * latent) * 2.0 * F32;
            }
        }
        let plan_bytes = one_plan_bytes * concurrent_plans.max(1) as f64;
        Self { replay_bytes, model_bytes, gp_bytes, plan_bytes, plan_flops, update_flops, refit_flops, init_flops }
    }

    pub fn bytes(&self) -> f64 {
        self.replay_bytes + self.model_bytes + self.gp_bytes + self.plan_bytes
    }

    /// The configuration field that most of the memory comes from, for refusals.
    fn heaviest_field(&self) -> &'static str {
        let parts = [
            (self.replay_bytes, "config.training.replay_capacity"),
            (self.model_bytes, "config.model.hidden_dim"),
            (self.gp_bytes, "config.gp.num_inducing_points"),
            (self.plan_bytes, "config.planner.num_samples"),
        ];
        parts.iter().max_by(|a, b| a.0.total_cmp(&b.0)).map_or("config", |p| p.1)
    }
}

/// The operator's limits on what one session, and all of them together, may cost.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Budget {
    pub max_session_bytes: u64,
    pub max_total_bytes: u64,
    pub max_plan_flops: f64,
    pub max_update_flops: f64,
    pub max_refit_flops: f64,
    pub max_init_flops: f64,
}

impl Budget {
    /// No limit at all (library use and tests that size nothing).
    pub fn unlimited() -> Self {
        Self {
            max_session_bytes: u64::MAX,
            max_total_bytes: u64::MAX,
            max_plan_flops: f64::INFINITY,
            max_update_flops: f64::INFINITY,
            max_refit_flops: f64::INFINITY,
            max_init_flops: f64::INFINITY,
        }
    }

    /// Checks one session against the per-session limits; the refusal names the field and
    /// the limit.
    pub fn admit(&self, cost: &SessionCost) -> Result<(), OverBudget> {
        let work = [
            (cost.init_flops, self.max_init_flops, "config.model.hidden_dim", "initialising the networks", "max_init_flops", "hidden_dim"),
            (
                cost.plan_flops,
                self.max_plan_flops,
                "config.planner",
                "one plan",
                "max_plan_flops",
                "num_samples, num_policy_trajectories, horizon, iterations, hidden_dim, gp.num_inducing_points",
            ),
            (
                cost.update_flops,
                self.max_update_flops,
                "config.training.batch_size",
                "one update",
                "max_update_flops",
                "batch_size, horizon, hidden_dim, gp.mll_subsample, gp.hyper_steps_per_update",
            ),
            (
                cost.refit_flops,
                self.max_refit_flops,
                "config.gp",
                "one GP refit with the replay full",
                "max_refit_flops",
                "gp.num_inducing_points, gp.fps_candidates, gp.kernel, training.replay_capacity",
            ),
        ];
        for (need, limit, field, what, key, knobs) in work {
            if need > limit {
                return Err(OverBudget::per_session(field, format!("{what} costs {need:.3e} flops, over limits.{key} = {limit:.3e}; lower {knobs}")));
            }
        }
        let bytes = cost.bytes();
        if bytes > self.max_session_bytes as f64 {
            return Err(OverBudget::per_session(
                cost.heaviest_field(),
                format!(
                    "the session needs about {} (replay {}, networks {}, GP {}, planner {}), over limits.max_session_bytes = {}",
                    human(bytes),
                    human(cost.replay_bytes),
                    human(cost.model_bytes),
                    human(cost.gp_bytes),
                    human(cost.plan_bytes),
                    human(self.max_session_bytes as f64)
                ),
            ));
        }
        Ok(())
    }

    /// Checks that a session of `cost` fits beside `committed` bytes of the others.
    pub fn admit_beside(&self, cost: &SessionCost, committed: f64) -> Result<(), OverBudget> {
        if committed + cost.bytes() > self.max_total_bytes as f64 {
            return Err(OverBudget {
                field: cost.heaviest_field(),
                total: true,
                reason: format!(
                    "the session needs about {}, and the server's sessions already hold {} of limits.max_total_bytes = {}",
                    human(cost.bytes()),
                    human(committed),
                    human(self.max_total_bytes as f64)
                ),
            });
        }
        Ok(())
    }
}

/// A session refused by the budget.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("{field}: {reason}")]
pub struct OverBudget {
    pub field: &'static str,
    /// Refused for what the other sessions hold (retrying later may succeed), not for what
    /// this one alone costs.
    pub total: bool,
    pub reason: String,
}

impl OverBudget {
    fn per_session(field: &'static str, reason: String) -> Self {
        Self { field, total: false, reason }
    }
}

/// Bytes in binary units, for messages.
fn human(bytes: f64) -> String {
    const UNITS: [&str; 5] = ["B", "KiB", "MiB", "GiB", "TiB"];
    let mut v = bytes;
    let mut u = 0;
    while v >= 1024.0 && u + 1 < UNITS.len() {
        v /= 1024.0;
        u += 1;
    }
    format!("{v:.1} {}", UNITS[u])
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_update_estimate_matches_the_counted_products_of_the_default_agent() {
        // Pendulum's default agent: ≈ 3.8 GFLOP of products per update (sim-bridge bench).
        let c = SessionCost::of(3, 1, &AgentConfig::default(), 1);
        assert!((3.0e9..5.0e9).contains(&c.update_flops), "{:.3e}", c.update_flops);
        // Replay at the default 10⁶ capacity: ~45 MB of slots and a 2²⁰-leaf tree.
        assert!((40e6..80e6).contains(&c.replay_bytes), "{}", human(c.replay_bytes));
    }

    #[test]
    fn each_limit_names_its_field() {
        let mut cfg = AgentConfig::default();
        let budget = Budget {
            max_plan_flops: 1e10,
            max_update_flops: 1e10,
            max_refit_flops: 1e12,
            max_init_flops: 1e10,
            max_session_bytes: 1 << 30,
            max_total_bytes: 2 << 30,
        };
        assert!(budget.admit(&SessionCost::of(3, 1, &cfg, 2)).is_ok());
        cfg.planner.horizon = 64;
        assert_eq!(budget.admit(&SessionCost::of(3, 1, &cfg, 2)).unwrap_err().field, "config.planner");
        cfg.planner.horizon = 5;
        cfg.model.hidden_dim = 4096;
        let e = budget.admit(&SessionCost::of(3, 1, &cfg, 2)).unwrap_err();
        assert!(e.reason.contains("max_plan_flops") || e.reason.contains("max_update_flops") || e.reason.contains("max_init_flops"), "{e}");
        cfg.model.hidden_dim = 256;
        cfg.training.replay_capacity = 100_000_000;
        let work_unbounded = Budget { max_plan_flops: f64::INFINITY, max_update_flops: f64::INFINITY, ..budget };
        let e = work_unbounded.admit(&SessionCost::of(1024, 256, &cfg, 2)).unwrap_err();
        assert_eq!(e.field, "config.training.replay_capacity", "{e}");
        assert!(e.reason.contains("max_session_bytes"), "{e}");
        cfg.training.replay_capacity = 10_000;
        let c = SessionCost::of(3, 1, &cfg, 2);
        let e = budget.admit_beside(&c, 2.0 * (1u64 << 30) as f64 - 1.0).unwrap_err();
        assert!(e.total && e.reason.contains("max_total_bytes"), "{e}");
    }
}
