//! `sim-bridge bench-envs`: env steps per second in the sim-bridge beside Gymnasium's own
//! (`scripts/gym_bench.py` in the repo's venv), same protocol on both sides: presampled
//! uniform actions in the action box, reset on terminated or truncated, median of 5 repeats.
//! Rates come from process CPU time, because the machines this runs on are shared (wall-clock
//! rates are printed too).

use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::Instant;

use anyhow::{bail, Context};
use rand::{Rng, SeedableRng};
use serde::Serialize;

use crate::output::outln;

const REPEATS: usize = 5;

#[derive(Serialize)]
struct Row {
    env: String,
    steps: usize,
    rust_steps_per_s_cpu: f64,
    rust_steps_per_s_wall: f64,
    gym_steps_per_s_cpu: f64,
    gym_steps_per_s_wall: f64,
    /// Gymnasium's model stepped bare (ctrl + mj_step only): the bound for any wrapper.
    gym_physics_only_steps_per_s_cpu: Option<f64>,
    speedup_cpu: f64,
}

/// CPU seconds of this whole process (all threads): on a machine shared with other work it
/// counts the measured code's own work, not its waits for a core.
pub(crate) fn process_cpu_seconds() -> f64 {
    let mut ts = libc::timespec { tv_sec: 0, tv_nsec: 0 };
    // SAFETY: clock_gettime writes the timespec it is given; the clock id is a constant.
    unsafe { libc::clock_gettime(libc::CLOCK_PROCESS_CPUTIME_ID, &mut ts) };
    ts.tv_sec as f64 + ts.tv_nsec as f64 * 1e-9
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

fn rust_rate(env_id: &str, steps: usize) -> anyhow::Result<(f64, f64)> {
    let mut cpu = Vec::new();
    let mut wall = Vec::new();
    for r in 0..REPEATS {
        let mut env = gpmpc_envs::make(env_id).map_err(anyhow::Error::msg)?;
        let (lo, hi) = (env.action_low(), env.action_high());
        let mut rng = rand_pcg::Pcg64::seed_from_u64(r as u64);
        let actions: Vec<Vec<f32>> = (0..steps).map(|_| lo.iter().zip(&hi).map(|(&l, &h)| rng.random_range(l..=h)).collect()).collect();
        env.reset(Some(0));
        let (c0, w0) = (process_cpu_seconds(), Instant::now());
        for a in &actions {
            let s = env.step(a);
            if s.terminated || s.truncated {
                env.reset(None);
            }
        }
        cpu.push(process_cpu_seconds() - c0);
        wall.push(w0.elapsed().as_secs_f64());
    }
    Ok((steps as f64 / median(cpu), steps as f64 / median(wall)))
}

fn gym_rates(envs: &[String], steps: usize) -> anyhow::Result<Vec<(f64, f64, Option<f64>)>> {
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("..");
    let setup = Command::new("bash").arg(root.join("scripts/setup-venv.sh")).status().context("running setup-venv.sh")?;
    if !setup.success() {
        bail!("scripts/setup-venv.sh failed; Gymnasium's rate needs the venv");
    }
    let out = Command::new(root.join(".venv/bin/python"))
        .arg(root.join("scripts/gym_bench.py"))
        .arg(steps.to_string())
        .arg(REPEATS.to_string())
        .args(envs)
        // MuJoCo's Python side writes warnings to MUJOCO_LOG.TXT in its working directory.
        .current_dir(std::env::temp_dir())
        .output()
        .context("running scripts/gym_bench.py")?;
    if !out.status.success() {
        bail!("gym_bench.py failed: {}", String::from_utf8_lossy(&out.stderr));
    }
    let mut rates = Vec::new();
    for line in String::from_utf8(out.stdout)?.lines() {
        let v: serde_json::Value = serde_json::from_str(line)?;
        let get = |k: &str| -> Vec<f64> { v[k].as_array().unwrap().iter().map(|x| x.as_f64().unwrap()).collect() };
        let physics = v.get("physics_cpu_s").map(|_| steps as f64 / median(get("physics_cpu_s")));
        rates.push((steps as f64 / median(get("cpu_s")), steps as f64 / median(get("wall_s")), physics));
    }
    if rates.len() != envs.len() {
        bail!("gym_bench.py printed {} rows for {} envs", rates.len(), envs.len());
    }
    Ok(rates)
}

pub fn run(steps: usize, envs: &[String], json: Option<&Path>) -> anyhow::Result<()> {
    let envs: Vec<String> = if envs.is_empty() { gpmpc_envs::KNOWN_IDS.iter().map(|s| s.to_string()).collect() } else { envs.to_vec() };
    if steps == 0 {
        bail!("--steps must be at least 1");
    }
    let gym = gym_rates(&envs, steps)?;
    outln!("{steps} steps per repeat, median of {REPEATS}; steps/s from process CPU time (wall-clock in brackets);");
    outln!("'mj_step alone': Gymnasium's model stepped bare from Python (ctrl + mj_step), no env logic");
    outln!("{:<22} {:>22} {:>22} {:>9} {:>16}", "env", "sim-bridge", "gymnasium", "speedup", "mj_step alone");
    let mut rows = Vec::new();
    for (env, (gym_cpu, gym_wall, physics)) in envs.iter().zip(gym) {
        let (cpu, wall) = rust_rate(env, steps)?;
        outln!(
            "{env:<22} {:>11.0} ({:>8.0}) {:>11.0} ({:>8.0}) {:>8.1}x {:>16}",
            cpu,
            wall,
            gym_cpu,
            gym_wall,
            cpu / gym_cpu,
            physics.map(|p| format!("{p:.0}")).unwrap_or_else(|| "-".into())
        );
        rows.push(Row {
            env: env.clone(),
            steps,
            rust_steps_per_s_cpu: cpu,
            rust_steps_per_s_wall: wall,
            gym_steps_per_s_cpu: gym_cpu,
            gym_steps_per_s_wall: gym_wall,
            gym_physics_only_steps_per_s_cpu: physics,
            speedup_cpu: cpu / gym_cpu,
        });
    }
    if let Some(p) = json {
        if let Some(d) = p.parent() {
            std::fs::create_dir_all(d)?;
        }
        std::fs::write(p, serde_json::to_string_pretty(&rows)?)?;
        outln!("JSON: {}", PathBuf::from(p).display());
    }
    Ok(())
}
