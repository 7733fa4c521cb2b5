//! Pendulum-v1 as `gymnasium.make("Pendulum-v1")` (Gymnasium 1.4.0, default g = 10.0) computes
//! it, including the float32/float64 mix that numpy's promotion rules produce, so that
//! observations and rewards agree bit for bit with Gymnasium's.

use crate::rng::NumpyGenerator;
use crate::{Env, StepResult};
use std::f64::consts::PI;

extern "C" {
    // glibc's libm, which numpy's scalar `**` calls; it is not always equal to x*x.
    fn pow(x: f64, y: f64) -> f64;
    fn powf(x: f32, y: f32) -> f32;
}

const MAX_SPEED: f64 = 8.0;
const MAX_TORQUE: f32 = 2.0;
const DT: f64 = 0.05;
const G: f64 = 10.0;
const M: f64 = 1.0;
const L: f64 = 1.0;
const MAX_EPISODE_STEPS: u64 = 200;

fn square(x: f64) -> f64 {
    // black_box keeps LLVM from rewriting pow(x, 2.0) into x*x.
    unsafe { pow(x, std::hint::black_box(2.0)) }
}

fn square_f32(x: f32) -> f32 {
    unsafe { powf(x, std::hint::black_box(2.0)) }
}

/// numpy's float `%` (floor-mod, result takes the sign of `b`).
pub fn floor_mod(a: f64, b: f64) -> f64 {
    let mut m = a % b;
    if m != 0.0 {
        if (b < 0.0) != (m < 0.0) {
            m += b;
        }
    } else {
        m = 0.0f64.copysign(b);
    }
    m
}

/// Gymnasium's `angle_normalize`: `((x + pi) % (2 * pi)) - pi`.
pub fn angle_normalize(x: f64) -> f64 {
    floor_mod(x + PI, 2.0 * PI) - PI
}

pub struct Pendulum {
    rng: NumpyGenerator,
    /// (th, thdot); None until the first reset, as Gymnasium's OrderEnforcing requires one.
    state: Option<(f64, f64)>,
    elapsed_steps: u64,
}

impl Default for Pendulum {
    fn default() -> Self {
        Self::new()
    }
}

impl Pendulum {
    pub fn new() -> Self {
        // An unseeded Gymnasium env draws its seed from OS entropy; any seed serves here.
        Pendulum { rng: NumpyGenerator::new(rand::random()), state: None, elapsed_steps: 0 }
    }

    /// (th, thdot) in float64, th not wrapped.
    pub fn state(&self) -> Option<(f64, f64)> {
        self.state
    }

    fn observation(th: f64, thdot: f64) -> [f32; 3] {
        [th.cos() as f32, th.sin() as f32, thdot as f32]
    }

    /// The Gymnasium-shaped reset, with the float32 observation.
    pub fn reset_f32(&mut self, seed: Option<u64>) -> [f32; 3] {
        if let Some(seed) = seed {
            self.rng = NumpyGenerator::new(seed);
        }
        // uniform(low=[-pi,-1], high=[pi,1]): one draw per element, in order.
        let th = self.rng.uniform(-PI, PI);
        let thdot = self.rng.uniform(-1.0, 1.0);
        self.state = Some((th, thdot));
        self.elapsed_steps = 0;
        Self::observation(th, thdot)
    }

    /// One step with the float32 observation; returns (obs, reward, truncated).
    pub fn step_f32(&mut self, action: f32) -> ([f32; 3], f64, bool) {
        let (th, thdot) = self.state.expect("Pendulum-v1: reset() must be called before step()");
        let u = action.clamp(-MAX_TORQUE, MAX_TORQUE);
        // u is np.float32, so (NEP 50) both u-terms stay float32 until they meet a float64;
        // the Python constant is rounded to float32 from its float64 value.
        let torque_cost = (0.001f64 as f32) * square_f32(u);
        let costs = square(angle_normalize(th)) + 0.1 * square(thdot) + f64::from(torque_cost);
        let torque_acc = f64::from(((3.0 / (M * L * L)) as f32) * u);
        let newthdot = thdot + (3.0 * G / (2.0 * L) * th.sin() + torque_acc) * DT;
        let newthdot = newthdot.clamp(-MAX_SPEED, MAX_SPEED);
        let newth = th + newthdot * DT;
        self.state = Some((newth, newthdot));
        // TimeLimit keeps counting past the limit, so truncated stays true if stepped on.
        self.elapsed_steps += 1;
        (Self::observation(newth, newthdot), -costs, self.elapsed_steps >= MAX_EPISODE_STEPS)
    }
}

impl Env for Pendulum {
    fn id(&self) -> &str {
        "Pendulum-v1"
    }
    fn observation_dim(&self) -> usize {
        3
    }
    fn action_dim(&self) -> usize {
        1
    }
    fn action_low(&self) -> Vec<f32> {
        vec![-MAX_TORQUE]
    }
    fn action_high(&self) -> Vec<f32> {
        vec![MAX_TORQUE]
    }
    fn max_episode_steps(&self) -> u64 {
        MAX_EPISODE_STEPS
    }
    fn dt(&self) -> f64 {
        DT
    }
    fn reset(&mut self, seed: Option<u64>) -> Vec<f64> {
        self.reset_f32(seed).iter().map(|&x| f64::from(x)).collect()
    }
    fn step(&mut self, action: &[f32]) -> StepResult {
        assert_eq!(action.len(), 1, "Pendulum-v1: action must have 1 element, got {}", action.len());
        let (obs, reward, truncated) = self.step_f32(action[0]);
        StepResult { observation: obs.iter().map(|&x| f64::from(x)).collect(), reward, terminated: false, truncated }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn floor_mod_follows_numpy_sign_rules() {
        assert_eq!(floor_mod(-1.0, 2.0 * PI), 2.0 * PI - 1.0);
        assert_eq!(floor_mod(1.0, -3.0), -2.0);
        assert_eq!(floor_mod(7.0, 3.0), 1.0);
        let z = floor_mod(-4.0, 2.0);
        assert!(z == 0.0 && z.is_sign_positive());
        let z = floor_mod(4.0, -2.0);
        assert!(z == 0.0 && z.is_sign_negative());
    }

    #[test]
    fn angle_normalize_wraps_negative_angles() {
        // np.float64: ((-4.0 + pi) % (2*pi)) - pi
        assert_eq!(angle_normalize(-4.0), 2.2831853071795862);
        assert_eq!(angle_normalize(-PI), -PI);
        assert_eq!(angle_normalize(-0.5), -0.5);
        for k in -20..=20 {
            let a = angle_normalize(k as f64 * 0.7);
            assert!((-PI..PI).contains(&a), "{k}: {a}");
        }
    }

    #[test]
    fn out_of_range_actions_are_clipped() {
        for (a, clipped) in [(5.0f32, 2.0f32), (-3.5, -2.0), (f32::INFINITY, 2.0)] {
            let mut e1 = Pendulum::new();
            let mut e2 = Pendulum::new();
            e1.reset_f32(Some(7));
            e2.reset_f32(Some(7));
            assert_eq!(e1.step_f32(a), e2.step_f32(clipped), "action {a}");
        }
    }

    #[test]
    fn speed_is_limited() {
        let mut e = Pendulum::new();
        e.reset_f32(Some(3));
        // Constant torque cannot beat gravity (3*2 < 15); pumping energy spins it up.
        let mut hit_limit = false;
        for _ in 0..400 {
            let thdot = e.state().unwrap().1;
            let (obs, _, _) = e.step_f32(if thdot >= 0.0 { 5.0 } else { -5.0 });
            assert!(obs[2].abs() <= 8.0);
            hit_limit |= e.state().unwrap().1.abs() == 8.0;
        }
        assert!(hit_limit);
    }

    #[test]
    fn truncates_at_step_200_and_reset_clears_it() {
        let mut e = Pendulum::new();
        e.reset(Some(0));
        for t in 1..=200 {
            let r = e.step(&[0.5]);
            assert!(!r.terminated);
            assert_eq!(r.truncated, t == 200, "step {t}");
        }
        assert!(e.step(&[0.0]).truncated);
        e.reset(None);
        assert!(!e.step(&[0.0]).truncated);
    }

    #[test]
    fn seeded_reset_repeats_and_unseeded_continues() {
        let mut e = Pendulum::new();
        let a = e.reset(Some(42));
        let b = e.reset(None);
        let a2 = e.reset(Some(42));
        let b2 = e.reset(None);
        assert_eq!(a, a2);
        assert_eq!(b, b2);
        assert_ne!(a, b);
        // th = 1.721316619099806 (numpy, seed 42), observation holds f32(cos th), f32(sin th).
        let th = 1.721316619099806f64;
        assert_eq!(a[0], f64::from(th.cos() as f32));
        assert_eq!(a[1], f64::from(th.sin() as f32));
    }

    #[test]
    fn reward_uses_the_state_before_the_step() {
        let mut e = Pendulum::new();
        e.reset_f32(Some(1));
        let (th, thdot) = e.state().unwrap();
        let (_, r, _) = e.step_f32(1.0);
        let expect = -(angle_normalize(th).powi(2) + 0.1 * thdot * thdot + 0.001);
        // f32(0.001) differs from 0.001 by about 5e-11.
        assert!((r - expect).abs() < 1e-9, "{r} vs {expect}");
    }

    #[test]
    #[should_panic(expected = "reset() must be called")]
    fn step_before_reset_panics() {
        Pendulum::new().step(&[0.0]);
    }
}
