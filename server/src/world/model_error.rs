//! How well a published model predicts transitions it has not learned from: the one-step and
//! H-step mean squared error of next state and reward, for the MLPs alone and with the GP
//! correction added, the diagnostic that says whether (and where) the correction helps.

use faer::{Mat, MatRef};

use super::correction::CorrectionScratch;
use super::infer::{state_action, MlpScratch};
use super::Snapshot;

/// Mean squared errors over a run of consecutive transitions.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct PredictionError {
    /// Next state from the true state and action, mean over rows and state dimensions.
    pub state_1: f64,
    /// Reward from the true state and action, mean over rows.
    pub reward_1: f64,
    /// State after `horizon` steps rolled through the model from each true start state with
    /// the recorded actions (as the planner rolls), mean over start rows and dimensions.
    pub state_h: f64,
    /// Reward of the last of those steps (predicted from the model's own state).
    pub reward_h: f64,
}

/// The held-out error of the model that planned an episode, on that episode.
#[derive(Debug, Clone, PartialEq)]
pub struct HeldOutError {
    /// Counted episodes measured so far; this is the latest.
    pub episodes: u64,
    pub transitions: u64,
    /// H of the H-step figures: the planning horizon, or the episode's length if shorter.
    pub horizon: usize,
    pub model_version: u64,
    pub mlp: PredictionError,
    /// `None` when the model carried no correction.
    pub corrected: Option<PredictionError>,
}

/// One model step for the rows `x = [s, a]`: next state and reward, corrected if asked and
/// the model has a correction.
fn step(model: &Snapshot, x: MatRef<'_, f32>, corrected: bool, scratch: &mut MlpScratch) -> (Mat<f32>, Mat<f32>) {
    let mut next = model.dynamics.forward(x, scratch);
    let mut reward = model.reward.forward(x, scratch);
    if let (true, Some(c)) = (corrected, &model.correction) {
        c.apply(x, &mut next, &mut reward, &mut CorrectionScratch::default());
    }
    (next, reward)
}

/// Mean over rows of `pred` of the squared difference to `want`'s rows `first..`, columns
/// `cols`.
fn mse(pred: MatRef<'_, f32>, want: MatRef<'_, f32>, first: usize, cols: std::ops::Range<usize>) -> f64 {
    let mut sum = 0.0;
    for i in 0..pred.nrows() {
        for (j, c) in cols.clone().enumerate() {
            sum += (pred[(i, j)] as f64 - want[(first + i, c)] as f64).powi(2);
        }
    }
    sum / (pred.nrows() * cols.len()) as f64
}

/// The errors of `model` on consecutive transitions of one episode: `x` rows `[s, a]`, `y`
/// rows `[s', r]` (as the replay's GP rows), in order. `None` for no rows.
pub fn prediction_error(model: &Snapshot, x: MatRef<'_, f32>, y: MatRef<'_, f32>, horizon: usize, corrected: bool) -> Option<PredictionError> {
    let (n, ds) = (x.nrows(), model.obs_dim);
    let h = horizon.min(n);
    if h == 0 {
        return None;
    }
    let mut scratch = MlpScratch::default();
    let (next, reward) = step(model, x, corrected, &mut scratch);
    let state_1 = mse(next.as_ref(), y, 0, 0..ds);
    let reward_1 = mse(reward.as_ref(), y, 0, ds..ds + 1);
    // Every start row t with t + h <= n, rolled h steps on its own predictions.
    let starts = n - h + 1;
    let mut z = x.subrows(0, starts).subcols(0, ds).to_owned();
    let mut last_reward = Mat::zeros(starts, 1);
    for j in 0..h {
        let xa = state_action(z.as_ref(), x.subrows(j, starts).subcols(ds, x.ncols() - ds));
        (z, last_reward) = step(model, xa.as_ref(), corrected, &mut scratch);
    }
    let state_h = mse(z.as_ref(), y, h - 1, 0..ds);
    let reward_h = mse(last_reward.as_ref(), y, h - 1, ds..ds + 1);
    Some(PredictionError { state_1, reward_1, state_h, reward_h })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::world::correction::Correction;
    use crate::world::infer::{DenseLayer, InferenceMlp, Post};

    /// A one-layer linear net `x -> w x + b` (row-major `w`).
    fn linear(w: &[f32], out: usize, inp: usize, b: Vec<f32>) -> InferenceMlp {
        InferenceMlp { layers: vec![DenseLayer::from_row_major(w, out, inp, b, Post::Identity)] }
    }

    /// A 1-d state, 1-d action model: s' = s + a, r = -s. On the data s' = s + a + 0.5,
    /// r = -s + 1, every prediction misses the state by 0.5 per step, the reward by 1.
    fn tiny() -> Snapshot {
        Snapshot {
            version: 7,
            updates: 0,
            obs_dim: 1,
            act_dim: 1,
            dynamics: linear(&[1.0, 1.0], 1, 2, vec![0.0]),
            reward: linear(&[-1.0, 0.0], 1, 2, vec![0.0]),
            q1: linear(&[0.0, 0.0], 1, 2, vec![0.0]),
            q2: linear(&[0.0, 0.0], 1, 2, vec![0.0]),
            policy: linear(&[0.0], 1, 1, vec![0.0]),
            correction: None,
        }
    }

    #[test]
    fn errors_match_a_hand_computation() {
        // Four transitions: s0 = 0, a = 1, 2, 3, 4; true s' = s + a + 0.5, r = -s + 1.
        let actions = [1.0f32, 2.0, 3.0, 4.0];
        let mut s = 0.0f32;
        let (mut xs, mut ys) = (Vec::new(), Vec::new());
        for a in actions {
            let next = s + a + 0.5;
            xs.push([s, a]);
            ys.push([next, -s + 1.0]);
            s = next;
        }
        let x = Mat::from_fn(4, 2, |i, k| xs[i][k]);
        let y = Mat::from_fn(4, 2, |i, k| ys[i][k]);
        let e = prediction_error(&tiny(), x.as_ref(), y.as_ref(), 2, true).unwrap();
        // One step: state off by 0.5, reward by 1 on every row.
        assert_eq!((e.state_1, e.reward_1), (0.25, 1.0));
        // Two steps from t = 0, 1, 2: the state drifts 0.5 per step -> off by 1.0; the second
        // step's reward is predicted from a state 0.5 low: -(s - 0.5) vs -s + 1 -> off by 0.5.
        assert_eq!((e.state_h, e.reward_h), (1.0, 0.25));
        // A horizon longer than the episode rolls the whole episode once.
        let e4 = prediction_error(&tiny(), x.as_ref(), y.as_ref(), 9, false).unwrap();
        assert_eq!((e4.state_h, e4.reward_h), (4.0, 0.25));
        assert!(prediction_error(&tiny(), x.subrows(0, 0), y.subrows(0, 0), 2, false).is_none());
    }

    /// A correction that learned the missing +0.5 (and +1 of reward) removes the error:
    /// fitted on the residuals of this very data, it must come out near zero.
    #[test]
    fn a_correction_fitted_to_the_residuals_reduces_the_error() {
        use crate::gp::{refit, Kernel, KernelKind, MultiOutputGp, RefitConfig};
        use rand::SeedableRng;
        let mut rng = rand_pcg::Pcg64::seed_from_u64(1);
        let n = 200;
        let x = Mat::from_fn(n, 2, |i, k| if k == 0 { (i as f32 * 0.37).sin() * 2.0 } else { (i as f32 * 0.11).cos() });
        let y = Mat::from_fn(n, 2, |i, k| if k == 0 { x[(i, 0)] + x[(i, 1)] + 0.5 } else { -x[(i, 0)] + 1.0 });
        let residual = Mat::from_fn(n, 2, |_, k| if k == 0 { 0.5f64 } else { 1.0 });
        let x64 = Mat::from_fn(n, 2, |i, k| x[(i, k)] as f64);
        let mut gp = MultiOutputGp::new(Kernel::new(KernelKind::Rbf, 2), 2, 0.01);
        let (cache, _) = refit(&mut gp, x64.as_ref(), residual.as_ref(), &RefitConfig { adam_steps: 5, m_max: 32, ..Default::default() }, &mut rng).unwrap();
        let mut model = tiny();
        model.correction = Some(std::sync::Arc::new(Correction::from_cache(&cache).unwrap()));
        let mlp = prediction_error(&model, x.as_ref(), y.as_ref(), 1, false).unwrap();
        let corrected = prediction_error(&model, x.as_ref(), y.as_ref(), 1, true).unwrap();
        assert!((mlp.state_1 - 0.25).abs() < 1e-6 && (mlp.reward_1 - 1.0).abs() < 1e-6, "{mlp:?}");
        assert!(corrected.state_1 < 0.01 * mlp.state_1 && corrected.reward_1 < 0.01 * mlp.reward_1, "{corrected:?}");
    }
}
