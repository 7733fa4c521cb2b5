//! MPPI over the world model (TD-MPC's planner): Gaussian action sequences mixed with
//! policy-prior trajectories, returns estimated with the learned reward and a twin-Q terminal
//! value, elite reweighting, momentum, and a warm start from the previous plan.
//!
//! The planner works on actions normalised to [-1, 1]; the session maps to and from the true
//! bounds. Everything is batched over the whole population (`num_samples +
//! num_policy_trajectories` rows), so each rollout step is a handful of matrix products.
//!
//! A snapshot with a GP correction adds it to the dynamics and reward predictions in every
//! step of the returns' rollouts (report eq. 3.2.3); the policy-prior trajectories use the
//! MLP alone, as the reference does.

use std::cell::RefCell;
use std::sync::atomic::{AtomicBool, Ordering};
use std::thread::LocalKey;
use std::time::{Duration, Instant};

use faer::{Mat, MatMut, MatRef};
use rand::{Rng, SeedableRng};
use rand_distr::StandardNormal;

use crate::config::PlannerConfig;
use crate::world::correction::CorrectionScratch;
use crate::world::infer::{state_action_into, InferenceMlp, MlpScratch};
use crate::world::Snapshot;

#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum PlanError {
    #[error("the plan could not finish before its deadline")]
    DeadlineExceeded,
    #[error("the plan's caller has gone")]
    Abandoned,
    /// The best-effort instant passed: the plan answers with what it has (never leaves
    /// [`plan`]).
    #[error("the plan's best-effort time is up")]
    OutOfTime,
    #[error("the planner panicked: {0}")]
    Panicked(String),
}

/// What the planner needs besides the model.
pub struct PlanRequest<'a> {
    pub observation: &'a [f32],
    /// The previous plan's mean sequence (`horizon × act_dim`), to be shifted by one step.
    pub warm_start: Option<&'a [f32]>,
    /// Lower clamp of the sample std (the exploration schedule).
    pub std_floor: f32,
    /// Sample the output from the elites and add exploration noise (training behaviour).
    pub explore: bool,
    pub deadline: Option<Instant>,
    /// Raised when nobody waits for the answer any more.
    pub abandoned: Option<&'a AtomicBool>,
    /// Stop MPPI at this instant and answer with the last finished iteration's elites (or
    /// the policy's action when none finished) instead of failing at the deadline.
    pub best_effort_by: Option<Instant>,
    /// What one MPPI iteration of this model has been taking: a best-effort plan starts no
    /// iteration that would end past `best_effort_by` (later ones are timed as they run).
    pub iteration_estimate: Option<Duration>,
}

impl PlanRequest<'_> {
    /// Whether to stop now: checked at every step of every loop of a plan, so that work
    /// nobody waits for frees its thread within one rollout step.
    fn check(&self) -> Result<(), PlanError> {
        if self.abandoned.is_some_and(|a| a.load(Ordering::Relaxed)) {
            return Err(PlanError::Abandoned);
        }
        let now = Instant::now();
        if self.best_effort_by.is_some_and(|d| now >= d) {
            return Err(PlanError::OutOfTime);
        }
        if self.deadline.is_some_and(|d| now >= d) {
            return Err(PlanError::DeadlineExceeded);
        }
        Ok(())
    }
}

#[derive(Debug, Clone)]
pub struct PlanOutcome {
    /// First action of the chosen sequence, normalised, inside [-1, 1].
    pub action: Vec<f32>,
    /// The chosen sequence (`horizon × act_dim`, row-major by step, normalised), its first
    /// step the action above.
    pub sequence: Vec<f32>,
    /// Final mean sequence (`horizon × act_dim`): the next plan's warm start.
    pub mean: Vec<f32>,
    /// Estimated return of the chosen sequence (NaN for the policy's fallback action).
    pub value: f32,
    /// MPPI iterations finished: fewer than configured when a best-effort plan ran out of
    /// time (0: the policy's action).
    pub iterations: u32,
    /// The mean time of those iterations.
    pub iteration_time: Option<Duration>,
}

/// The terminal policy noise of a population is drawn from this many streams, each over a
/// fixed share of the rows, before the rows are split over the planning threads: the draws
/// depend on the population alone, so a seeded plan gives the same bits on any number of
/// threads.
const NOISE_STREAMS: usize = 2;

/// Rows below which a block is not worth a thread of its own: a rollout step of fewer rows
/// is dominated by the per-product overheads.
const MIN_BLOCK_ROWS: usize = 32;

/// The length of the row blocks that `rows` rows are cut into: one block per thread of the
/// current rayon pool, fewer where blocks would fall under [`MIN_BLOCK_ROWS`]. Every row is
/// computed on its own, so the cut changes the time, never the result.
fn block_rows(rows: usize) -> usize {
    let blocks = rayon::current_num_threads().min(rows.div_ceil(MIN_BLOCK_ROWS)).max(1);
    rows.div_ceil(blocks).max(1)
}

/// Buffers of one row block's rollout, kept per planning thread across steps, iterations
/// and plans, so that a rollout step allocates nothing once their shapes are known.
struct BlockWorkspace {
    scratch: MlpScratch,
    correction: CorrectionScratch,
    z: Mat<f32>,
    z_next: Mat<f32>,
    x: Mat<f32>,
    r: Mat<f32>,
    a_h: Mat<f32>,
    q1: Mat<f32>,
    q2: Mat<f32>,
}

/// Buffers of one plan: the population's action sequences, the policy prior's, the prior's
/// rollout state, the returns and the elite bookkeeping.
struct PlanWorkspace {
    scratch: MlpScratch,
    actions: Vec<Mat<f32>>,
    pi_actions: Vec<Mat<f32>>,
    z: Mat<f32>,
    z_next: Mat<f32>,
    x: Mat<f32>,
    correction: CorrectionScratch,
    /// The population's terminal policy noise (`pop × act_dim`).
    noise: Mat<f32>,
    returns: Vec<f32>,
    order: Vec<usize>,
    elite_idx: Vec<usize>,
    elite_returns: Vec<f32>,
    scores: Vec<f32>,
    /// The latest finished iteration's elite sequences (`k × horizon × act_dim`), what the
    /// output is drawn from even when a later iteration is cut short.
    elite_seqs: Vec<f32>,
}

fn empty() -> Mat<f32> {
    Mat::zeros(0, 0)
}

impl Default for BlockWorkspace {
    fn default() -> Self {
        Self {
            scratch: MlpScratch::default(),
            correction: CorrectionScratch::default(),
            z: empty(),
            z_next: empty(),
            x: empty(),
            r: empty(),
            a_h: empty(),
            q1: empty(),
            q2: empty(),
        }
    }
}

impl Default for PlanWorkspace {
    fn default() -> Self {
        Self {
            scratch: MlpScratch::default(),
            actions: Vec::new(),
            pi_actions: Vec::new(),
            z: empty(),
            z_next: empty(),
            x: empty(),
            correction: CorrectionScratch::default(),
            noise: empty(),
            returns: Vec::new(),
            order: Vec::new(),
            elite_idx: Vec::new(),
            elite_returns: Vec::new(),
            scores: Vec::new(),
            elite_seqs: Vec::new(),
        }
    }
}

thread_local! {
    static PLAN_WORKSPACE: RefCell<PlanWorkspace> = RefCell::default();
    static BLOCK_WORKSPACE: RefCell<BlockWorkspace> = RefCell::default();
}

/// Runs `f` with this thread's workspace, or with a fresh one while that is in use (a pool
/// thread waiting inside one plan may run a row block, or another plan, meanwhile).
fn with_workspace<W: Default, R>(key: &'static LocalKey<RefCell<W>>, f: impl FnOnce(&mut W) -> R) -> R {
    key.with(|cell| {
        if let Ok(mut w) = cell.try_borrow_mut() {
            return f(&mut w);
        }
        f(&mut W::default())
    })
}

/// `m` as a `rows × cols` matrix, keeping its buffer when the shape already fits (callers
/// overwrite every entry).
fn shape(m: &mut Mat<f32>, rows: usize, cols: usize) {
    if m.nrows() != rows || m.ncols() != cols {
        *m = Mat::zeros(rows, cols);
    }
}

/// Every row of `z` set to the observation.
fn broadcast(z: &mut Mat<f32>, rows: usize, observation: &[f32]) {
    shape(z, rows, observation.len());
    for (j, &v) in observation.iter().enumerate() {
        z.col_as_slice_mut(j).fill(v);
    }
}

/// The policy's actions for `z` into `a`, plus clamped Gaussian noise of `noise_std`.
fn policy_actions(model: &Snapshot, z: MatRef<'_, f32>, noise_std: f32, scratch: &mut MlpScratch, a: &mut Mat<f32>, rng: &mut impl Rng) {
    model.policy.forward_into(z, scratch, a);
    if noise_std > 0.0 {
        for j in 0..a.ncols() {
            for v in a.col_as_slice_mut(j) {
                *v = (*v + noise_std * rng.sample::<f32, _>(StandardNormal)).clamp(-1.0, 1.0);
            }
        }
    }
}

/// The terminal policy noise of one population (`min_std` × standard normals, `pop ×
/// act_dim`) into `noise`: stream `b`, seeded from `rng` in stream order, covers the `b`-th
/// of [`NOISE_STREAMS`] equal shares of the rows, column by column.
fn draw_terminal_noise(cfg: &PlannerConfig, rng: &mut impl Rng, mut noise: MatMut<'_, f32>) {
    let pop = noise.nrows();
    let per = pop.div_ceil(NOISE_STREAMS);
    let seeds: [u64; NOISE_STREAMS] = std::array::from_fn(|_| rng.next_u64());
    if cfg.min_std <= 0.0 {
        return;
    }
    for (b, seed) in seeds.into_iter().enumerate() {
        let rows = (b * per).min(pop)..pop.min((b + 1) * per);
        let mut stream = rand_pcg::Pcg64::seed_from_u64(seed);
        for j in 0..noise.ncols() {
            for v in &mut noise.as_mut().col_mut(j).try_as_col_major_mut().expect("column-major").as_slice_mut()[rows.clone()] {
                *v = cfg.min_std * stream.sample::<f32, _>(StandardNormal);
            }
        }
    }
}

/// Populations stacked row-wise, each of `pop` rows from its own observation: plan `p`'s rows
/// are `p * pop..(p + 1) * pop`. One plan is a stack of one.
struct Stack<'a> {
    observations: &'a [&'a [f32]],
    pop: usize,
    /// Every row's action sequence (`horizon` matrices of `rows × act_dim`).
    actions: &'a [Mat<f32>],
    /// Every row's terminal policy noise (`rows × act_dim`).
    noise: MatRef<'a, f32>,
}

/// Discounted return of each row's action sequence from its plan's observation:
/// `Σ_t γ^t R(z_t, a_t) + γ^H min(Q1, Q2)(z_H, π(z_H) + noise)`, for the `returns.len()` rows
/// of `stack` from `first`. Every row is computed on its own (the products, activations and
/// kernel sums of a row do not depend on the others), so a row's return does not depend on
/// which rows share its block.
fn block_returns(
    model: &Snapshot,
    cfg: &PlannerConfig,
    req: &PlanRequest<'_>,
    stack: &Stack<'_>,
    first: usize,
    returns: &mut [f32],
    ws: &mut BlockWorkspace,
) -> Result<(), PlanError> {
    let n = returns.len();
    returns.fill(0.0);
    shape(&mut ws.z, n, model.obs_dim);
    let mut at = first;
    while at < first + n {
        let p = at / stack.pop;
        let end = ((p + 1) * stack.pop).min(first + n);
        for (j, &v) in stack.observations[p].iter().enumerate() {
            ws.z.col_as_slice_mut(j)[at - first..end - first].fill(v);
        }
        at = end;
    }
    let mut discount = 1.0f32;
    for a in stack.actions {
        req.check()?;
        state_action_into(ws.z.as_ref(), a.as_ref().subrows(first, n), &mut ws.x);
        model.reward.forward_into(ws.x.as_ref(), &mut ws.scratch, &mut ws.r);
        model.dynamics.forward_into(ws.x.as_ref(), &mut ws.scratch, &mut ws.z_next);
        if let Some(c) = &model.correction {
            c.apply(ws.x.as_ref(), &mut ws.z_next, &mut ws.r, &mut ws.correction);
        }
        std::mem::swap(&mut ws.z, &mut ws.z_next);
        for (g, r) in returns.iter_mut().zip(ws.r.col_as_slice(0)) {
            *g += discount * r;
        }
        discount *= cfg.discount;
    }
    model.policy.forward_into(ws.z.as_ref(), &mut ws.scratch, &mut ws.a_h);
    if cfg.min_std > 0.0 {
        let noise = stack.noise.subrows(first, n);
        for j in 0..ws.a_h.ncols() {
            let eps = noise.col(j).try_as_col_major().expect("column-major").as_slice();
            for (v, e) in ws.a_h.col_as_slice_mut(j).iter_mut().zip(eps) {
                *v = (*v + e).clamp(-1.0, 1.0);
            }
        }
    }
    state_action_into(ws.z.as_ref(), ws.a_h.as_ref(), &mut ws.x);
    model.q1.forward_into(ws.x.as_ref(), &mut ws.scratch, &mut ws.q1);
    model.q2.forward_into(ws.x.as_ref(), &mut ws.scratch, &mut ws.q2);
    for ((g, a), b) in returns.iter_mut().zip(ws.q1.col_as_slice(0)).zip(ws.q2.col_as_slice(0)) {
        *g += discount * a.min(*b);
    }
    Ok(())
}

/// Returns of every row of `stack` into `returns`, in parallel over [`block_rows`].
fn estimate_returns(model: &Snapshot, cfg: &PlannerConfig, req: &PlanRequest<'_>, stack: &Stack<'_>, returns: &mut [f32]) -> Result<(), PlanError> {
    use rayon::prelude::*;
    let per = block_rows(returns.len());
    returns
        .par_chunks_mut(per)
        .enumerate()
        .try_for_each(|(b, out)| with_workspace(&BLOCK_WORKSPACE, |ws| block_returns(model, cfg, req, stack, b * per, out, ws)))
}

/// Runs MPPI for one observation.
pub fn plan(model: &Snapshot, cfg: &PlannerConfig, req: &PlanRequest<'_>, rng: &mut impl Rng) -> Result<PlanOutcome, PlanError> {
    with_workspace(&PLAN_WORKSPACE, |ws| plan_in(model, cfg, req, rng, ws))
}

fn plan_in(model: &Snapshot, cfg: &PlannerConfig, req: &PlanRequest<'_>, rng: &mut impl Rng, ws: &mut PlanWorkspace) -> Result<PlanOutcome, PlanError> {
    let h = cfg.horizon as usize;
    ws.actions.resize_with(h, empty);
    ws.pi_actions.resize_with(h, empty);
    match policy_prior(model, cfg, req, rng, ws) {
        Err(PlanError::OutOfTime) => return Ok(policy_fallback(model, cfg, req.observation)),
        other => other?,
    }
    let (mut mean, mut std) = start_distribution(model, cfg, req, ws);
    let k = elites(cfg);
    let mut finished = 0;
    let started = Instant::now();
    let mut per_iteration = req.iteration_estimate;
    for _ in 0..cfg.iterations {
        if let (Some(by), Some(t)) = (req.best_effort_by, per_iteration) {
            if Instant::now() + t > by {
                break;
            }
        }
        match mppi_iteration(model, cfg, req, rng, ws, &mut mean, &mut std, k) {
            Ok(()) => finished += 1,
            Err(PlanError::OutOfTime) => break,
            Err(e) => return Err(e),
        }
        per_iteration = Some(started.elapsed() / finished);
    }
    if finished == 0 {
        return Ok(policy_fallback(model, cfg, req.observation));
    }
    let iteration_time = Some(started.elapsed() / finished);
    Ok(choose(model, req, ws, mean, &std, k, finished, iteration_time, cfg.clip_action, rng))
}

fn elites(cfg: &PlannerConfig) -> usize {
    (cfg.num_elites as usize).min((cfg.num_samples + cfg.num_policy_trajectories) as usize)
}

/// The sampling distribution before the first iteration (`h × da` mean and std, row-major by
/// step): the previous plan's mean shifted by one step, or zeros; the widest std. Shapes the
/// population's matrices.
fn start_distribution(model: &Snapshot, cfg: &PlannerConfig, req: &PlanRequest<'_>, ws: &mut PlanWorkspace) -> (Vec<f32>, Vec<f32>) {
    let (da, h) = (model.act_dim, cfg.horizon as usize);
    let pop = (cfg.num_samples + cfg.num_policy_trajectories) as usize;
    let mut mean = vec![0.0f32; h * da];
    if let Some(prev) = req.warm_start {
        if prev.len() == h * da {
            mean[..(h - 1) * da].copy_from_slice(&prev[da..]);
        }
    }
    for a in ws.actions.iter_mut() {
        shape(a, pop, da);
    }
    ws.elite_idx.clear();
    ws.scores.clear();
    ws.elite_returns.clear();
    (mean, vec![cfg.max_std; h * da])
}

/// The output: one kept elite sequence, drawn by score when exploring (its first action with
/// exploration noise, clipped to [-1, 1] if `clip`), else the best one.
#[allow(clippy::too_many_arguments)]
fn choose(
    model: &Snapshot,
    req: &PlanRequest<'_>,
    ws: &PlanWorkspace,
    mean: Vec<f32>,
    std: &[f32],
    k: usize,
    finished: u32,
    iteration_time: Option<Duration>,
    clip: bool,
    rng: &mut impl Rng,
) -> PlanOutcome {
    let da = model.act_dim;
    let h = mean.len() / da;
    let pick = if req.explore {
        let mut u: f32 = rng.random();
        let mut chosen = k - 1;
        for (e, s) in ws.scores.iter().enumerate() {
            if u < *s {
                chosen = e;
                break;
            }
            u -= s;
        }
        chosen
    } else {
        (0..k).max_by(|&a, &b| ws.elite_returns[a].total_cmp(&ws.elite_returns[b])).unwrap_or(0)
    };
    let mut sequence = ws.elite_seqs[pick * h * da..(pick + 1) * h * da].to_vec();
    for (j, a) in sequence[..da].iter_mut().enumerate() {
        let noise = if req.explore { std[j] * rng.sample::<f32, _>(StandardNormal) } else { 0.0 };
        *a += noise;
        if clip {
            *a = a.clamp(-1.0, 1.0);
        }
    }
    PlanOutcome { action: sequence[..da].to_vec(), sequence, mean, value: ws.elite_returns[pick], iterations: finished, iteration_time }
}

/// MPPI for several observations of one model at once (a fleet of robots, or vectorised
/// simulators, on one shared model). Each plan draws from its own stream exactly as [`plan`]
/// would, and all their rollouts run in shared matrix products: the populations are stacked
/// and every rollout step is one product per layer over all of them, split over the planning
/// threads. The results equal one [`plan`] per request with the same
/// streams. The requests share one deadline and caller (the first request's are checked).
pub fn plan_batch<R: Rng>(model: &Snapshot, cfg: &PlannerConfig, reqs: &[PlanRequest<'_>], rngs: &mut [R]) -> Result<Vec<PlanOutcome>, PlanError> {
    assert_eq!(reqs.len(), rngs.len(), "one stream per plan");
    let (n, da, h) = (reqs.len(), model.act_dim, cfg.horizon as usize);
    if n == 0 {
        return Ok(Vec::new());
    }
    let pop = (cfg.num_samples + cfg.num_policy_trajectories) as usize;
    let k = elites(cfg);
    let mut wss: Vec<PlanWorkspace> = (0..n).map(|_| PlanWorkspace::default()).collect();
    let mut dists = Vec::with_capacity(n);
    for ((req, rng), ws) in reqs.iter().zip(rngs.iter_mut()).zip(&mut wss) {
        ws.actions.resize_with(h, empty);
        ws.pi_actions.resize_with(h, empty);
        policy_prior(model, cfg, req, rng, ws)?;
        dists.push(start_distribution(model, cfg, req, ws));
    }
    let mut stacked: Vec<Mat<f32>> = (0..h).map(|_| Mat::zeros(n * pop, da)).collect();
    let mut noise = Mat::<f32>::zeros(n * pop, da);
    let mut returns = vec![0.0f32; n * pop];
    let observations: Vec<&[f32]> = reqs.iter().map(|r| r.observation).collect();
    for _ in 0..cfg.iterations {
        reqs[0].check()?;
        for (p, ((ws, rng), (mean, std))) in wss.iter_mut().zip(rngs.iter_mut()).zip(&dists).enumerate() {
            sample_population(model, cfg, ws, mean, std, rng);
            for (t, a) in ws.actions.iter().enumerate() {
                for j in 0..da {
                    stacked[t].col_as_slice_mut(j)[p * pop..(p + 1) * pop].copy_from_slice(a.col_as_slice(j));
                }
            }
            draw_terminal_noise(cfg, rng, noise.as_mut().subrows_mut(p * pop, pop));
        }
        let stack = Stack { observations: &observations, pop, actions: &stacked, noise: noise.as_ref() };
        estimate_returns(model, cfg, &reqs[0], &stack, &mut returns)?;
        for (p, (ws, (mean, std))) in wss.iter_mut().zip(dists.iter_mut()).enumerate() {
            ws.returns.clear();
            ws.returns.extend_from_slice(&returns[p * pop..(p + 1) * pop]);
            refit_distribution(model, cfg, &reqs[p], ws, mean, std, k);
        }
    }
    Ok(wss
        .iter()
        .zip(dists)
        .zip(reqs.iter().zip(rngs.iter_mut()))
        .map(|((ws, (mean, std)), (req, rng))| choose(model, req, ws, mean, &std, k, cfg.iterations, None, cfg.clip_action, rng))
        .collect())
}

/// The policy-prior trajectories, rolled once with the policy plus small noise, through the
/// MLPs alone or, with `correct_policy_prior`, through the corrected dynamics (the returns
/// come later, from the population's rollout).
fn policy_prior(model: &Snapshot, cfg: &PlannerConfig, req: &PlanRequest<'_>, rng: &mut impl Rng, ws: &mut PlanWorkspace) -> Result<(), PlanError> {
    let (h, n_pi) = (cfg.horizon as usize, cfg.num_policy_trajectories as usize);
    if n_pi == 0 {
        return Ok(());
    }
    broadcast(&mut ws.z, n_pi, req.observation);
    for t in 0..h {
        req.check()?;
        policy_actions(model, ws.z.as_ref(), cfg.min_std, &mut ws.scratch, &mut ws.pi_actions[t], rng);
        if t + 1 < h {
            state_action_into(ws.z.as_ref(), ws.pi_actions[t].as_ref(), &mut ws.x);
            model.dynamics.forward_into(ws.x.as_ref(), &mut ws.scratch, &mut ws.z_next);
            if let (true, Some(c)) = (cfg.correct_policy_prior, &model.correction) {
                c.apply_to_state(ws.x.as_ref(), &mut ws.z_next, &mut ws.correction);
            }
            std::mem::swap(&mut ws.z, &mut ws.z_next);
        }
    }
    Ok(())
}

/// One MPPI iteration: sample the population around `mean`/`std`, estimate its returns,
/// refit `mean`/`std` to the score-weighted elites and keep the elites' sequences. `mean`,
/// `std` and the kept elites change only once the iteration has finished.
#[allow(clippy::too_many_arguments)]
fn mppi_iteration(
    model: &Snapshot,
    cfg: &PlannerConfig,
    req: &PlanRequest<'_>,
    rng: &mut impl Rng,
    ws: &mut PlanWorkspace,
    mean: &mut [f32],
    std: &mut [f32],
    k: usize,
) -> Result<(), PlanError> {
    req.check()?;
    sample_population(model, cfg, ws, mean, std, rng);
    let pop = ws.actions[0].nrows();
    shape(&mut ws.noise, pop, model.act_dim);
    draw_terminal_noise(cfg, rng, ws.noise.as_mut());
    ws.returns.clear();
    ws.returns.resize(pop, 0.0);
    let stack = Stack { observations: &[req.observation], pop, actions: &ws.actions, noise: ws.noise.as_ref() };
    estimate_returns(model, cfg, req, &stack, &mut ws.returns)?;
    refit_distribution(model, cfg, req, ws, mean, std, k);
    Ok(())
}

/// The population's action sequences: Gaussian samples around `mean`/`std` (clamped to
/// [-1, 1]), then the policy-prior trajectories.
fn sample_population(model: &Snapshot, cfg: &PlannerConfig, ws: &mut PlanWorkspace, mean: &[f32], std: &[f32], rng: &mut impl Rng) {
    let da = model.act_dim;
    let (n_gauss, n_pi) = (cfg.num_samples as usize, cfg.num_policy_trajectories as usize);
    for (t, a) in ws.actions.iter_mut().enumerate() {
        for j in 0..da {
            let (m, s) = (mean[t * da + j], std[t * da + j]);
            let col = a.col_as_slice_mut(j);
            for v in col[..n_gauss].iter_mut() {
                *v = (m + s * rng.sample::<f32, _>(StandardNormal)).clamp(-1.0, 1.0);
            }
            if n_pi > 0 {
                col[n_gauss..].copy_from_slice(ws.pi_actions[t].col_as_slice(j));
            }
        }
    }
}

/// From the returns in `ws`: the k elites, their scores, the refitted `mean`/`std`, and the
/// elites' sequences kept for the output.
fn refit_distribution(model: &Snapshot, cfg: &PlannerConfig, req: &PlanRequest<'_>, ws: &mut PlanWorkspace, mean: &mut [f32], std: &mut [f32], k: usize) {
    let da = model.act_dim;
    let pop = (cfg.num_samples + cfg.num_policy_trajectories) as usize;
    let returns = &ws.returns;
    // Elites: the k best returns; a non-finite return never becomes one.
    let key = |i: usize| if returns[i].is_finite() { returns[i] } else { f32::NEG_INFINITY };
    ws.order.clear();
    ws.order.extend(0..pop);
    ws.order.select_nth_unstable_by(k - 1, |&a, &b| key(b).total_cmp(&key(a)));
    ws.elite_idx.clear();
    ws.elite_idx.extend_from_slice(&ws.order[..k]);
    ws.elite_returns.clear();
    ws.elite_returns.extend(ws.elite_idx.iter().map(|&i| key(i)));
    let best = ws.elite_returns.iter().cloned().fold(f32::NEG_INFINITY, f32::max);
    ws.scores.clear();
    ws.scores.extend(ws.elite_returns.iter().map(|&g| if g.is_finite() { (cfg.temperature * (g - best)).exp() } else { 0.0 }));
    let total: f32 = ws.scores.iter().sum();
    if !(total > 0.0) {
        ws.scores.fill(1.0 / k as f32);
    } else {
        ws.scores.iter_mut().for_each(|s| *s /= total);
    }

    for (t, a) in ws.actions.iter().enumerate() {
        for j in 0..da {
            let col = a.col_as_slice(j);
            let m: f32 = ws.elite_idx.iter().zip(&ws.scores).map(|(&i, &w)| w * col[i]).sum();
            let var: f32 = ws.elite_idx.iter().zip(&ws.scores).map(|(&i, &w)| w * (col[i] - m) * (col[i] - m)).sum();
            let idx = t * da + j;
            std[idx] = var.sqrt().clamp(req.std_floor, cfg.max_std);
            mean[idx] = cfg.momentum * mean[idx] + (1.0 - cfg.momentum) * m;
        }
    }
    ws.elite_seqs.clear();
    for &row in &ws.elite_idx {
        for a in &ws.actions {
            ws.elite_seqs.extend((0..da).map(|j| a[(row, j)]));
        }
    }
}

/// A best-effort plan out of time before its first MPPI iteration: the policy's own
/// sequence from the observation (no noise), rolled through the MLP dynamics.
pub fn policy_fallback(model: &Snapshot, cfg: &PlannerConfig, observation: &[f32]) -> PlanOutcome {
    let h = cfg.horizon as usize;
    let mut scratch = MlpScratch::default();
    let mut z = Mat::from_fn(1, model.obs_dim, |_, j| observation[j]);
    let mut sequence = Vec::with_capacity(h * model.act_dim);
    for t in 0..h {
        let a = model.policy.forward(z.as_ref(), &mut scratch);
        sequence.extend((0..model.act_dim).map(|j| a[(0, j)].clamp(-1.0, 1.0)));
        if t + 1 < h {
            let x = crate::world::infer::state_action(z.as_ref(), a.as_ref());
            z = model.dynamics.forward(x.as_ref(), &mut scratch);
        }
    }
    let action = sequence[..model.act_dim].to_vec();
    PlanOutcome { action, mean: sequence.clone(), sequence, value: f32::NAN, iterations: 0, iteration_time: None }
}

/// The model's predictions along `sequence` (normalised, `horizon × act_dim`) from the
/// observation, with the correction where the model has one: the states after each step
/// (`horizon × obs_dim`) and the rewards of each step.
pub fn predict_along(model: &Snapshot, observation: &[f32], sequence: &[f32]) -> (Vec<f32>, Vec<f32>) {
    let (ds, da) = (model.obs_dim, model.act_dim);
    let mut scratch = MlpScratch::default();
    let mut correction = CorrectionScratch::default();
    let mut z = Mat::from_fn(1, ds, |_, j| observation[j]);
    let (mut states, mut rewards) = (Vec::with_capacity(sequence.len() / da * ds), Vec::with_capacity(sequence.len() / da));
    for a in sequence.chunks_exact(da) {
        let x = crate::world::infer::state_action(z.as_ref(), MatRef::from_row_major_slice(a, 1, da));
        let mut next = model.dynamics.forward(x.as_ref(), &mut scratch);
        let mut r = model.reward.forward(x.as_ref(), &mut scratch);
        if let Some(c) = &model.correction {
            c.apply(x.as_ref(), &mut next, &mut r, &mut correction);
        }
        states.extend((0..ds).map(|j| next[(0, j)]));
        rewards.push(r[(0, 0)]);
        z = next;
    }
    (states, rewards)
}

/// Floating-point operations of the matrix products one plan performs (the machine's limit
/// for a plan is this count over its GEMM throughput).
pub fn plan_matmul_flops(model: &Snapshot, cfg: &PlannerConfig) -> f64 {
    let (h, pop, n_pi) = (cfg.horizon as f64, (cfg.num_samples + cfg.num_policy_trajectories) as f64, cfg.num_policy_trajectories as f64);
    let per_row = |m: &InferenceMlp| m.flops_per_row() as f64;
    let correction = model.correction.as_ref().map_or(0.0, |c| c.flops_per_row() as f64);
    let rollout = h * (per_row(&model.dynamics) + per_row(&model.reward) + correction) + per_row(&model.policy) + per_row(&model.q1) + per_row(&model.q2);
    let prior = n_pi * (h * per_row(&model.policy) + (h - 1.0) * per_row(&model.dynamics));
    cfg.iterations as f64 * pop * rollout + prior
}

/// Performs only the matrix products of one plan, with the same shapes and in the same
/// order, and nothing else: the floor that activations, sampling and bookkeeping add to.
/// With a correction, its kernel rows count as products too (see
/// [`crate::world::correction::Correction::matmul_floor`]).
pub fn matmul_floor(model: &Snapshot, cfg: &PlannerConfig) {
    let pop = (cfg.num_samples + cfg.num_policy_trajectories) as usize;
    let n_pi = cfg.num_policy_trajectories as usize;
    for _ in 0..cfg.horizon {
        model.policy.matmul_floor(n_pi);
        model.dynamics.matmul_floor(n_pi);
    }
    let block = |rows: usize| {
        for _ in 0..cfg.horizon {
            model.reward.matmul_floor(rows);
            model.dynamics.matmul_floor(rows);
            if let Some(c) = &model.correction {
                c.matmul_floor(rows);
            }
        }
        model.policy.matmul_floor(rows);
        model.q1.matmul_floor(rows);
        model.q2.matmul_floor(rows);
    };
    let per = block_rows(pop);
    for _ in 0..cfg.iterations {
        use rayon::prelude::*;
        (0..pop.div_ceil(per)).into_par_iter().for_each(|b| block(per.min(pop - b * per)));
    }
    crate::simd::clear_upper_state();
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::AgentConfig;
    use crate::world::infer::{DenseLayer, Post};
    use rand::SeedableRng;

    fn linear(out: usize, inp: usize, w: impl Fn(usize, usize) -> f32, post: Post) -> DenseLayer {
        let data: Vec<f32> = (0..out * inp).map(|k| w(k / inp, k % inp)).collect();
        DenseLayer::from_row_major(&data, out, inp, vec![0.0; out], post)
    }

    /// A hand-built linear model: s' = s, r = a, Q = 0, π = 0. The best sequence is all +1.
    fn toy_model() -> Snapshot {
        let id = || linear(2, 2, |o, i| if o == i { 1.0 } else { 0.0 }, Post::Identity);
        let pick = |col: usize| linear(1, 2, move |_, i| if i == col { 1.0 } else { 0.0 }, Post::Identity);
        let zero = || linear(1, 2, |_, _| 0.0, Post::Identity);
        let mlp = |last: DenseLayer| InferenceMlp { layers: vec![id(), id(), last] };
        Snapshot {
            version: 1,
            updates: 0,
            obs_dim: 1,
            act_dim: 1,
            dynamics: mlp(pick(0)),
            reward: mlp(pick(1)),
            q1: mlp(zero()),
            q2: mlp(zero()),
            policy: InferenceMlp { layers: vec![linear(1, 1, |_, _| 0.0, Post::Tanh)] },
            correction: None,
        }
    }

    /// An initialised Pendulum-shaped model of the default agent, without and with a
    /// Matérn 3/2 correction.
    fn pendulum_models() -> (AgentConfig, Snapshot, Snapshot) {
        use crate::gp::{refit, Kernel, KernelKind, MultiOutputGp, RefitConfig};
        let cfg = AgentConfig::default();
        let world = crate::world::WorldModel::new(3, 1, &cfg, &mut rand_pcg::Pcg64::seed_from_u64(2)).unwrap();
        let plain = world.snapshot(1, 0).unwrap();
        let mut rng = rand_pcg::Pcg64::seed_from_u64(4);
        let x = Mat::from_fn(300, 4, |_, _| rng.random_range(-1.0f64..1.0));
        let y = Mat::from_fn(300, 4, |i, o| (x[(i, o)] * 2.0).sin() * 0.1);
        let mut gp = MultiOutputGp::new(Kernel::new(KernelKind::Matern32, 4), 4, 0.01);
        let (cache, _) = refit(&mut gp, x.as_ref(), y.as_ref(), &RefitConfig { adam_steps: 2, m_max: 40, ..Default::default() }, &mut rng).unwrap();
        let mut corrected = plain.clone();
        corrected.correction = Some(std::sync::Arc::new(crate::world::correction::Correction::from_cache(&cache).unwrap()));
        (cfg, plain, corrected)
    }

    /// A plan of `observation` with no deadline and the exploration floor of the tests below.
    fn request(observation: &[f32], explore: bool) -> PlanRequest<'_> {
        PlanRequest { observation, warm_start: None, std_floor: 0.2, explore, deadline: None, abandoned: None, best_effort_by: None, iteration_estimate: None }
    }

    /// A seeded plan gives the same bits whatever the number of planning threads its rows
    /// are split over, with and without a correction, exploring or not.
    #[test]
    fn a_seeded_plan_does_not_depend_on_the_number_of_threads() {
        let (cfg, plain, corrected) = pendulum_models();
        let obs = [0.6f32, -0.8, 1.5];
        for (model, explore) in [(&plain, true), (&corrected, false), (&corrected, true)] {
            let req = request(&obs, explore);
            let on = |threads: usize| {
                let pool = rayon::ThreadPoolBuilder::new().num_threads(threads).build().unwrap();
                let out = pool.install(|| plan(model, &cfg.planner, &req, &mut rand_pcg::Pcg64::seed_from_u64(9)).unwrap());
                (out.sequence, out.mean, out.value.to_bits())
            };
            let one = on(1);
            for threads in [2, 3, 7, 17] {
                assert_eq!(on(threads), one, "{threads} threads, explore {explore}");
            }
        }
    }

    /// A batch of plans gives, bit for bit, what one plan per observation gives with the
    /// same streams: with the reference's planner on an initialised Pendulum-shaped model,
    /// with and without a GP correction, exploring or not, for 1, 3 and 8 observations.
    #[test]
    fn a_batch_plans_exactly_as_single_plans() {
        let (cfg, plain, corrected) = pendulum_models();
        for (model, explore, n) in [(&plain, true, 1), (&plain, false, 3), (&corrected, true, 8), (&corrected, false, 3)] {
            let obs: Vec<[f32; 3]> = (0..n).map(|p| [(p as f32).cos(), (p as f32).sin(), 0.3 * p as f32 - 1.0]).collect();
            let reqs: Vec<PlanRequest<'_>> = obs.iter().map(|o| request(o, explore)).collect();
            let mut streams: Vec<rand_pcg::Pcg64> = (0..n).map(|p| rand_pcg::Pcg64::seed_from_u64(100 + p as u64)).collect();
            let batch = plan_batch(model, &cfg.planner, &reqs, &mut streams).unwrap();
            for (p, (r, got)) in reqs.iter().zip(&batch).enumerate() {
                let want = plan(model, &cfg.planner, r, &mut rand_pcg::Pcg64::seed_from_u64(100 + p as u64)).unwrap();
                assert_eq!((&got.sequence, &got.mean, got.value.to_bits()), (&want.sequence, &want.mean, want.value.to_bits()), "plan {p} of {n}");
            }
        }
    }

    /// With `correct_policy_prior`, the prior's actions after the first are the policy's at
    /// the corrected states; without it, at the MLP's.
    #[test]
    fn the_policy_prior_rolls_through_the_corrected_model_when_asked() {
        let (cfg, _, corrected) = pendulum_models();
        let correction = corrected.correction.as_deref().unwrap();
        let obs = [0.6f32, -0.8, 1.5];
        let req = request(&obs, true);
        let n_pi = cfg.planner.num_policy_trajectories as usize;
        for on in [false, true] {
            let planner = PlannerConfig { correct_policy_prior: on, ..cfg.planner.clone() };
            let mut ws = PlanWorkspace::default();
            ws.pi_actions = (0..planner.horizon).map(|_| Mat::zeros(n_pi, 1)).collect();
            policy_prior(&corrected, &planner, &req, &mut rand_pcg::Pcg64::seed_from_u64(3), &mut ws).unwrap();
            // By hand: the first step's actions, then the state they lead to and the next actions.
            let (mut rng, mut scratch) = (rand_pcg::Pcg64::seed_from_u64(3), MlpScratch::default());
            let (mut z, mut a0, mut x, mut z1, mut r, mut a1) = (empty(), empty(), empty(), empty(), Mat::zeros(n_pi, 1), empty());
            broadcast(&mut z, n_pi, &obs);
            policy_actions(&corrected, z.as_ref(), planner.min_std, &mut scratch, &mut a0, &mut rng);
            state_action_into(z.as_ref(), a0.as_ref(), &mut x);
            corrected.dynamics.forward_into(x.as_ref(), &mut scratch, &mut z1);
            let mlp_only = z1.clone();
            correction.apply(x.as_ref(), &mut z1, &mut r, &mut CorrectionScratch::default());
            assert!((&z1 - &mlp_only).norm_max() > 1e-3, "the correction moves the state");
            let next = if on { &z1 } else { &mlp_only };
            policy_actions(&corrected, next.as_ref(), planner.min_std, &mut scratch, &mut a1, &mut rng);
            assert_eq!(ws.pi_actions[0], a0, "correct_policy_prior {on}");
            assert_eq!(ws.pi_actions[1], a1, "correct_policy_prior {on}");
        }
    }

    #[test]
    fn mppi_finds_the_rewarding_action_and_respects_bounds() {
        let model = toy_model();
        let cfg = AgentConfig::default().planner;
        let mut rng = rand_pcg::Pcg64::seed_from_u64(11);
        let obs = [0.3f32];
        let req = PlanRequest {
            observation: &obs,
            warm_start: None,
            std_floor: 0.05,
            explore: false,
            deadline: None,
            abandoned: None,
            best_effort_by: None,
            iteration_estimate: None,
        };
        let out = plan(&model, &cfg, &req, &mut rng).unwrap();
        assert!(out.action[0] > 0.9, "{:?}", out.action);
        assert!(out.mean.iter().all(|m| *m > 0.8), "{:?}", out.mean);
        // Return of all-ones over 5 steps with discount 0.99.
        let best: f32 = (0..5).map(|t| 0.99f32.powi(t)).sum();
        assert!(out.value <= best + 1e-4 && out.value > 0.9 * best, "{}", out.value);
        let noisy = PlanRequest { explore: true, warm_start: Some(&out.mean), ..req };
        for _ in 0..20 {
            let o = plan(&model, &cfg, &noisy, &mut rng).unwrap();
            assert!(o.action.iter().all(|a| (-1.0..=1.0).contains(a)));
        }
    }

    #[test]
    fn unclipped_exploration_returns_the_noisy_action_that_clipping_clamps() {
        // The toy model's best action is 1, so the elites sit at the bound and its noise
        // pushes about half the draws past it.
        let model = toy_model();
        let clipped = AgentConfig::default().planner;
        let unclipped = PlannerConfig { clip_action: false, ..clipped.clone() };
        let obs = [0.3f32];
        let req = PlanRequest { std_floor: 0.3, ..request(&obs, true) };
        let mut outside = 0;
        for seed in 0..20 {
            let a = plan(&model, &clipped, &req, &mut rand_pcg::Pcg64::seed_from_u64(seed)).unwrap();
            let b = plan(&model, &unclipped, &req, &mut rand_pcg::Pcg64::seed_from_u64(seed)).unwrap();
            assert_eq!(a.action, b.action.iter().map(|v| v.clamp(-1.0, 1.0)).collect::<Vec<_>>(), "seed {seed}");
            assert_eq!(a.sequence[1..], b.sequence[1..], "only the noisy first action differs");
            outside += b.action.iter().filter(|v| v.abs() > 1.0).count();
        }
        assert!(outside >= 5, "{outside} of 20 unclipped actions outside [-1, 1]");
    }

    #[test]
    fn an_expired_deadline_is_reported_not_ignored() {
        let model = toy_model();
        let cfg = AgentConfig::default().planner;
        let mut rng = rand_pcg::Pcg64::seed_from_u64(1);
        let obs = [0.0f32];
        let req = PlanRequest {
            observation: &obs,
            warm_start: None,
            std_floor: 0.05,
            explore: true,
            deadline: Some(Instant::now()),
            abandoned: None,
            best_effort_by: None,
            iteration_estimate: None,
        };
        assert_eq!(plan(&model, &cfg, &req, &mut rng).unwrap_err(), PlanError::DeadlineExceeded);
        let gone = AtomicBool::new(true);
        let req = PlanRequest { deadline: None, abandoned: Some(&gone), ..req };
        assert_eq!(plan(&model, &cfg, &req, &mut rng).unwrap_err(), PlanError::Abandoned);
    }
}
