//! The five MuJoCo environments of Gymnasium 1.4.0 (`*-v5`, default arguments) on MuJoCo 3.17.0
//! through mujoco-rs, loading the MJCF files that the installed `gymnasium` package ships.
//!
//! One struct serves all five: they share Gymnasium's `MujocoEnv` mechanics (set ctrl, step the
//! model `frame_skip` times, read the state) and differ only in observation, reward, termination
//! and reset noise, which `Kind` selects. Float details follow
//! `shared/reference/gymnasium-envs.md`: the control cost is a float32 computation on the raw
//! (unclamped) action, as numpy does it on the float32 action array; norms are OpenBLAS's fused
//! dot product. With the same libmujoco binary as Gymnasium's (build.rs installs the wheel's)
//! everything is bit-for-bit equal, which `tests/gym_parity.rs` checks.

use std::path::{Path, PathBuf};
use std::sync::{Arc, Once};

use mujoco_rs::prelude::*;

use crate::rng::NumpyGenerator;
use crate::{Env, StepResult};

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Kind {
    InvertedPendulum,
    Reacher,
    Pusher,
    Swimmer,
    HalfCheetah,
}

struct Spec {
    id: &'static str,
    xml: &'static str,
    kind: Kind,
    frame_skip: usize,
    max_episode_steps: u64,
    obs_dim: usize,
}

const SPECS: [Spec; 5] = [
    Spec { id: "InvertedPendulum-v5", xml: "inverted_pendulum.xml", kind: Kind::InvertedPendulum, frame_skip: 2, max_episode_steps: 1000, obs_dim: 4 },
    Spec { id: "Reacher-v5", xml: "reacher.xml", kind: Kind::Reacher, frame_skip: 2, max_episode_steps: 50, obs_dim: 10 },
    Spec { id: "Pusher-v5", xml: "pusher_v5.xml", kind: Kind::Pusher, frame_skip: 5, max_episode_steps: 100, obs_dim: 23 },
    Spec { id: "Swimmer-v5", xml: "swimmer.xml", kind: Kind::Swimmer, frame_skip: 4, max_episode_steps: 1000, obs_dim: 8 },
    Spec { id: "HalfCheetah-v5", xml: "half_cheetah.xml", kind: Kind::HalfCheetah, frame_skip: 5, max_episode_steps: 1000, obs_dim: 17 },
];

/// The MuJoCo env ids, in `make`'s order.
pub const IDS: [&str; 5] = ["InvertedPendulum-v5", "Reacher-v5", "Pusher-v5", "Swimmer-v5", "HalfCheetah-v5"];

/// Where the gymnasium package's MJCF files are: `GPMPC_GYM_ASSETS` at run time if set, else
/// the venv that build.rs installed (re-installed with `scripts/setup-venv.sh` if it has gone).
pub fn assets_dir() -> Result<PathBuf, String> {
    if let Ok(dir) = std::env::var("GPMPC_GYM_ASSETS") {
        return Ok(PathBuf::from(dir));
    }
    let dir = PathBuf::from(env!("GPMPC_GYM_ASSETS"));
    if !dir.is_dir() {
        let setup = Path::new(env!("GPMPC_REPO_ROOT")).join("scripts/setup-venv.sh");
        let status = std::process::Command::new("bash").arg(&setup).status().map_err(|e| format!("cannot run {}: {e}", setup.display()))?;
        if !status.success() || !dir.is_dir() {
            return Err(format!("gymnasium's MuJoCo assets are missing at {} and {} did not restore them", dir.display(), setup.display()));
        }
    }
    Ok(dir)
}

static LOG_HANDLER: Once = Once::new();

fn on_mujoco_message(message: &MjLogMessage) {
    match message.level() {
        MjtLogLevel::mjLOG_WARNING | MjtLogLevel::mjLOG_ERROR => {
            tracing::warn!(target: "mujoco", "{}", message.subject())
        }
        _ => tracing::debug!(target: "mujoco", "{}", message.subject()),
    }
}

/// MuJoCo's default handler appends warnings to `MUJOCO_LOG.TXT` in the working directory
/// (half_cheetah.xml's `settotalmass` deprecation on every load); route them to tracing.
fn install_log_handler() {
    // SAFETY: runs before this process creates any MuJoCo model (every model is created through
    // `MujocoEnv::new`, which calls this first; `Once` makes concurrent callers wait).
    LOG_HANDLER.call_once(|| unsafe { set_log_handler(on_mujoco_message) });
}

/// `sqrt(dot(v, v))` as numpy's `np.linalg.norm` computes it on this CPU: OpenBLAS's ddot, whose
/// tail loop (every vector here is shorter than its 16-element block) is a fused multiply-add
/// chain in the kernels OpenBLAS picks on AVX-512 CPUs (SkylakeX and later) and a multiply then
/// an add per element in the Haswell/Zen kernels it picks without AVX-512: the two differ in the
/// last bit of some rewards. Other architectures are not checked against Gymnasium; they take
/// the fused chain.
fn norm(v: &[f64]) -> f64 {
    let acc = if ddot_is_fused() { v[1..].iter().fold(v[0] * v[0], |acc, &x| x.mul_add(x, acc)) } else { v.iter().fold(0.0, |acc, &x| acc + x * x) };
    acc.sqrt()
}

fn ddot_is_fused() -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        std::arch::is_x86_feature_detected!("avx512f")
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        true
    }
}

/// `np.square(a).sum()` on the float32 action: squares and a left-to-right sum in float32
/// (numpy's pairwise sum equals that for fewer than 8 elements).
fn sum_sq_f32(a: &[f32]) -> f32 {
    a.iter().fold(0.0f32, |s, &x| s + x * x)
}

fn sub3(a: &[f64; 3], b: &[f64; 3]) -> [f64; 3] {
    [a[0] - b[0], a[1] - b[1], a[2] - b[2]]
}

pub struct MujocoEnv {
    spec: &'static Spec,
    data: MjData<Arc<MjModel>>,
    nq: usize,
    nv: usize,
    nu: usize,
    dt: f64,
    init_qpos: Vec<f64>,
    init_qvel: Vec<f64>,
    ctrl_low: Vec<f32>,
    ctrl_high: Vec<f32>,
    /// Body ids read by observations and rewards: Reacher (fingertip, target), Pusher
    /// (tips_arm, object, goal).
    bodies: [usize; 3],
    rng: NumpyGenerator,
    elapsed_steps: u64,
    was_reset: bool,
}

impl MujocoEnv {
    /// `gymnasium.make(id)` for one of [`IDS`].
    pub fn new(id: &str) -> Result<Self, String> {
        let spec = SPECS.iter().find(|s| s.id == id).ok_or_else(|| format!("not a MuJoCo env id: {id:?}"))?;
        install_log_handler();
        let path = assets_dir()?.join(spec.xml);
        let model = MjModel::from_xml(&path).map_err(|e| format!("loading {}: {e}", path.display()))?;
        let model = Arc::new(model);
        let data = MjData::new(model.clone());
        let m = model.ffi();
        let (nq, nv, nu) = (m.nq as usize, m.nv as usize, m.nu as usize);
        // Gymnasium: `dt = model.opt.timestep * frame_skip`, an f64 product.
        let dt = m.opt.timestep * spec.frame_skip as f64;
        // The action space is Box(ctrlrange) in float32 (MujocoEnv._set_action_space).
        let range = model.actuator_ctrlrange();
        let ctrl_low = range.iter().map(|r| r[0] as f32).collect();
        let ctrl_high = range.iter().map(|r| r[1] as f32).collect();
        let body = |name: &str| model.name_to_id(MjtObjBase::mjOBJ_BODY, name).ok_or_else(|| format!("{}: no body {name:?}", spec.xml));
        let bodies = match spec.kind {
            Kind::Reacher => [body("fingertip")?, body("target")?, 0],
            Kind::Pusher => [body("tips_arm")?, body("object")?, body("goal")?],
            _ => [0; 3],
        };
        let init_qpos = data.qpos().to_vec();
        let init_qvel = data.qvel().to_vec();
        Ok(MujocoEnv {
            spec,
            data,
            nq,
            nv,
            nu,
            dt,
            init_qpos,
            init_qvel,
            ctrl_low,
            ctrl_high,
            bodies,
            rng: NumpyGenerator::new(rand::random()),
            elapsed_steps: 0,
            was_reset: false,
        })
    }

    /// `env.unwrapped.dt`: simulated seconds per `step`.
    pub fn dt(&self) -> f64 {
        self.dt
    }

    pub fn qpos(&self) -> &[f64] {
        self.data.qpos()
    }

    pub fn qvel(&self) -> &[f64] {
        self.data.qvel()
    }

    fn uniform_vec(&mut self, low: f64, high: f64, n: usize) -> Vec<f64> {
        (0..n).map(|_| self.rng.uniform(low, high)).collect()
    }

    /// `MujocoEnv.set_state`: write qpos/qvel, then `mj_forward`.
    fn set_state(&mut self, qpos: &[f64], qvel: &[f64]) {
        self.data.qpos_mut().copy_from_slice(qpos);
        self.data.qvel_mut().copy_from_slice(qvel);
        self.data.forward();
    }

    /// `reset_model()` of each env: the draws in Gymnasium's order (the order decides the state).
    fn reset_model(&mut self) {
        let (nq, nv) = (self.nq, self.nv);
        let add = |a: &[f64], b: Vec<f64>| -> Vec<f64> { a.iter().zip(b).map(|(x, y)| x + y).collect() };
        match self.spec.kind {
            Kind::InvertedPendulum => {
                // init + U(-0.01, 0.01): numpy adds the draw array to init (draw + init for
                // qvel, init + draw for qpos; addition commutes bitwise).
                let dq = self.uniform_vec(-0.01, 0.01, nq);
                let qpos = add(&self.init_qpos.clone(), dq);
                let dv = self.uniform_vec(-0.01, 0.01, nv);
                let qvel = add(&self.init_qvel.clone(), dv);
                self.set_state(&qpos, &qvel);
            }
            Kind::Reacher => {
                let dq = self.uniform_vec(-0.1, 0.1, nq);
                let mut qpos = add(&self.init_qpos.clone(), dq);
                let goal = loop {
                    let g = self.uniform_vec(-0.2, 0.2, 2);
                    if norm(&g) < 0.2 {
                        break g;
                    }
                };
                qpos[nq - 2..].copy_from_slice(&goal);
                let dv = self.uniform_vec(-0.005, 0.005, nv);
                let mut qvel = add(&self.init_qvel.clone(), dv);
                qvel[nv - 2..].fill(0.0);
                self.set_state(&qpos, &qvel);
            }
            Kind::Pusher => {
                let mut qpos = self.init_qpos.clone();
                let cyl = loop {
                    let c = [self.rng.uniform(-0.3, 0.0), self.rng.uniform(-0.2, 0.2)];
                    if norm(&c) > 0.17 {
                        break c;
                    }
                };
                qpos[nq - 4..nq - 2].copy_from_slice(&cyl);
                qpos[nq - 2..].fill(0.0);
                let dv = self.uniform_vec(-0.005, 0.005, nv);
                let mut qvel = add(&self.init_qvel.clone(), dv);
                qvel[nv - 4..].fill(0.0);
                self.set_state(&qpos, &qvel);
            }
            Kind::Swimmer => {
                let dq = self.uniform_vec(-0.1, 0.1, nq);
                let qpos = add(&self.init_qpos.clone(), dq);
                let dv = self.uniform_vec(-0.1, 0.1, nv);
                let qvel = add(&self.init_qvel.clone(), dv);
                self.set_state(&qpos, &qvel);
            }
            Kind::HalfCheetah => {
                let dq = self.uniform_vec(-0.1, 0.1, nq);
                let qpos = add(&self.init_qpos.clone(), dq);
                let dv: Vec<f64> = (0..nv).map(|_| 0.1 * self.rng.standard_normal()).collect();
                let qvel = add(&self.init_qvel.clone(), dv);
                self.set_state(&qpos, &qvel);
            }
        }
    }

    fn observation(&self) -> Vec<f64> {
        let qpos = self.data.qpos();
        let qvel = self.data.qvel();
        match self.spec.kind {
            Kind::InvertedPendulum => vec![qpos[0], qpos[1], qvel[0], qvel[1]],
            Kind::Reacher => {
                let xpos = self.data.xpos();
                let d = sub3(&xpos[self.bodies[0]], &xpos[self.bodies[1]]);
                vec![qpos[0].cos(), qpos[1].cos(), qpos[0].sin(), qpos[1].sin(), qpos[2], qpos[3], qvel[0], qvel[1], d[0], d[1]]
            }
            Kind::Pusher => {
                let xpos = self.data.xpos();
                let mut o = Vec::with_capacity(23);
                o.extend_from_slice(&qpos[..7]);
                o.extend_from_slice(&qvel[..7]);
                for &b in &self.bodies {
                    o.extend_from_slice(&xpos[b]);
                }
                o
            }
            Kind::Swimmer => {
                let mut o = qpos[2..].to_vec();
                o.extend_from_slice(qvel);
                o
            }
            Kind::HalfCheetah => {
                let mut o = qpos[1..].to_vec();
                o.extend_from_slice(qvel);
                o
            }
        }
    }
}

impl Env for MujocoEnv {
    fn id(&self) -> &str {
        self.spec.id
    }
    fn observation_dim(&self) -> usize {
        self.spec.obs_dim
    }
    fn action_dim(&self) -> usize {
        self.nu
    }
    fn action_low(&self) -> Vec<f32> {
        self.ctrl_low.clone()
    }
    fn action_high(&self) -> Vec<f32> {
        self.ctrl_high.clone()
    }
    fn max_episode_steps(&self) -> u64 {
        self.spec.max_episode_steps
    }
    fn dt(&self) -> f64 {
        self.dt
    }
    fn mujoco_state(&self) -> Option<(Vec<f64>, Vec<f64>)> {
        Some((self.qpos().to_vec(), self.qvel().to_vec()))
    }

    fn reset(&mut self, seed: Option<u64>) -> Vec<f64> {
        if let Some(seed) = seed {
            self.rng = NumpyGenerator::new(seed);
        }
        self.data.reset();
        self.reset_model();
        self.elapsed_steps = 0;
        self.was_reset = true;
        self.observation()
    }

    fn step(&mut self, action: &[f32]) -> StepResult {
        assert!(self.was_reset, "{}: reset() must be called before step()", self.spec.id);
        assert_eq!(action.len(), self.nu, "{}: action must have {} elements, got {}", self.spec.id, self.nu, action.len());
        let x_before = self.data.qpos()[0];
        // No clipping here, as in Gymnasium: MuJoCo clamps ctrl to ctrlrange itself.
        for (c, &a) in self.data.ctrl_mut().iter_mut().zip(action) {
            *c = f64::from(a);
        }
        for _ in 0..self.spec.frame_skip {
            self.data.step();
        }
        // Gymnasium also calls mj_rnePostConstraint here; it only fills cacc/cfrc_*, which
        // neither these envs nor the next step read (the parity test compares the full
        // qpos/qvel stream without it), so it is skipped: 5-10% of a Reacher step.
        let obs = self.observation();
        let (reward, terminated) = match self.spec.kind {
            Kind::InvertedPendulum => {
                let terminated = !obs.iter().all(|x| x.is_finite()) || obs[1].abs() > 0.2;
                (if terminated { 0.0 } else { 1.0 }, terminated)
            }
            Kind::Reacher => {
                let xpos = self.data.xpos();
                let d = sub3(&xpos[self.bodies[0]], &xpos[self.bodies[1]]);
                let dist = -norm(&d) * 1.0;
                let ctrl = -sum_sq_f32(action) * 1.0f32;
                (dist + f64::from(ctrl), false)
            }
            Kind::Pusher => {
                let xpos = self.data.xpos();
                let near = -norm(&sub3(&xpos[self.bodies[1]], &xpos[self.bodies[0]])) * 0.5;
                let dist = -norm(&sub3(&xpos[self.bodies[1]], &xpos[self.bodies[2]])) * 1.0;
                let ctrl = -sum_sq_f32(action) * (0.1f64 as f32);
                (dist + f64::from(ctrl) + near, false)
            }
            Kind::Swimmer | Kind::HalfCheetah => {
                let weight = if self.spec.kind == Kind::Swimmer { 1e-4f64 } else { 0.1 };
                let x_velocity = (self.data.qpos()[0] - x_before) / self.dt;
                let forward = 1.0 * x_velocity;
                let ctrl = (weight as f32) * sum_sq_f32(action);
                (forward - f64::from(ctrl), false)
            }
        };
        self.elapsed_steps += 1;
        StepResult { observation: obs, reward, terminated, truncated: self.elapsed_steps >= self.spec.max_episode_steps }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_env_loads_with_the_documented_shapes() {
        // (id, nq, nu, obs dim, dt, action high)
        let want = [
            ("InvertedPendulum-v5", 2, 1, 4, 0.04, 3.0f32),
            ("Reacher-v5", 4, 2, 10, 0.02, 1.0),
            ("Pusher-v5", 11, 7, 23, 0.05, 2.0),
            ("Swimmer-v5", 5, 2, 8, 0.04, 1.0),
            ("HalfCheetah-v5", 9, 6, 17, 0.05, 1.0),
        ];
        for (id, nq, nu, obs, dt, high) in want {
            let mut env = MujocoEnv::new(id).unwrap();
            assert_eq!((env.nq, env.nu, env.observation_dim()), (nq, nu, obs), "{id}");
            assert!((env.dt() - dt).abs() < 1e-12, "{id} dt {}", env.dt());
            assert!(env.action_high().iter().all(|&h| h == high), "{id}");
            assert_eq!(env.reset(Some(0)).len(), obs);
            assert_eq!(env.step(&vec![0.0; nu]).observation.len(), obs);
        }
    }

    #[test]
    fn half_cheetah_load_leaves_no_mujoco_log_file() {
        let dir = std::env::current_dir().unwrap();
        let log = dir.join("MUJOCO_LOG.TXT");
        let before = std::fs::metadata(&log).map(|m| m.len()).ok();
        MujocoEnv::new("HalfCheetah-v5").unwrap();
        assert_eq!(std::fs::metadata(&log).map(|m| m.len()).ok(), before);
    }

    #[test]
    fn inverted_pendulum_terminates_when_the_pole_falls() {
        let mut env = MujocoEnv::new("InvertedPendulum-v5").unwrap();
        env.reset(Some(3));
        let mut t = 0;
        loop {
            let r = env.step(&[3.0]);
            t += 1;
            if r.terminated {
                assert_eq!(r.reward, 0.0);
                assert!(r.observation[1].abs() > 0.2);
                break;
            }
            assert_eq!(r.reward, 1.0);
            assert!(t < 1000, "pole never fell under full push");
        }
    }

    #[test]
    fn control_cost_uses_the_unclamped_action() {
        let mut a = MujocoEnv::new("HalfCheetah-v5").unwrap();
        let mut b = MujocoEnv::new("HalfCheetah-v5").unwrap();
        a.reset(Some(5));
        b.reset(Some(5));
        let ra = a.step(&[1.0; 6]);
        let rb = b.step(&[3.0; 6]);
        assert_eq!(ra.observation, rb.observation);
        // ctrl cost 0.1 * 6 * a^2: 0.6 vs 5.4.
        assert!(((ra.reward - rb.reward) - 4.8).abs() < 1e-5);
    }

    #[test]
    #[should_panic(expected = "action must have 2 elements")]
    fn a_wrong_action_length_panics() {
        let mut env = MujocoEnv::new("Reacher-v5").unwrap();
        env.reset(Some(0));
        env.step(&[0.0; 3]);
    }
}
