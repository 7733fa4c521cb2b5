//! The TD-MPC networks and their update (report §3.1, the reference's latent-rollout losses).

use faer::Mat;
use rand::Rng;
use rand_distr::StandardNormal;

use super::infer::state_action_into;
use super::mlp::{clip_grad_norm, shape, Adam, Kind, NamedTensor, Net, Params, Product, Tape};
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

impl Batch {
    /// `batch` sequences of `horizon` steps with every observation, action and reward drawn
    /// from U(-1, 1) (in that order), no terminations, unit weights: an update's cost and its
    /// reproducibility do not depend on the data being a real task's, so the benches and the
    /// bit check of the update use this.
    pub fn uniform(horizon: usize, batch: usize, obs_dim: usize, act_dim: usize, rng: &mut impl Rng) -> Batch {
        let (h, n) = (horizon, batch);
        let mut r = |len: usize| (0..len).map(|_| rng.random_range(-1.0f32..1.0)).collect::<Vec<f32>>();
        let (obs, actions, rewards) = (r((h + 1) * n * obs_dim), r(h * n * act_dim), r(h * n));
        Batch { horizon, batch, obs, actions, rewards, continues: vec![1.0; h * n], weights: vec![1.0; n] }
    }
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
    /// The gradient of the update in progress (zeroed at its start).
    grads: Params,
}

impl Trained {
    fn new(net: Net, lr: f32) -> Self {
        let opt = Adam::new(&net, lr);
        let grads = net.zero_grads();
        Self { net, opt, grads }
    }

    fn step(&mut self, clip: f32) {
        clip_grad_norm(&mut self.grads, clip);
        self.opt.step(&mut self.net, &self.grads);
    }
}

/// The buffers of one update, kept from one update to the next so that a step allocates
/// nothing once its shapes are known ([`Tape`]).
struct UpdateWork {
    /// `[t]`: observation t of every sequence (`batch × obs`), and action t.
    obs: Vec<Mat<f32>>,
    act: Vec<Mat<f32>>,
    target: TargetWork,
    /// `[t]`: the dynamics at step t of the latent rollout; its output is z_{t+1}.
    dyn_tapes: Vec<Tape>,
    /// Reward, Q1, Q2 over every step's (z_t, a_t); their output and input gradients.
    heads: [Tape; 3],
    dx_heads: [Mat<f32>; 3],
    /// The dynamics' input gradient at step t + 1.
    dx_dyn: Mat<f32>,
    /// The policy step: π over every z_t, its noisy actions and clamp mask, the twin Qs there.
    pi: Tape,
    pi_a: Mat<f32>,
    pi_pass: Mat<f32>,
    pi_q: [Tape; 2],
    pi_dx: [Mat<f32>; 2],
}

/// The TD targets' buffers: the policy at every next observation, its noisy actions and clamp
/// mask, the target Qs there.
struct TargetWork {
    pi: Tape,
    a: Mat<f32>,
    pass: Mat<f32>,
    q: [Tape; 2],
}

impl Default for TargetWork {
    fn default() -> Self {
        Self { pi: Tape::default(), a: Mat::zeros(0, 0), pass: Mat::zeros(0, 0), q: Default::default() }
    }
}

impl Default for UpdateWork {
    fn default() -> Self {
        let e = || Mat::zeros(0, 0);
        Self {
            obs: Vec::new(),
            act: Vec::new(),
            target: TargetWork::default(),
            dyn_tapes: Vec::new(),
            heads: Default::default(),
            dx_heads: [e(), e(), e()],
            dx_dyn: e(),
            pi: Tape::default(),
            pi_a: e(),
            pi_pass: e(),
            pi_q: Default::default(),
            pi_dx: [e(), e()],
        }
    }
}

/// π(z) plus clipped Gaussian noise, clamped to [-1, 1], for the rows of `tape`'s input,
/// into `a`; `pass` gets the clamp's pass-through mask (1 where the gradient flows).
fn noisy_policy(policy: &Net, noise_std: f32, tape: &mut Tape, a: &mut Mat<f32>, pass: &mut Mat<f32>, rng: &mut impl Rng) {
    policy.forward(tape);
    shape(a, tape.y.nrows(), tape.y.ncols());
    a.copy_from(&tape.y);
    shape(pass, a.nrows(), a.ncols());
    for j in 0..a.ncols() {
        for (i, v) in a.col_as_slice_mut(j).iter_mut().enumerate() {
            let noise = (rng.sample::<f32, _>(StandardNormal) * noise_std).clamp(-POLICY_NOISE_CLIP, POLICY_NOISE_CLIP);
            let raw = *v + noise;
            *v = raw.clamp(-1.0, 1.0);
            pass[(i, j)] = if (-1.0..=1.0).contains(&raw) { 1.0 } else { 0.0 };
        }
    }
}

/// Fills the `rows × cols` matrix `m` from row-major `data`.
fn fill_rows(m: &mut Mat<f32>, data: &[f32]) {
    let cols = m.ncols();
    for j in 0..cols {
        for (i, v) in m.col_as_slice_mut(j).iter_mut().enumerate() {
            *v = data[i * cols + j];
        }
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
    work: UpdateWork,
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
            work: UpdateWork::default(),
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
        let run = |net: &Net| {
            let mut tape = Tape::default();
            tape.set_input(x.as_ref());
            net.forward(&mut tape);
            tape.y
        };
        (run(&self.dynamics.net), run(&self.reward.net))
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

    /// The TD targets r + γ·c·min(Q1', Q2')(s', π(s') + ε) from the true next observations,
    /// batched over the horizon, no gradient.
    fn td_targets(&self, b: &Batch, w: &mut TargetWork, rng: &mut (impl Rng + Send)) -> Vec<f32> {
        let (hn, ds, da) = (b.horizon * b.batch, self.obs_dim, self.act_dim);
        fill_rows(w.pi.input(hn, ds), &b.obs[b.batch * ds..]);
        noisy_policy(&self.policy.net, self.policy_noise_std, &mut w.pi, &mut w.a, &mut w.pass, rng);
        state_action_into(w.pi.x().as_ref(), w.a.as_ref(), w.q[0].input(hn, ds + da));
        let [tq1, tq2] = &mut w.q;
        tq2.set_input(tq1.x().as_ref());
        rayon::join(|| self.q1_target.forward(tq1), || self.q2_target.forward(tq2));
        let (t1, t2) = (&w.q[0].y, &w.q[1].y);
        (0..hn).map(|r| b.rewards[r] + b.continues[r] * self.discount * t1[(r, 0)].min(t2[(r, 0)])).collect()
    }

    /// The products of one [`Self::update`] on `batch` sequences of `horizon` steps, in its
    /// order (for its floor, [`super::mlp::run_products`]).
    pub fn update_products(&self, horizon: usize, batch: usize) -> Vec<Product> {
        let (h, n) = (horizon, batch);
        let mut v = Vec::new();
        let fwd = |net: &Net, rows| net.products(rows, false, false, false);
        v.extend(fwd(&self.policy.net, h * n));
        v.extend(fwd(&self.q1_target, h * n));
        v.extend(fwd(&self.q2_target, h * n));
        for _ in 0..h {
            v.extend(fwd(&self.dynamics.net, n));
        }
        for net in [&self.reward.net, &self.q1.net, &self.q2.net] {
            v.extend(fwd(net, h * n));
        }
        for net in [&self.reward.net, &self.q1.net, &self.q2.net] {
            v.extend(net.products(h * n, true, true, true).split_off(3));
        }
        for t in (0..h).rev() {
            v.extend(self.dynamics.net.products(n, true, true, t > 0).split_off(3));
        }
        let rows = (h + 1) * n;
        v.extend(fwd(&self.policy.net, rows));
        for net in [&self.q1.net, &self.q2.net] {
            v.extend(fwd(net, rows));
        }
        for net in [&self.q1.net, &self.q2.net] {
            v.extend(net.products(rows, true, false, true).split_off(3));
        }
        v.extend(self.policy.net.products(rows, true, true, false).split_off(3));
        v
    }

    /// One TD-MPC gradient step on the world model, one on the policy, one Polyak step of the
    /// target Qs. Its products run on every thread of the calling rayon pool.
    pub fn update(&mut self, b: &Batch, rng: &mut (impl Rng + Send)) -> anyhow::Result<UpdateOutcome> {
        let mut w = std::mem::take(&mut self.work);
        let outcome = self.update_with(b, rng, &mut w);
        self.work = w;
        Ok(outcome)
    }

    fn update_with(&mut self, b: &Batch, rng: &mut (impl Rng + Send), w: &mut UpdateWork) -> UpdateOutcome {
        let (h, n, ds, da) = (b.horizon, b.batch, self.obs_dim, self.act_dim);
        let c = self.training.clone();
        let rho = c.rho;
        w.obs.resize_with(h + 1, || Mat::zeros(0, 0));
        w.act.resize_with(h, || Mat::zeros(0, 0));
        w.dyn_tapes.resize_with(h, Default::default);
        for (t, o) in w.obs.iter_mut().enumerate() {
            shape(o, n, ds);
            fill_rows(o, &b.obs[t * n * ds..(t + 1) * n * ds]);
        }
        for (t, a) in w.act.iter_mut().enumerate() {
            shape(a, n, da);
            fill_rows(a, &b.actions[t * n * da..(t + 1) * n * da]);
        }
        let rho_t: Vec<f32> = (0..=h).map(|t| rho.powi(t as i32)).collect();
        {
            use rayon::prelude::*;
            self.trained_mut().into_par_iter().for_each(|t| t.grads.fill_zero());
        }

        // The TD targets and the latent rollout are independent of each other: they run side
        // by side, so that the rollout's short steps (n rows each) fill the cores' gaps.
        let mut consistency = vec![0.0f32; n];
        let (targets, rollout) = (&mut w.target, &mut w.dyn_tapes);
        let (obs, act) = (&w.obs, &w.act);
        let target = rayon::join(
            || self.td_targets(b, targets, rng),
            || {
                // Latent rollout z_{t+1} = M(z_t, a_t) from z_0 = s_0, not teacher-forced.
                for t in 0..h {
                    let (done, rest) = rollout.split_at_mut(t);
                    let z = if t == 0 { &obs[0] } else { &done[t - 1].y };
                    let tape = &mut rest[0];
                    state_action_into(z.as_ref(), act[t].as_ref(), tape.input(n, ds + da));
                    self.dynamics.net.forward(tape);
                    for d in 0..ds {
                        let (zc, oc) = (tape.y.col_as_slice(d), obs[t + 1].col_as_slice(d));
                        for i in 0..n {
                            let e = zc[i] - oc[i];
                            consistency[i] += rho_t[t] * e * e / ds as f32;
                        }
                    }
                }
            },
        )
        .0;
        // The heads see every step's (z_t, a_t): the dynamics' own inputs, stacked.
        let sa = w.heads[0].input(h * n, ds + da);
        for (t, tape) in w.dyn_tapes.iter().enumerate() {
            sa.as_mut().subrows_mut(t * n, n).copy_from(tape.x());
        }
        let [r_tape, q1_tape, q2_tape] = &mut w.heads;
        q1_tape.set_input(r_tape.x().as_ref());
        q2_tape.set_input(r_tape.x().as_ref());
        rayon::join(|| self.reward.net.forward(r_tape), || rayon::join(|| self.q1.net.forward(q1_tape), || self.q2.net.forward(q2_tape)));
        let (ry, q1y, q2y) = (&w.heads[0].y, &w.heads[1].y, &w.heads[2].y);
        let mut reward_loss = vec![0.0f32; n];
        let mut value_loss = vec![0.0f32; n];
        let mut priorities = vec![0.0f32; n];
        for t in 0..h {
            for i in 0..n {
                let r = t * n + i;
                let er = ry[(r, 0)] - b.rewards[r];
                let (e1, e2) = (q1y[(r, 0)] - target[r], q2y[(r, 0)] - target[r]);
                reward_loss[i] += rho_t[t] * er * er;
                value_loss[i] += rho_t[t] * (e1 * e1 + e2 * e2);
                priorities[i] += rho_t[t] * (e1.abs() + e2.abs());
            }
        }
        // total = (1/H)·mean_b w_b·(c3·clamp(cons) + c1·clamp(rew) + c2·clamp(val)), or with
        // summed losses (1/H)·mean_b w_b·(c1 + c2 + c3)·clamp(cons + rew + val + l1).
        let scale = 1.0 / (h as f32 * n as f32);
        let gate = |v: f32, coef: f32, w: f32| if v < LOSS_CLAMP { coef * w * scale } else { 0.0 };
        let (g_cons, g_rew, g_val, l1_weight): (Vec<f32>, Vec<f32>, Vec<f32>, f32) = if c.summed_losses {
            let coef = c.consistency_coef + c.reward_coef + c.value_coef;
            for i in 0..n {
                priorities[i] += consistency[i] + reward_loss[i] + value_loss[i];
            }
            let g: Vec<f32> = (0..n).map(|i| gate(priorities[i], coef, b.weights[i])).collect();
            (g.clone(), g.clone(), g, 1.0)
        } else {
            (
                (0..n).map(|i| gate(consistency[i], c.consistency_coef, b.weights[i])).collect(),
                (0..n).map(|i| gate(reward_loss[i], c.reward_coef, b.weights[i])).collect(),
                (0..n).map(|i| gate(value_loss[i], c.value_coef, b.weights[i])).collect(),
                0.0,
            )
        };

        // d/dy of rho^t·(e² + l1·|e|), e = y − goal; |e|'s gradient at 0 is 0, as torch's.
        let heads_grad = |tape: &mut Tape, gate: &[f32], goal: &[f32], l1: f32| {
            let (y, d) = tape.output_and_grad();
            for r in 0..h * n {
                let e = y[(r, 0)] - goal[r];
                let sign = if e > 0.0 {
                    1.0
                } else if e < 0.0 {
                    -1.0
                } else {
                    0.0
                };
                d[(r, 0)] = gate[r % n] * rho_t[r / n] * (2.0 * e + l1 * sign);
            }
        };
        let [r_tape, q1_tape, q2_tape] = &mut w.heads;
        heads_grad(r_tape, &g_rew, &b.rewards, 0.0);
        heads_grad(q1_tape, &g_val, &target, l1_weight);
        heads_grad(q2_tape, &g_val, &target, l1_weight);
        let [dx_r, dx_q1, dx_q2] = &mut w.dx_heads;
        let (reward, q1, q2) = (&mut self.reward, &mut self.q1, &mut self.q2);
        rayon::join(
            || reward.net.backward(r_tape, Some(&mut reward.grads), Some(dx_r)),
            || rayon::join(|| q1.net.backward(q1_tape, Some(&mut q1.grads), Some(dx_q1)), || q2.net.backward(q2_tape, Some(&mut q2.grads), Some(dx_q2))),
        );

        // Backpropagation through time of the dynamics.
        let [dx_r, dx_q1, dx_q2] = &w.dx_heads;
        // dL/dz_{t+1} into tape t's output gradient: consistency at t, plus heads and dynamics
        // at t+1 when t+1 < H.
        let bptt_dz = |t: usize, tapes: &mut [Tape], dx_dyn: &Mat<f32>| {
            let (z_next, dz) = tapes[t].output_and_grad();
            for d in 0..ds {
                for i in 0..n {
                    let mut g = g_cons[i] * rho_t[t] * 2.0 / ds as f32 * (z_next[(i, d)] - w.obs[t + 1][(i, d)]);
                    if t + 1 < h {
                        let r = (t + 1) * n + i;
                        g += dx_r[(r, d)] + dx_q1[(r, d)] + dx_q2[(r, d)];
                        g += dx_dyn[(i, d)];
                    }
                    dz[(i, d)] = g;
                }
            }
        };
        // The policy's inputs: every z_t of the rollout, detached.
        let rows = (h + 1) * n;
        let z_all = w.pi.input(rows, ds);
        z_all.as_mut().subrows_mut(0, n).copy_from(&w.obs[0]);
        for (t, tape) in w.dyn_tapes.iter().enumerate() {
            z_all.as_mut().subrows_mut((t + 1) * n, n).copy_from(&tape.y);
        }
        // Step t's weight gradients overlap step t − 1's input gradients, which need only
        // step t's; the gradients still accumulate from t = H − 1 down to 0.
        let (net, grads) = (&self.dynamics.net, &mut self.dynamics.grads);
        let (dx_dyn, tapes) = (&mut w.dx_dyn, &mut w.dyn_tapes);
        let bptt = || {
            for t in (0..h).rev() {
                let (now, later) = tapes.split_at_mut(t + 1);
                bptt_dz(t, now, dx_dyn);
                let tape = &mut now[t];
                let dx = if t > 0 { Some(&mut *dx_dyn) } else { None };
                match later.first() {
                    Some(next) => rayon::join(|| net.backward_inputs(tape, dx), || net.add_weight_grads(next, grads)).0,
                    None => net.backward_inputs(tape, dx),
                }
            }
            net.add_weight_grads(&tapes[0], grads);
        };
        // The policy's forward pass needs only the rollout and the policy, so it fills the
        // gaps of the backpropagation's short steps.
        let (policy, noise_std) = (&self.policy.net, self.policy_noise_std);
        let (pi, pi_a, pi_pass) = (&mut w.pi, &mut w.pi_a, &mut w.pi_pass);
        rayon::join(bptt, || noisy_policy(policy, noise_std, pi, pi_a, pi_pass, rng));
        // The networks' optimiser steps are independent of each other.
        let clip = c.grad_clip_norm;
        let (dynamics, reward, q1, q2) = (&mut self.dynamics, &mut self.reward, &mut self.q1, &mut self.q2);
        rayon::join(|| rayon::join(|| dynamics.step(clip), || reward.step(clip)), || rayon::join(|| q1.step(clip), || q2.step(clip)));

        // Policy: maximise the (updated, frozen) twin-Q minimum along the detached rollout.
        state_action_into(w.pi.x().as_ref(), w.pi_a.as_ref(), w.pi_q[0].input(rows, ds + da));
        let [p1, p2] = &mut w.pi_q;
        p2.set_input(p1.x().as_ref());
        rayon::join(|| self.q1.net.forward(p1), || self.q2.net.forward(p2));
        let mut policy_loss = 0.0f32;
        let [p1, p2] = &mut w.pi_q;
        let ((v1s, d1), (v2s, d2)) = (p1.output_and_grad(), p2.output_and_grad());
        d1.fill(0.0);
        d2.fill(0.0);
        for r in 0..rows {
            let wr = rho_t[r / n] / n as f32;
            let (v1, v2) = (v1s[(r, 0)], v2s[(r, 0)]);
            policy_loss -= wr * v1.min(v2);
            if v1 <= v2 {
                d1[(r, 0)] = -wr;
            } else {
                d2[(r, 0)] = -wr;
            }
        }
        let [dx1, dx2] = &mut w.pi_dx;
        rayon::join(|| self.q1.net.backward(p1, None, Some(dx1)), || self.q2.net.backward(p2, None, Some(dx2)));
        let d_a = w.pi.output_grad();
        for k in 0..da {
            for r in 0..rows {
                d_a[(r, k)] = (dx1[(r, ds + k)] + dx2[(r, ds + k)]) * w.pi_pass[(r, k)];
            }
        }
        // The target Qs average in the updated Qs while the policy takes its step.
        let (policy, q1, q2, q1_target, q2_target) = (&mut self.policy, &self.q1, &self.q2, &mut self.q1_target, &mut self.q2_target);
        let pi = &mut w.pi;
        rayon::join(
            || {
                policy.net.backward(pi, Some(&mut policy.grads), None);
                policy.step(clip)
            },
            || rayon::join(|| q1_target.p.polyak_from(&q1.net.p, c.tau), || q2_target.p.polyak_from(&q2.net.p, c.tau)),
        );

        let mean = |v: &[f32]| v.iter().sum::<f32>() / v.len() as f32;
        let losses = Losses { reward: mean(&reward_loss), value: mean(&value_loss), dynamics: mean(&consistency), policy: policy_loss };
        UpdateOutcome { losses, priorities }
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
    fn summed_losses_weight_every_term_by_the_coefficients_sum_as_the_references_code() {
        let mut rng = rand_pcg::Pcg64::seed_from_u64(3);
        let mut cfg = AgentConfig::default();
        cfg.model.hidden_dim = 16;
        cfg.training.grad_clip_norm = 1e9; // unclipped: Adam's first moment is 0.1 · the gradient
        let (ds, da, h, n) = (3, 2, 3, 8);
        let mut separate = WorldModel::new(ds, da, &cfg, &mut rng).unwrap();
        let mut summed_cfg = cfg.clone();
        summed_cfg.training.summed_losses = true;
        let mut summed = WorldModel::new(ds, da, &summed_cfg, &mut rng).unwrap();
        summed.import_state(&separate.export_state()).unwrap();
        let b = batch(h, n, ds, da, &mut rng);
        let a = separate.update(&b, &mut rand_pcg::Pcg64::seed_from_u64(5)).unwrap();
        let s = summed.update(&b, &mut rand_pcg::Pcg64::seed_from_u64(5)).unwrap();
        let t = &cfg.training;
        let coef_sum = t.consistency_coef + t.reward_coef + t.value_coef;
        let moment = |m: &WorldModel, name: &str| m.export_state().tensors.into_iter().find(|x| x.name == name).unwrap().data;

        // Each priority is the whole sum: the L1 term plus consistency, reward and value.
        let mean = |v: &[f32]| v.iter().sum::<f32>() / v.len() as f32;
        let want = mean(&a.priorities) + a.losses.dynamics + a.losses.reward + a.losses.value;
        assert!((mean(&s.priorities) - want).abs() < 1e-5 * want, "{} vs {want}", mean(&s.priorities));
        // The reward net sees the reward term alone, weighted by the sum instead of reward_coef.
        for name in ["optim.reward.exp_avg.0.weight", "optim.reward.exp_avg.2.bias"] {
            let (ga, gs) = (moment(&separate, name), moment(&summed, name));
            let top = gs.iter().fold(0.0f32, |m, v| m.max(v.abs()));
            assert!(top > 0.0);
            for (x, y) in ga.iter().zip(&gs) {
                assert!((y - coef_sum / t.reward_coef * x).abs() <= 1e-5 * top, "{name}: {y} vs {x}");
            }
        }
        // The Qs' output layer starts at zero, so Q = 0 and the TD target is the reward r < 0;
        // the output bias's gradient is (1/(H·n)) Σ ρ^t (2(Q − r) + sign(Q − r)) · coefficient.
        let by_hand = |coef: f32, l1: f32| {
            let mut g = 0.0f32;
            for (k, r) in b.rewards.iter().enumerate() {
                assert!(*r < 0.0);
                g += t.rho.powi((k / n) as i32) * (-2.0 * r + l1);
            }
            0.1 * coef * g / (h * n) as f32
        };
        for (m, want) in [(&separate, by_hand(t.value_coef, 0.0)), (&summed, by_hand(coef_sum, 1.0))] {
            let got = moment(m, "optim.q1.exp_avg.2.bias")[0];
            assert!((got - want).abs() < 1e-5 * want.abs(), "{got} vs {want}");
        }
    }

    #[test]
    fn an_update_is_the_same_on_any_number_of_threads() {
        // Large enough that the products are cut into per-thread blocks.
        let cfg = AgentConfig::default();
        let (ds, da) = (3, 2);
        let run = |threads: usize| {
            let pool = rayon::ThreadPoolBuilder::new().num_threads(threads).build().unwrap();
            pool.install(|| {
                let mut rng = rand_pcg::Pcg64::seed_from_u64(21);
                let mut wm = WorldModel::new(ds, da, &cfg, &mut rng).unwrap();
                let mut priorities = Vec::new();
                for _ in 0..3 {
                    priorities.extend(wm.update(&batch(5, 256, ds, da, &mut rng), &mut rng).unwrap().priorities);
                }
                (wm.export_state(), priorities.iter().map(|p| p.to_bits()).collect::<Vec<_>>())
            })
        };
        let one = run(1);
        for threads in [2, 3] {
            let other = run(threads);
            assert!(one.1 == other.1, "priorities differ on {threads} threads");
            assert!(one.0 == other.0, "the trained state differs on {threads} threads");
        }
    }

    #[test]
    fn the_update_products_are_the_flops_of_its_networks() {
        // Multiply-adds per row: a forward pass Σ in·out over the layers; a backward pass the
        // same for the weight gradients and again for the input gradients, less the first
        // layer's input gradient where none is wanted.
        let cfg = AgentConfig::default();
        let (ds, da, hd, h, n) = (3usize, 1usize, cfg.model.hidden_dim as usize, 5usize, 256usize);
        let wm = WorldModel::new(ds, da, &cfg, &mut rand_pcg::Pcg64::seed_from_u64(1)).unwrap();
        let mac = |i: usize, o: usize| (i * hd + hd * hd + hd * o) as f64;
        let (sa, dyn_, rew, q, pi) = (ds + da, mac(ds + da, ds), mac(ds + da, 1), mac(ds + da, 1), mac(ds, da));
        let (rn, rp) = ((h * n) as f64, ((h + 1) * n) as f64);
        let first = |i: usize| (i * hd) as f64;
        let (hn, dyn_steps) = (h as f64, (h * n) as f64);
        let want = 2.0
            * (rn * (pi + 2.0 * q)
                + dyn_steps * dyn_
                + rn * (rew + 2.0 * q)
                + 2.0 * rn * (rew + 2.0 * q)
                + (2.0 * hn * n as f64 * dyn_ - n as f64 * first(sa))
                + rp * (pi + 2.0 * q)
                + rp * 2.0 * q
                + rp * (2.0 * pi - first(ds)));
        let got: f64 = wm.update_products(h, n).iter().map(|p| p.flops()).sum();
        assert_eq!(got, want);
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
