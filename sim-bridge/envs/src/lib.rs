//! Gymnasium 1.4.0 environments reimplemented in Rust so the episode runner needs no Python:
//! each env reproduces `gymnasium.make(id)` (its `TimeLimit` included) bit for bit, seeded
//! resets too: Pendulum-v1 analytically, the `*-v5` MuJoCo envs on MuJoCo 3.17.0. `tests/gym_parity.rs` checks that against a real Gymnasium install.

pub mod mujoco;
pub mod pendulum;
pub mod rng;

pub use mujoco::MujocoEnv;
pub use pendulum::Pendulum;

/// What one `step` returns, as Gymnasium's `(obs, reward, terminated, truncated, info)` minus
/// the info dict.
#[derive(Clone, Debug, PartialEq)]
pub struct StepResult {
    /// Widened to f64 so float32 (Pendulum) and float64 (MuJoCo) observations share a type;
    /// float32 values convert exactly.
    pub observation: Vec<f64>,
    pub reward: f64,
    pub terminated: bool,
    pub truncated: bool,
}

/// A Gymnasium environment as the episode runner drives it.
///
/// `Send` so that a boxed env can move to a worker thread or task.
pub trait Env: Send {
    /// The Gymnasium id, e.g. "Pendulum-v1".
    fn id(&self) -> &str;
    fn observation_dim(&self) -> usize;
    fn action_dim(&self) -> usize;
    fn action_low(&self) -> Vec<f32>;
    fn action_high(&self) -> Vec<f32>;
    /// The `TimeLimit` after which `truncated` is set.
    fn max_episode_steps(&self) -> u64;
    /// `reset(seed=seed)`: re-seeds the env's generator only when a seed is given; with `None`
    /// the stream continues, as in Gymnasium.
    fn reset(&mut self, seed: Option<u64>) -> Vec<f64>;
    /// Panics on a wrong action length or a step before the first reset (Gymnasium raises).
    fn step(&mut self, action: &[f32]) -> StepResult;
    /// Simulated seconds per `step` (`env.unwrapped.dt`).
    fn dt(&self) -> f64;
    /// `(qpos, qvel)` for MuJoCo envs, `None` for the others.
    fn mujoco_state(&self) -> Option<(Vec<f64>, Vec<f64>)> {
        None
    }
}

/// The ids `make` knows.
pub const KNOWN_IDS: &[&str] = &["Pendulum-v1", "InvertedPendulum-v5", "Reacher-v5", "Pusher-v5", "Swimmer-v5", "HalfCheetah-v5"];

/// `gymnasium.make(id)` with default arguments.
pub fn make(id: &str) -> Result<Box<dyn Env>, String> {
    match id {
        "Pendulum-v1" => Ok(Box::new(Pendulum::new())),
        _ if mujoco::IDS.contains(&id) => Ok(Box::new(MujocoEnv::new(id)?)),
        _ => Err(format!("unknown environment id {id:?}; known ids: {}", KNOWN_IDS.join(", "))),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn make_knows_pendulum() {
        let mut env = make("Pendulum-v1").unwrap();
        assert_eq!(env.id(), "Pendulum-v1");
        assert_eq!((env.observation_dim(), env.action_dim()), (3, 1));
        assert_eq!((env.action_low(), env.action_high()), (vec![-2.0], vec![2.0]));
        assert_eq!(env.max_episode_steps(), 200);
        assert_eq!(env.reset(Some(0)).len(), 3);
        assert_eq!(env.step(&[0.0]).observation.len(), 3);
    }

    #[test]
    fn make_rejects_unknown_ids_listing_known_ones() {
        let err = make("CartPole-v1").err().unwrap();
        assert!(err.contains("CartPole-v1") && err.contains("Pendulum-v1"), "{err}");
    }
}
