//! The TD-MPC networks and their update (report §3.1, the reference's latent-rollout losses).

use faer::Mat;
use rand::Rng;
use rand_distr::StandardNormal;

use super::infer::state_action;
use super::mlp::{clip_grad_norm, Adam, Kind, NamedTensor, Net, Params, Tape};
use super::Snapshot;
use crate::config::{AgentConfig, TrainingConfig};

/// Noise on policy actions inside the losses: N(0, min_std²) clipped to ±0.3, as TD-MPC.
const POLICY_NOISE_CLIP: f32 = 0.3;
/// Per-sample loss terms are clamped here (the reference's 1e4); past it they pass no gradient.
const LOSS_CLAMP: f32 = 1e4;

/// One training batch: `batch` sequences of `horizon + 1` observations from the replay.
#[derive(Debug, Clone)]
pub struct Batch {
    pub horizon: usize,
    pub batch: usize,
    /// `[t][b][obs]`, t in 0..=horizon: observation t of each sequence (t = horizon is the
    /// next observation of the last transition).
    pub obs: Vec<f32>,
    /// `[t][b][act]`, t in 0..horizon, normalised to [-1, 1].
    pub actions: Vec<f32>,
    /// `[t][b]`.
    pub rewards: Vec<f32>,
    /// `[t][b]`: 0 where transition t terminated the episode (no bootstrap), else 1.
    pub continues: Vec<f32>,
    /// Importance weights of prioritized replay, `[b]`, max-normalised.
    pub weights: Vec<f32>,
}

#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct Losses {
    pub reward: f32,
    pub value: f32,
    pub dynamics: f32,
    pub policy: f32,
}

impl Losses {
    pub fn is_finite(&self) -> bool {
        self.reward.is_finite() && self.value.is_finite() && self.dynamics.is_finite() && self.policy.is_finite()
    }
}

pub struct UpdateOutcome {
    pub losses: Losses,
    /// New priorities of the sampled sequences, `[b]`.
    pub priorities: Vec<f32>,
}

/// A world model's training state as named tensors (see [`WorldModel::export_state`]).
#[derive(Debug, Clone, PartialEq, Default)]
pub struct ModelState {
    pub tensors: Vec<NamedTensor>,
    pub adam_steps: Vec<(String, i32)>,
}

struct Trained {
    net: Net,
    opt: Adam,
}

impl Trained {
    fn new(net: Net, lr: f32) -> Self {
        let opt = Adam::new(&net, lr);
        Self { net, opt }
    }

    fn step(&mut self, mut grads: Params, clip: f32) {
        clip_grad_norm(&mut grads, clip);
        self.opt.step(&mut self.net, &grads);
    }
}

pub struct WorldModel {
    obs_dim: usize,
    act_dim: usize,
    training: TrainingConfig,
    discount: f32,
    policy_noise_std: f32,
    dynamics: Trained,
    reward: Trained,
    q1: Trained,
    q2: Trained,
    q1_target: Net,
    q2_target: Net,
    policy: Trained,
}

/// Stacks matrices with the same columns on top of each other.
fn vstack(parts: &[&Mat<f32>]) -> Mat<f32> {
    let rows: usize = parts.iter().map(|m| m.nrows()).sum();
    let cols = parts[0].ncols();
    let mut out = Mat::zeros(rows, cols);
    let mut r0 = 0;
    for p in parts {
        for j in 0..cols {
            out.col_as_slice_mut(j)[r0..r0 + p.nrows()].copy_from_slice(p.col_as_slice(j));
        }
        r0 += p.nrows();
    }
    out
}

impl WorldModel {
    pub fn new(obs_dim: usize, act_dim: usize, cfg: &AgentConfig, rng: &mut impl Rng) -> anyhow::Result<Self> {
        let h = cfg.model.hidden_dim as usize;
        let sa = obs_dim + act_dim;
        let lr = cfg.training.learning_rate;
        let dynamics = Trained::new(Net::new(Kind::Mlp, sa, h, obs_dim, rng), lr);
        let reward = Trained::new(Net::new(Kind::Mlp, sa, h, 1, rng), lr);
        let q1 = Trained::new(Net::new(Kind::Q, sa, h, 1, rng), lr);
        let q2 = Trained::new(Net::new(Kind::Q, sa, h, 1, rng), lr);
        let policy = Trained::new(Net::new(Kind::Policy, obs_dim, h, act_dim, rng), lr);
        Ok(Self {
            obs_dim,
            act_dim,
            training: cfg.training.clone(),
            discount: cfg.planner.discount,
            policy_noise_std: cfg.planner.min_std,
            q1_target: q1.net.clone(),
            q2_target: q2.net.clone(),
            dynamics,
            reward,
            q1,
            q2,
            policy,
        })
    }

    pub fn obs_dim(&self) -> usize {
        self.obs_dim
    }

    pub fn act_dim(&self) -> usize {
        self.act_dim
    }

    /// Copies the current weights into an immutable snapshot for the planner.
    pub fn snapshot(&self, version: u64, updates: u64) -> anyhow::Result<Snapshot> {
        Ok(Snapshot {
            version,
            updates,
            obs_dim: self.obs_dim,
            act_dim: self.act_dim,
            dynamics: self.dynamics.net.to_inference(),
            reward: self.reward.net.to_inference(),
            q1: self.q1.net.to_inference(),
            q2: self.q2.net.to_inference(),
            policy: self.policy.net.to_inference(),
            correction: None,
        })
    }

    /// The dynamics' and reward's predictions for state-action rows `x` with the current
    /// training weights (the GP's residual targets between publications).
    pub fn predict(&self, x: &Mat<f32>) -> (Mat<f32>, Mat<f32>) {
        (self.dynamics.net.forward(x.clone()).y, self.reward.net.forward(x.clone()).y)
    }

    /// Everything training continues from: each network's weights (`dynamics.0.weight`, ...),
    /// its Adam moments (`optim.dynamics.exp_avg.0.weight`, `...exp_avg_sq...`), the target
    /// Qs (`q1_target.*`), and each optimiser's step count.
    pub fn export_state(&self) -> ModelState {
        let mut tensors = Vec::new();
        let mut adam_steps = Vec::new();
        for (name, t) in self.trained() {
            let (step, m, v) = t.opt.state();
            tensors.extend(t.net.p.named(&format!("{name}.")));
            tensors.extend(m.named(&format!("optim.{name}.exp_avg.")));
            tensors.extend(v.named(&format!("optim.{name}.exp_avg_sq.")));
            adam_steps.push((name.to_string(), step));
        }
        tensors.extend(self.q1_target.p.named("q1_target."));
        tensors.extend(self.q2_target.p.named("q2_target."));
        ModelState { tensors, adam_steps }
    }

    /// Replaces weights, moments, targets and steps with `state`'s. Every tensor this model has
    /// must be there with its shape (else nothing changes); tensors it does not know are left
    /// to their owners (a GP section, say).
    pub fn import_state(&mut self, state: &ModelState) -> Result<(), String> {
        let by_name: std::collections::HashMap<String, NamedTensor> = state.tensors.iter().map(|t| (t.name.clone(), t.clone())).collect();
        let steps: std::collections::HashMap<&str, i32> = state.adam_steps.iter().map(|(n, s)| (n.as_str(), *s)).collect();
        let mut loaded = Vec::new();
        for (name, t) in self.trained() {
            let step = *steps.get(name).ok_or_else(|| format!("optimiser step of {name} is missing"))?;
            let (_, m, v) = t.opt.state();
            loaded.push((
                t.net.p.from_named(&format!("{name}."), &by_name)?,
                step,
                m.from_named(&format!("optim.{name}.exp_avg."), &by_name)?,
                v.from_named(&format!("optim.{name}.exp_avg_sq."), &by_name)?,
            ));
        }
        let q1t = self.q1_target.p.from_named("q1_target.", &by_name)?;
        let q2t = self.q2_target.p.from_named("q2_target.", &by_name)?;
        for (t, (p, step, m, v)) in self.trained_mut().into_iter().zip(loaded) {
            t.net.p = p;
            t.opt.set_state(step, m, v);
        }
        self.q1_target.p = q1t;
        self.q2_target.p = q2t;
        Ok(())
    }

    fn trained(&self) -> [(&'static str, &Trained); 5] {
        [("dynamics", &self.dynamics), ("reward", &self.reward), ("q1", &self.q1), ("q2", &self.q2), ("policy", &self.policy)]
    }

    fn trained_mut(&mut self) -> [&mut Trained; 5] {
        [&mut self.dynamics, &mut self.reward, &mut self.q1, &mut self.q2, &mut self.policy]
    }

    /// π(z) plus clipped Gaussian noise, clamped to [-1, 1]; also returns the pass-through
    /// mask of the clamp (1 where the gradient flows).
    fn noisy_policy(&self, z: &Mat<f32>, rng: &mut impl Rng) -> (Tape, Mat<f32>, Mat<f32>) {
        let tape = self.policy.net.forward(z.clone());
        let mut a = tape.y.clone();
        let mut pass = Mat::zeros(a.nrows(), a.ncols());
        for j in 0..a.ncols() {
            for (i, v) in a.col_as_slice_mut(j).iter_mut().enumerate() {
                let noise = (rng.sample::<f32, _>(StandardNormal) * self.policy_noise_std).clamp(-POLICY_NOISE_CLIP, POLICY_NOISE_CLIP);
                let raw = *v + noise;
                *v = raw.clamp(-1.0, 1.0);
                pass[(i, j)] = if (-1.0..=1.0).contains(&raw) { 1.0 } else { 0.0 };
            }
        }
        (tape, a, pass)
    }

    /// One TD-MPC gradient step on the world model, one on the policy, one Polyak step of the
    /// target Qs.
    pub fn update(&mut self, b: &Batch, rng: &mut impl Rng) -> anyhow::Result<UpdateOutcome> {
        let (h, n, ds, da) = (b.horizon, b.batch, self.obs_dim, self.act_dim);
        let c = self.training.clone();
        let rho = c.rho;
        let obs: Vec<Mat<f32>> = (0..=h).map(|t| Mat::from_fn(n, ds, |i, d| b.obs[(t * n + i) * ds + d])).collect();
        let act: Vec<Mat<f32>> = (0..h).map(|t| Mat::from_fn(n, da, |i, k| b.actions[(t * n + i) * da + k])).collect();
        let rho_t: Vec<f32> = (0..=h).map(|t| rho.powi(t as i32)).collect();

        // TD targets from the true next observations, batched over the horizon, no gradient.
        let next = vstack(&obs[1..].iter().collect::<Vec<_>>());
        let (_, next_a, _) = self.noisy_policy(&next, rng);
        let next_sa = state_action(next.as_ref(), next_a.as_ref());
        let (t1, t2) = rayon::join(|| self.q1_target.forward(next_sa.clone()).y, || self.q2_target.forward(next_sa.clone()).y);
        let target: Vec<f32> = (0..h * n).map(|r| b.rewards[r] + b.continues[r] * self.discount * t1[(r, 0)].min(t2[(r, 0)])).collect();

        // Latent rollout z_{t+1} = M(z_t, a_t) from z_0 = s_0, not teacher-forced.
        let mut zs = vec![obs[0].clone()];
        let mut dyn_tapes = Vec::with_capacity(h);
        let mut consistency = vec![0.0f32; n];
        for t in 0..h {
            let tape = self.dynamics.net.forward(state_action(zs[t].as_ref(), act[t].as_ref()));
            for d in 0..ds {
                let (zc, oc) = (tape.y.col_as_slice(d), obs[t + 1].col_as_slice(d));
                for i in 0..n {
                    let e = zc[i] - oc[i];
                    consistency[i] += rho_t[t] * e * e / ds as f32;
                }
            }
            zs.push(tape.y.clone());
            dyn_tapes.push(tape);
        }
        let sa = vstack(&(0..h).map(|t| state_action(zs[t].as_ref(), act[t].as_ref())).collect::<Vec<_>>().iter().collect::<Vec<_>>());
        let (r_tape, (q1_tape, q2_tape)) =
            rayon::join(|| self.reward.net.forward(sa.clone()), || rayon::join(|| self.q1.net.forward(sa.clone()), || self.q2.net.forward(sa.clone())));
        let mut reward_loss = vec![0.0f32; n];
        let mut value_loss = vec![0.0f32; n];
        let mut priorities = vec![0.0f32; n];
        for t in 0..h {
            for i in 0..n {
                let r = t * n + i;
                let er = r_tape.y[(r, 0)] - b.rewards[r];
                let (e1, e2) = (q1_tape.y[(r, 0)] - target[r], q2_tape.y[(r, 0)] - target[r]);
                reward_loss[i] += rho_t[t] * er * er;
                value_loss[i] += rho_t[t] * (e1 * e1 + e2 * e2);
                priorities[i] += rho_t[t] * (e1.abs() + e2.abs());
            }
        }
        // total = (1/H)·mean_b w_b·(c3·clamp(cons) + c1·clamp(rew) + c2·clamp(val)).
        let scale = 1.0 / (h as f32 * n as f32);
        let gate = |v: f32, coef: f32, w: f32| if v < LOSS_CLAMP { coef * w * scale } else { 0.0 };
        let g_cons: Vec<f32> = (0..n).map(|i| gate(consistency[i], c.consistency_coef, b.weights[i])).collect();
        let g_rew: Vec<f32> = (0..n).map(|i| gate(reward_loss[i], c.reward_coef, b.weights[i])).collect();
        let g_val: Vec<f32> = (0..n).map(|i| gate(value_loss[i], c.value_coef, b.weights[i])).collect();

        let d_r = Mat::from_fn(h * n, 1, |r, _| g_rew[r % n] * rho_t[r / n] * 2.0 * (r_tape.y[(r, 0)] - b.rewards[r]));
        let d_q1 = Mat::from_fn(h * n, 1, |r, _| g_val[r % n] * rho_t[r / n] * 2.0 * (q1_tape.y[(r, 0)] - target[r]));
        let d_q2 = Mat::from_fn(h * n, 1, |r, _| g_val[r % n] * rho_t[r / n] * 2.0 * (q2_tape.y[(r, 0)] - target[r]));
        let (mut g_r, mut g_q1, mut g_q2) = (self.reward.net.zero_grads(), self.q1.net.zero_grads(), self.q2.net.zero_grads());
        let (dx_r, (dx_q1, dx_q2)) = rayon::join(
            || self.reward.net.backward(&r_tape, d_r, Some(&mut g_r), true).expect("input gradient"),
            || {
                rayon::join(
                    || self.q1.net.backward(&q1_tape, d_q1, Some(&mut g_q1), true).expect("input gradient"),
                    || self.q2.net.backward(&q2_tape, d_q2, Some(&mut g_q2), true).expect("input gradient"),
                )
            },
        );
        // Gradient reaching z_t (t ≥ 1) through the reward and value heads.
        let dz_heads = |t: usize| Mat::from_fn(n, ds, |i, d| dx_r[(t * n + i, d)] + dx_q1[(t * n + i, d)] + dx_q2[(t * n + i, d)]);

        // Backpropagation through time of the dynamics.
        let mut g_dyn = self.dynamics.net.zero_grads();
        let mut dz_next_from_dyn: Option<Mat<f32>> = None;
        for t in (0..h).rev() {
            // dL/dz_{t+1}: consistency at t, plus heads and dynamics at t+1 when t+1 < H.
            let mut dz = Mat::from_fn(n, ds, |i, d| g_cons[i] * rho_t[t] * 2.0 / ds as f32 * (zs[t + 1][(i, d)] - obs[t + 1][(i, d)]));
            if t + 1 < h {
                dz += dz_heads(t + 1);
                if let Some(g) = &dz_next_from_dyn {
                    dz += g;
                }
            }
            let dx = self.dynamics.net.backward(&dyn_tapes[t], dz, Some(&mut g_dyn), t > 0);
            dz_next_from_dyn = dx.map(|dx| dx.as_ref().subcols(0, ds).to_owned());
        }
        let clip = c.grad_clip_norm;
        self.dynamics.step(g_dyn, clip);
        self.reward.step(g_r, clip);
        self.q1.step(g_q1, clip);
        self.q2.step(g_q2, clip);

        // Policy: maximise the (updated, frozen) twin-Q minimum along the detached rollout.
        let z_all = vstack(&zs.iter().collect::<Vec<_>>());
        let rows = z_all.nrows();
        let (pi_tape, a, pass) = self.noisy_policy(&z_all, rng);
        let za = state_action(z_all.as_ref(), a.as_ref());
        let (p1, p2) = rayon::join(|| self.q1.net.forward(za.clone()), || self.q2.net.forward(za.clone()));
        let mut policy_loss = 0.0f32;
        let mut d1 = Mat::zeros(rows, 1);
        let mut d2 = Mat::zeros(rows, 1);
        for r in 0..rows {
            let w = rho_t[r / n] / n as f32;
            let (v1, v2) = (p1.y[(r, 0)], p2.y[(r, 0)]);
            policy_loss -= w * v1.min(v2);
            if v1 <= v2 {
                d1[(r, 0)] = -w;
            } else {
                d2[(r, 0)] = -w;
            }
        }
        let (dx1, dx2) = rayon::join(
            || self.q1.net.backward(&p1, d1, None, true).expect("input gradient"),
            || self.q2.net.backward(&p2, d2, None, true).expect("input gradient"),
        );
        let d_a = Mat::from_fn(rows, da, |r, k| (dx1[(r, ds + k)] + dx2[(r, ds + k)]) * pass[(r, k)]);
        let mut g_pi = self.policy.net.zero_grads();
        self.policy.net.backward(&pi_tape, d_a, Some(&mut g_pi), false);
        self.policy.step(g_pi, clip);

        self.q1_target.p.polyak_from(&self.q1.net.p, c.tau);
        self.q2_target.p.polyak_from(&self.q2.net.p, c.tau);

        let mean = |v: &[f32]| v.iter().sum::<f32>() / v.len() as f32;
        let losses = Losses { reward: mean(&reward_loss), value: mean(&value_loss), dynamics: mean(&consistency), policy: policy_loss };
        Ok(UpdateOutcome { losses, priorities })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;

    fn batch(h: usize, n: usize, ds: usize, da: usize, rng: &mut impl Rng) -> Batch {
        // A linear system s' = 0.9 s + 0.1 a, r = -|s|²: learnable in a few hundred steps.
        let mut obs = vec![0.0f32; (h + 1) * n * ds];
        let mut actions = vec![0.0f32; h * n * da];
        let mut rewards = vec![0.0f32; h * n];
        for b in 0..n {
            for d in 0..ds {
                obs[b * ds + d] = rng.random_range(-1.0..1.0);
            }
            for t in 0..h {
                for k in 0..da {
                    actions[(t * n + b) * da + k] = rng.random_range(-1.0..1.0);
                }
                let mut r = 0.0;
                for d in 0..ds {
                    let s = obs[(t * n + b) * ds + d];
                    r -= s * s;
                    obs[((t + 1) * n + b) * ds + d] = 0.9 * s + 0.1 * actions[(t * n + b) * da + d % da];
                }
                rewards[t * n + b] = r;
            }
        }
        Batch { horizon: h, batch: n, obs, actions, rewards, continues: vec![1.0; h * n], weights: vec![1.0; n] }
    }

    #[test]
    fn updates_reduce_the_model_losses() {
        let mut rng = rand_pcg::Pcg64::seed_from_u64(7);
        let mut cfg = AgentConfig::default();
        cfg.model.hidden_dim = 32;
        let (ds, da) = (3, 1);
        let mut wm = WorldModel::new(ds, da, &cfg, &mut rng).unwrap();
        let first = wm.update(&batch(5, 64, ds, da, &mut rng), &mut rng).unwrap().losses;
        let mut last = first;
        for _ in 0..300 {
            last = wm.update(&batch(5, 64, ds, da, &mut rng), &mut rng).unwrap().losses;
        }
        assert!(last.is_finite());
        assert!(last.dynamics < 0.2 * first.dynamics, "dynamics {first:?} -> {last:?}");
        assert!(last.reward < 0.2 * first.reward, "reward {first:?} -> {last:?}");
        assert!(wm.snapshot(1, 301).unwrap().is_finite());
    }

    #[test]
    fn exported_state_continues_training_exactly() {
        let mut rng = rand_pcg::Pcg64::seed_from_u64(11);
        let mut cfg = AgentConfig::default();
        cfg.model.hidden_dim = 16;
        let (ds, da) = (3, 2);
        let mut a = WorldModel::new(ds, da, &cfg, &mut rng).unwrap();
        for _ in 0..5 {
            a.update(&batch(3, 8, ds, da, &mut rng), &mut rng).unwrap();
        }
        let state = a.export_state();
        let names: Vec<&str> = state.tensors.iter().map(|t| t.name.as_str()).collect();
        for n in ["dynamics.0.weight", "q1.ln.weight", "optim.policy.exp_avg_sq.2.bias", "q2_target.1.weight"] {
            assert!(names.contains(&n), "{n} not in {names:?}");
        }
        let w = state.tensors.iter().find(|t| t.name == "dynamics.0.weight").unwrap();
        assert_eq!(w.shape, vec![16, ds + da], "PyTorch layout: out x in");
        // A model built from another seed, given the state, continues identically.
        let mut b = WorldModel::new(ds, da, &cfg, &mut rand_pcg::Pcg64::seed_from_u64(99)).unwrap();
        b.import_state(&state).unwrap();
        assert_eq!(b.export_state(), state);
        let next = batch(3, 8, ds, da, &mut rng);
        let (mut ra, mut rb) = (rand_pcg::Pcg64::seed_from_u64(5), rand_pcg::Pcg64::seed_from_u64(5));
        let (la, lb) = (a.update(&next, &mut ra).unwrap().losses, b.update(&next, &mut rb).unwrap().losses);
        assert_eq!(la, lb);
        assert_eq!(a.export_state(), b.export_state());
        // A wrong shape or a missing tensor is refused and changes nothing.
        let mut wrong = state.clone();
        wrong.tensors.retain(|t| t.name != "q1_target.2.bias");
        let before = b.export_state();
        assert!(b.import_state(&wrong).unwrap_err().contains("q1_target.2.bias"));
        let other = WorldModel::new(ds + 1, da, &cfg, &mut rng).unwrap().export_state();
        assert!(b.import_state(&other).unwrap_err().contains("shape"));
        assert_eq!(b.export_state(), before);
    }
}
