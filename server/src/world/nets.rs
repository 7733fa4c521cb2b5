//! candle networks and the TD-MPC update.

use candle_core::{backprop::GradStore, DType, Device, Tensor, Var, D};
use candle_nn::{AdamW, Optimizer, ParamsAdamW};
use rand::Rng;
use rand_distr::StandardNormal;

use super::infer::{DenseLayer, InferenceMlp, Post};
use super::Snapshot;
use crate::config::{AgentConfig, TrainingConfig};

type Result<T> = candle_core::Result<T>;

/// Noise on policy actions inside the losses: N(0, 0.05²) clipped to ±0.3, as TD-MPC.
const POLICY_NOISE_CLIP: f32 = 0.3;
/// Per-sample loss terms are clamped here before weighting (the reference's 1e4).
const LOSS_CLAMP: f64 = 1e4;

struct Linear {
    weight: Var,
    bias: Var,
}

impl Linear {
    fn new(in_dim: usize, out_dim: usize, zero: bool, rng: &mut impl Rng) -> Result<Self> {
        let w = if zero { vec![0.0f32; out_dim * in_dim] } else { orthogonal(out_dim, in_dim, rng) };
        Ok(Self {
            weight: Var::from_tensor(&Tensor::from_vec(w, (out_dim, in_dim), &Device::Cpu)?)?,
            bias: Var::zeros(out_dim, DType::F32, &Device::Cpu)?,
        })
    }

    fn forward(&self, x: &Tensor, detach: bool) -> Result<Tensor> {
        let (w, b) = if detach {
            (self.weight.as_tensor().detach(), self.bias.as_tensor().detach())
        } else {
            (self.weight.as_tensor().clone(), self.bias.as_tensor().clone())
        };
        x.matmul(&w.t()?)?.broadcast_add(&b)
    }
}

/// A row-orthonormal (or column-orthonormal) `rows × cols` matrix, as torch's `orthogonal_`.
///
/// Modified Gram–Schmidt on Gaussian columns: the layers are at most a few hundred wide, so a
/// dense QR from a linear-algebra crate would buy nothing here.
fn orthogonal(rows: usize, cols: usize, rng: &mut impl Rng) -> Vec<f32> {
    let (tall, short) = (rows.max(cols), rows.min(cols));
    let mut q: Vec<Vec<f64>> = (0..short).map(|_| (0..tall).map(|_| rng.sample::<f64, _>(StandardNormal)).collect()).collect();
    for j in 0..short {
        for k in 0..j {
            let dot: f64 = (0..tall).map(|i| q[j][i] * q[k][i]).sum();
            for i in 0..tall {
                q[j][i] -= dot * q[k][i];
            }
        }
        let norm = q[j].iter().map(|v| v * v).sum::<f64>().sqrt().max(1e-12);
        q[j].iter_mut().for_each(|v| *v /= norm);
    }
    let mut out = vec![0.0f32; rows * cols];
    for r in 0..rows {
        for c in 0..cols {
            out[r * cols + c] = if rows >= cols { q[c][r] } else { q[r][c] } as f32;
        }
    }
    out
}

#[derive(Clone, Copy, PartialEq)]
enum Kind {
    /// Linear-ELU-Linear-ELU-Linear.
    Mlp,
    /// Linear-LayerNorm-Tanh-Linear-ELU-Linear (last layer zero-initialised).
    Q,
    /// Linear-ELU-Linear-ELU-Linear-Tanh: actions in [-1, 1].
    Policy,
}

struct Net {
    kind: Kind,
    layers: Vec<Linear>,
    /// LayerNorm affine parameters of a Q network.
    norm: Option<(Var, Var)>,
}

impl Net {
    fn new(kind: Kind, in_dim: usize, hidden: usize, out_dim: usize, rng: &mut impl Rng) -> Result<Self> {
        let layers = vec![
            Linear::new(in_dim, hidden, false, rng)?,
            Linear::new(hidden, hidden, false, rng)?,
            Linear::new(hidden, out_dim, kind == Kind::Q, rng)?,
        ];
        let norm = if kind == Kind::Q {
            Some((Var::ones(hidden, DType::F32, &Device::Cpu)?, Var::zeros(hidden, DType::F32, &Device::Cpu)?))
        } else {
            None
        };
        Ok(Self { kind, layers, norm })
    }

    fn vars(&self) -> Vec<Var> {
        let mut v: Vec<Var> = self.layers.iter().flat_map(|l| [l.weight.clone(), l.bias.clone()]).collect();
        if let Some((g, b)) = &self.norm {
            v.push(g.clone());
            v.push(b.clone());
        }
        v
    }

    fn forward(&self, x: &Tensor, detach: bool) -> Result<Tensor> {
        let h = self.layers[0].forward(x, detach)?;
        let h = match (&self.kind, &self.norm) {
            (Kind::Q, Some((g, b))) => {
                // Written out with differentiable ops: candle_nn's fused LayerNorm passes no
                // gradient (DESIGN.md).
                let (g, b) = if detach { (g.as_tensor().detach(), b.as_tensor().detach()) } else { (g.as_tensor().clone(), b.as_tensor().clone()) };
                let mean = h.mean_keepdim(D::Minus1)?;
                let centred = h.broadcast_sub(&mean)?;
                let var = centred.sqr()?.mean_keepdim(D::Minus1)?;
                let normed = centred.broadcast_div(&(var + 1e-5)?.sqrt()?)?;
                normed.broadcast_mul(&g)?.broadcast_add(&b)?.tanh()?
            }
            _ => h.elu(1.0)?,
        };
        let h = self.layers[1].forward(&h, detach)?.elu(1.0)?;
        let out = self.layers[2].forward(&h, detach)?;
        if self.kind == Kind::Policy {
            out.tanh()
        } else {
            Ok(out)
        }
    }

    fn to_inference(&self) -> Result<InferenceMlp> {
        let mut layers = Vec::with_capacity(3);
        for (i, l) in self.layers.iter().enumerate() {
            let (out_dim, in_dim) = l.weight.as_tensor().dims2()?;
            let w = l.weight.as_tensor().flatten_all()?.to_vec1::<f32>()?;
            let b = l.bias.as_tensor().to_vec1::<f32>()?;
            let post = match (i, self.kind) {
                (0, Kind::Q) => {
                    let (g, be) = self.norm.as_ref().expect("Q nets have a norm");
                    Post::LayerNormTanh { gamma: g.as_tensor().to_vec1()?, beta: be.as_tensor().to_vec1()? }
                }
                (0, _) | (1, _) => Post::Elu,
                (_, Kind::Policy) => Post::Tanh,
                _ => Post::Identity,
            };
            layers.push(DenseLayer::from_row_major(&w, out_dim, in_dim, b, post));
        }
        Ok(InferenceMlp { layers })
    }

    /// `self ← (1 − tau)·self + tau·source`.
    fn polyak_from(&self, source: &Net, tau: f64) -> Result<()> {
        for (t, s) in self.vars().iter().zip(source.vars()) {
            t.set(&((t.as_tensor() * (1.0 - tau))? + (s.as_tensor() * tau)?)?)?;
        }
        Ok(())
    }
}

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

pub struct WorldModel {
    obs_dim: usize,
    act_dim: usize,
    training: TrainingConfig,
    discount: f32,
    policy_noise_std: f32,
    dynamics: Net,
    reward: Net,
    q1: Net,
    q2: Net,
    q1_target: Net,
    q2_target: Net,
    policy: Net,
    model_opt: AdamW,
    policy_opt: AdamW,
}

impl WorldModel {
    pub fn new(obs_dim: usize, act_dim: usize, cfg: &AgentConfig, rng: &mut impl Rng) -> Result<Self> {
        let h = cfg.model.hidden_dim as usize;
        let sa = obs_dim + act_dim;
        let dynamics = Net::new(Kind::Mlp, sa, h, obs_dim, rng)?;
        let reward = Net::new(Kind::Mlp, sa, h, 1, rng)?;
        let q1 = Net::new(Kind::Q, sa, h, 1, rng)?;
        let q2 = Net::new(Kind::Q, sa, h, 1, rng)?;
        let q1_target = Net::new(Kind::Q, sa, h, 1, rng)?;
        let q2_target = Net::new(Kind::Q, sa, h, 1, rng)?;
        q1_target.polyak_from(&q1, 1.0)?;
        q2_target.polyak_from(&q2, 1.0)?;
        let policy = Net::new(Kind::Policy, obs_dim, h, act_dim, rng)?;
        let adam = ParamsAdamW { lr: cfg.training.learning_rate as f64, weight_decay: 0.0, ..Default::default() };
        let model_vars: Vec<Var> = [&dynamics, &reward, &q1, &q2].iter().flat_map(|n| n.vars()).collect();
        let model_opt = AdamW::new(model_vars, adam.clone())?;
        let policy_opt = AdamW::new(policy.vars(), adam)?;
        Ok(Self {
            obs_dim,
            act_dim,
            training: cfg.training.clone(),
            discount: cfg.planner.discount,
            policy_noise_std: cfg.planner.min_std,
            dynamics,
            reward,
            q1,
            q2,
            q1_target,
            q2_target,
            policy,
            model_opt,
            policy_opt,
        })
    }

    /// Copies the current weights into an immutable snapshot for the planner.
    pub fn snapshot(&self, version: u64, updates: u64) -> Result<Snapshot> {
        Ok(Snapshot {
            version,
            updates,
            obs_dim: self.obs_dim,
            act_dim: self.act_dim,
            dynamics: self.dynamics.to_inference()?,
            reward: self.reward.to_inference()?,
            q1: self.q1.to_inference()?,
            q2: self.q2.to_inference()?,
            policy: self.policy.to_inference()?,
        })
    }

    fn noisy_policy(&self, z: &Tensor, detach: bool, rng: &mut impl Rng) -> Result<Tensor> {
        let mu = self.policy.forward(z, detach)?;
        let n = mu.elem_count();
        let noise: Vec<f32> = (0..n)
            .map(|_| (rng.sample::<f32, _>(StandardNormal) * self.policy_noise_std).clamp(-POLICY_NOISE_CLIP, POLICY_NOISE_CLIP))
            .collect();
        let noise = Tensor::from_vec(noise, mu.shape(), &Device::Cpu)?;
        (mu + noise)?.clamp(-1.0f32, 1.0f32)
    }

    /// One TD-MPC gradient step on the world model, one on the policy, one Polyak step of the
    /// target Qs (report §3.1; the reference's latent-rollout losses).
    pub fn update(&mut self, b: &Batch, rng: &mut impl Rng) -> Result<UpdateOutcome> {
        let (h, n, ds, da) = (b.horizon, b.batch, self.obs_dim, self.act_dim);
        let dev = Device::Cpu;
        let obs = Tensor::from_slice(&b.obs, (h + 1, n, ds), &dev)?;
        let act = Tensor::from_slice(&b.actions, (h, n, da), &dev)?;
        let rew = Tensor::from_slice(&b.rewards, (h * n, 1), &dev)?;
        let cont = Tensor::from_slice(&b.continues, (h * n, 1), &dev)?;
        let weights = Tensor::from_slice(&b.weights, (n, 1), &dev)?;
        let rho = self.training.rho as f64;
        let rho_w: Vec<f32> = (0..h).flat_map(|t| std::iter::repeat(rho.powi(t as i32) as f32).take(n)).collect();
        let rho_w = Tensor::from_vec(rho_w, (h * n, 1), &dev)?;

        // TD targets from the true next observations, batched over the horizon, no gradient.
        let next = obs.narrow(0, 1, h)?.reshape((h * n, ds))?;
        let next_a = self.noisy_policy(&next, true, rng)?;
        let next_sa = Tensor::cat(&[&next, &next_a], 1)?;
        let q_next = self.q1_target.forward(&next_sa, true)?.minimum(&self.q2_target.forward(&next_sa, true)?)?;
        let td_target = (&rew + (cont * (q_next * self.discount as f64)?)?)?.detach();

        // Latent rollout: z_{t+1} = M(z_t, a_t) from z_0 = s_0 (not teacher-forced).
        let mut z = obs.get(0)?;
        let mut zs = vec![z.clone()];
        let mut consistency = Tensor::zeros((n, 1), DType::F32, &dev)?;
        for t in 0..h {
            let sa = Tensor::cat(&[&z, &act.get(t)?], 1)?;
            z = self.dynamics.forward(&sa, false)?;
            let err = (&z - obs.get(t + 1)?)?.sqr()?.mean_keepdim(1)?;
            consistency = (consistency + (err * rho.powi(t as i32))?)?;
            zs.push(z.clone());
        }
        let z_in = Tensor::cat(&zs[..h], 0)?;
        let sa = Tensor::cat(&[&z_in, &act.reshape((h * n, da))?], 1)?;
        let r_hat = self.reward.forward(&sa, false)?;
        let q1 = self.q1.forward(&sa, false)?;
        let q2 = self.q2.forward(&sa, false)?;
        let sum_over_horizon = |x: Tensor| -> Result<Tensor> { x.reshape((h, n, 1))?.sum(0) };
        let reward_loss = sum_over_horizon(((&r_hat - &rew)?.sqr()? * &rho_w)?)?;
        let d1 = (&q1 - &td_target)?;
        let d2 = (&q2 - &td_target)?;
        let value_loss = sum_over_horizon(((d1.sqr()? + d2.sqr()?)? * &rho_w)?)?;
        let priority = sum_over_horizon(((d1.abs()? + d2.abs()?)? * &rho_w)?)?;
        let c = &self.training;
        let per_sample = ((consistency.clamp(0.0, LOSS_CLAMP)? * c.consistency_coef as f64)?
            + (reward_loss.clamp(0.0, LOSS_CLAMP)? * c.reward_coef as f64)?
            + (value_loss.clamp(0.0, LOSS_CLAMP)? * c.value_coef as f64)?)?;
        // The reference scales the gradient by 1/horizon.
        let total = ((per_sample * &weights)?.mean_all()? / h as f64)?;
        let mut grads = total.backward()?;
        let clip = c.grad_clip_norm as f64;
        for net in [&self.dynamics, &self.reward, &self.q1, &self.q2] {
            clip_grad_norm(&mut grads, &net.vars(), clip)?;
        }
        self.model_opt.step(&grads)?;

        // Policy: maximise the (updated, frozen) twin-Q minimum along the detached rollout.
        let z_all = Tensor::cat(&zs, 0)?.detach();
        let a = self.noisy_policy(&z_all, false, rng)?;
        let za = Tensor::cat(&[&z_all, &a], 1)?;
        let q = self.q1.forward(&za, true)?.minimum(&self.q2.forward(&za, true)?)?;
        let rho_pi: Vec<f32> = (0..=h).flat_map(|t| std::iter::repeat(rho.powi(t as i32) as f32 / n as f32).take(n)).collect();
        let policy_loss = (q * Tensor::from_vec(rho_pi, ((h + 1) * n, 1), &dev)?)?.sum_all()?.neg()?;
        let mut pgrads = policy_loss.backward()?;
        clip_grad_norm(&mut pgrads, &self.policy.vars(), clip)?;
        self.policy_opt.step(&pgrads)?;

        let tau = c.tau as f64;
        self.q1_target.polyak_from(&self.q1, tau)?;
        self.q2_target.polyak_from(&self.q2, tau)?;

        let mean = |x: &Tensor| -> Result<f32> { x.mean_all()?.to_scalar::<f32>() };
        let losses = Losses {
            reward: mean(&reward_loss)?,
            value: mean(&value_loss)?,
            dynamics: mean(&consistency)?,
            policy: policy_loss.to_scalar::<f32>()?,
        };
        let priorities = priority.flatten_all()?.to_vec1::<f32>()?;
        Ok(UpdateOutcome { losses, priorities })
    }
}

/// Scales the gradients of `vars` so that their joint L2 norm is at most `max_norm`
/// (torch's `clip_grad_norm_`; candle's optimisers have none).
fn clip_grad_norm(grads: &mut GradStore, vars: &[Var], max_norm: f64) -> Result<()> {
    let mut sq = 0.0f64;
    for v in vars {
        if let Some(g) = grads.get(v.as_tensor()) {
            sq += g.sqr()?.sum_all()?.to_scalar::<f32>()? as f64;
        }
    }
    let norm = sq.sqrt();
    if norm > max_norm {
        let scale = max_norm / (norm + 1e-6);
        for v in vars {
            if let Some(g) = grads.remove(v.as_tensor()) {
                grads.insert(v.as_tensor(), (g * scale)?);
            }
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use faer::Mat;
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
    fn updates_reduce_the_model_losses_and_snapshots_match_candle() {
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

        // The faer forward pass over the snapshot equals candle's forward pass.
        let snap = wm.snapshot(1, 301).unwrap();
        let x: Vec<f32> = (0..10 * (ds + da)).map(|i| ((i as f32) * 0.3).sin()).collect();
        let xt = Tensor::from_slice(&x, (10, ds + da), &Device::Cpu).unwrap();
        let xm = Mat::from_fn(10, ds + da, |r, c| x[r * (ds + da) + c]);
        for (net, inf) in [(&wm.dynamics, &snap.dynamics), (&wm.q1, &snap.q1)] {
            let want = net.forward(&xt, true).unwrap().to_vec2::<f32>().unwrap();
            let got = inf.forward(xm.as_ref(), &mut Default::default());
            for r in 0..10 {
                for c in 0..want[0].len() {
                    assert!((got[(r, c)] - want[r][c]).abs() < 1e-4, "{} vs {}", got[(r, c)], want[r][c]);
                }
            }
        }
    }

    #[test]
    fn orthogonal_init_is_orthonormal() {
        let mut rng = rand_pcg::Pcg64::seed_from_u64(1);
        let (r, c) = (6, 4);
        let w = orthogonal(r, c, &mut rng);
        for i in 0..c {
            for j in 0..c {
                let dot: f32 = (0..r).map(|k| w[k * c + i] * w[k * c + j]).sum();
                assert!((dot - if i == j { 1.0 } else { 0.0 }).abs() < 1e-5);
            }
        }
    }
}
