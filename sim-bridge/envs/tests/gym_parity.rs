//! Bit-exact parity of the Rust environments with real Gymnasium 1.4.0: the same seeded
//! resets and action sequences go through both, and every observation, reward and flag (and,
//! for the MuJoCo envs, every qpos/qvel entry) must be identical: exact equality, no tolerance,
//! since the Rust side steps the same libmujoco binary and reproduces numpy's float rules. Builds `<repo>/.venv` with `scripts/setup-venv.sh` first, and fails (never skips)
//! if that is impossible, since a silently skipped parity test proves nothing.

use gpmpc_envs::make;
use rand::{Rng, SeedableRng};
use std::io::Write;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};

fn repo_root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../..").canonicalize().unwrap()
}

fn python() -> PathBuf {
    let root = repo_root();
    let out = Command::new("bash").arg(root.join("scripts/setup-venv.sh")).output().expect("cannot run scripts/setup-venv.sh");
    assert!(
        out.status.success(),
        "scripts/setup-venv.sh failed ({}), the parity test needs Gymnasium:\n{}{}",
        out.status,
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    root.join(".venv/bin/python")
}

/// Exact parse of Python's `float.hex()` output (serde_json's default float parsing is not
/// correctly rounded, so the rollout script sends hex strings).
fn parse_hex_float(s: &str) -> f64 {
    let (neg, body) = match s.strip_prefix('-') {
        Some(b) => (true, b),
        None => (false, s),
    };
    let v = match body {
        "inf" => f64::INFINITY,
        "nan" => f64::NAN,
        _ => {
            let body = body.strip_prefix("0x").unwrap_or_else(|| panic!("bad hex float {s:?}"));
            let (mant, exp) = body.split_once('p').unwrap_or_else(|| panic!("bad hex float {s:?}"));
            let (int_part, frac) = mant.split_once('.').unwrap_or((mant, ""));
            let digits = format!("{int_part}{frac}");
            let m = u64::from_str_radix(&digits, 16).unwrap_or_else(|_| panic!("bad hex float {s:?}"));
            let mut e: i32 = exp.parse::<i32>().unwrap() - 4 * frac.len() as i32;
            // m has at most 53 significant bits, so it converts exactly; scaling by powers of
            // two in steps that stay in the normal range keeps every product exact.
            let mut x = m as f64;
            while e > 0 {
                let k = e.min(1000);
                x *= f64::from_bits(((1023 + k) as u64) << 52);
                e -= k;
            }
            while e < 0 {
                let k = (-e).min(1000);
                x *= f64::from_bits(((1023 - k) as u64) << 52);
                e += k;
            }
            x
        }
    };
    if neg {
        -v
    } else {
        v
    }
}

fn floats(v: &serde_json::Value) -> Vec<f64> {
    v.as_array().unwrap().iter().map(|x| parse_hex_float(x.as_str().unwrap())).collect()
}

fn same(a: f64, b: f64) -> bool {
    a.to_bits() == b.to_bits()
}

/// Pendulum action sequences that cover the clip (|a| up to 5), full-speed spinning (large |th|, the
/// speed limit), calm episodes and truncation at 200 steps, one stepped past it. The spinning
/// ones pump energy by feedback from the Rust env's own state, recorded as a fixed sequence
/// for Gymnasium to replay.
fn pendulum_episodes(env_id: &str, seed: u64) -> Vec<Vec<Vec<f32>>> {
    let mut rng = rand_pcg::Pcg64::seed_from_u64(0xac7_0000 + seed);
    let mut eps = Vec::new();
    let mut env = make(env_id).unwrap();
    for i in 0..4 {
        let mut obs = env.reset(if i == 0 { Some(seed) } else { None });
        let gain: f32 = [5.0, 2.0, 3.5, 2.5][i];
        let ep = (0..200)
            .map(|_| {
                let a = if obs[2] >= 0.0 { gain } else { -gain };
                obs = env.step(&[a]).observation;
                vec![a]
            })
            .collect();
        eps.push(ep);
    }
    for kind in 0..10 {
        let len = match kind {
            3 => 37,
            7 => 210,
            _ => 200,
        };
        let mut hold = 0.0f32;
        let ep = (0..len)
            .map(|t| {
                let a: f32 = match kind {
                    0 | 5 | 8 => rng.random_range(-5.0..5.0),
                    1 => 5.0,
                    2 => -3.0,
                    4 => {
                        if t % 25 == 0 {
                            hold = rng.random_range(-5.0..5.0);
                        }
                        hold
                    }
                    6 => [2.0, -2.0, 0.0, 2.0000002, -1.9999999][t % 5],
                    _ => rng.random_range(-2.0..2.0),
                };
                vec![a]
            })
            .collect();
        eps.push(ep);
    }
    eps
}

/// MuJoCo action sequences: uniform in the box for a whole episode (to truncation, and for the
/// short envs a few steps past it), uniform in 3x the box (MuJoCo clamps, the cost does not),
/// bang-bang at the exact bounds, zeros; InvertedPendulum also gets a balancing feedback
/// episode (recorded from the Rust env's own state) that reaches truncation at 1000 steps
/// instead of terminating, and random episodes that step on past termination.
fn mujoco_episodes(env_id: &str, seed: u64) -> Vec<Vec<Vec<f32>>> {
    let mut rng = rand_pcg::Pcg64::seed_from_u64(0x3a7_0000 + seed);
    let mut env = make(env_id).unwrap();
    let high = env.action_high();
    let n = env.action_dim();
    let max = env.max_episode_steps() as usize;
    let mut uniform =
        |scale: f32, len: usize| -> Vec<Vec<f32>> { (0..len).map(|_| high.iter().map(|&h| rng.random_range(-scale * h..scale * h)).collect()).collect() };
    let mut eps = Vec::new();
    if env_id == "InvertedPendulum-v5" {
        let mut obs = env.reset(Some(seed));
        let ep = (0..max)
            .map(|t| {
                let u = 0.5 * obs[0] + 5.0 * obs[1] + 0.5 * obs[2] + 1.0 * obs[3];
                let a = (u as f32 + 0.01 * ((t % 7) as f32 - 3.0)).clamp(-3.0, 3.0);
                obs = env.step(&[a]).observation;
                vec![a]
            })
            .collect();
        eps.push(ep);
    }
    eps.push(uniform(1.0, if max <= 100 { max + 3 } else { max }));
    eps.push(uniform(3.0, max.min(200)));
    eps.push(
        (0..max.min(120))
            .map(|t| {
                let s = if (t / 10) % 2 == 0 { 1.0 } else { -1.0 };
                high.iter().map(|&h| s * h).collect()
            })
            .collect(),
    );
    eps.push(vec![vec![0.0; n]; max.min(60)]);
    eps
}

fn gym_rollout(python: &Path, env_id: &str, seed: u64, eps: &[Vec<Vec<f32>>]) -> Vec<serde_json::Value> {
    // Widened to f64 so the shortest decimal that serde_json writes names the f32 value exactly
    // (Python parses to f64, then numpy rounds to float32: no double rounding this way).
    let eps: Vec<Vec<Vec<f64>>> = eps.iter().map(|ep| ep.iter().map(|a| a.iter().map(|&x| f64::from(x)).collect()).collect()).collect();
    let req = serde_json::json!({ "env": env_id, "seed": seed, "episodes": eps, "float_format": "hex" });
    let mut child = Command::new(python)
        .arg(repo_root().join("scripts/gym_rollout.py"))
        // MuJoCo's Python side writes warnings to MUJOCO_LOG.TXT in its working directory.
        .current_dir(std::env::temp_dir())
        .stdin(Stdio::piped())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .expect("cannot start .venv/bin/python");
    let mut stdin = child.stdin.take().unwrap();
    let body = serde_json::to_vec(&req).unwrap();
    // Write from a thread: the child may fill its stdout pipe before it has read all input.
    let writer = std::thread::spawn(move || stdin.write_all(&body));
    let out = child.wait_with_output().unwrap();
    writer.join().unwrap().unwrap();
    assert!(out.status.success(), "gym_rollout.py failed:\n{}", String::from_utf8_lossy(&out.stderr));
    String::from_utf8(out.stdout).unwrap().lines().map(|l| serde_json::from_str(l).unwrap()).collect()
}

fn same_vec(a: &[f64], b: &[f64]) -> bool {
    a.len() == b.len() && a.iter().zip(b).all(|(x, y)| same(*x, *y))
}

/// qpos/qvel of a Gymnasium line against the Rust env's, when the line has them.
fn state_mismatch(env: &dyn gpmpc_envs::Env, want: &serde_json::Value) -> Option<String> {
    let (Some(wq), Some(wv)) = (want.get("qpos"), want.get("qvel")) else {
        return env.mujoco_state().map(|_| "gym line has no qpos/qvel".to_string());
    };
    let (q, v) = env.mujoco_state().expect("Gymnasium has a MuJoCo state, the Rust env none");
    let (wq, wv) = (floats(wq), floats(wv));
    if same_vec(&q, &wq) && same_vec(&v, &wv) {
        None
    } else {
        Some(format!("qpos rust {q:?} gym {wq:?} / qvel rust {v:?} gym {wv:?}"))
    }
}

fn check_env(python: &Path, env_id: &str, seeds: &[u64], episodes: fn(&str, u64) -> Vec<Vec<Vec<f32>>>) -> (usize, usize, usize) {
    let mut steps = 0usize;
    let mut resets = 0usize;
    let mut truncations = 0usize;
    let mut terminations = 0usize;
    let mut mismatches: Vec<String> = Vec::new();
    for &seed in seeds {
        let eps = episodes(env_id, seed);
        let lines = gym_rollout(python, env_id, seed, &eps);
        let mut lines = lines.iter();
        let mut env = make(env_id).unwrap();
        for (i, ep) in eps.iter().enumerate() {
            let want = lines.next().expect("rollout ended early");
            assert_eq!(want["episode"], i as u64);
            let got = env.reset(if i == 0 { Some(seed) } else { None });
            let want_obs = floats(&want["reset"]);
            resets += 1;
            if got.len() != want_obs.len() || !got.iter().zip(&want_obs).all(|(a, b)| same(*a, *b)) {
                mismatches.push(format!("seed {seed} ep {i} reset: rust {got:?} gym {want_obs:?}"));
            }
            if let Some(m) = state_mismatch(env.as_ref(), want) {
                mismatches.push(format!("seed {seed} ep {i} reset: {m}"));
            }
            for (t, a) in ep.iter().enumerate() {
                let want = lines.next().expect("rollout ended early");
                assert_eq!((want["episode"].as_u64(), want["t"].as_u64()), (Some(i as u64), Some(t as u64)));
                let r = env.step(a);
                let want_obs = floats(&want["obs"]);
                let want_rew = parse_hex_float(want["reward"].as_str().unwrap());
                let want_term = want["terminated"].as_bool().unwrap();
                let want_trunc = want["truncated"].as_bool().unwrap();
                steps += 1;
                truncations += usize::from(want_trunc);
                terminations += usize::from(want_term);
                if let Some(m) = state_mismatch(env.as_ref(), want) {
                    mismatches.push(format!("seed {seed} ep {i} t {t}: {m}"));
                }
                let obs_ok = r.observation.len() == want_obs.len() && r.observation.iter().zip(&want_obs).all(|(a, b)| same(*a, *b));
                if !obs_ok || !same(r.reward, want_rew) || r.terminated != want_term || r.truncated != want_trunc {
                    mismatches.push(format!(
                        "seed {seed} ep {i} t {t} action {a:?}: rust obs {:?} r {:e} term {} trunc {} | \
                         gym obs {want_obs:?} r {want_rew:e} term {want_term} trunc {want_trunc}",
                        r.observation, r.reward, r.terminated, r.truncated
                    ));
                }
            }
        }
        assert!(lines.next().is_none(), "rollout printed extra lines");
    }
    println!(
        "{env_id}: compared {steps} steps ({terminations} terminated, {truncations} truncated) \
         and {resets} resets over seeds {seeds:?}: {} mismatches",
        mismatches.len()
    );
    assert!(
        mismatches.is_empty(),
        "{} of {steps} steps/resets differ from Gymnasium; first ones:\n{}",
        mismatches.len(),
        mismatches.iter().take(10).cloned().collect::<Vec<_>>().join("\n")
    );
    (steps, terminations, truncations)
}

#[test]
fn hex_float_parser_is_exact() {
    for x in [0.0, -0.0, 1.0, -2.5, 0.1, 1e-310, 5e-324, f64::MAX, f64::MIN_POSITIVE, std::f64::consts::PI] {
        let hex = hexf(x);
        assert!(same(parse_hex_float(&hex), x), "{x:e} via {hex}");
    }
    // Pendulum's reset obs[0] for seed 42, as Python printed both forms.
    assert!(same(parse_hex_float("-0x1.331a540000000p-3"), -0.14995256066322327));
    assert_eq!(parse_hex_float("inf"), f64::INFINITY);
    assert!(parse_hex_float("nan").is_nan());
}

// Python's float.hex layout, for the parser test.
fn hexf(x: f64) -> String {
    let bits = x.to_bits();
    let sign = if bits >> 63 == 1 { "-" } else { "" };
    let exp = ((bits >> 52) & 0x7ff) as i32;
    let frac = bits & ((1 << 52) - 1);
    match (exp, frac) {
        (0, 0) => format!("{sign}0x0.0p+0"),
        (0, _) => format!("{sign}0x0.{frac:013x}p-1022"),
        _ => format!("{sign}0x1.{frac:013x}p{:+}", exp - 1023),
    }
}

#[test]
fn pendulum_matches_gymnasium_bit_for_bit() {
    let python = python();
    check_env(&python, "Pendulum-v1", &[0, 1, 42, 12345], pendulum_episodes);
}

fn check_mujoco(env_id: &str) -> (usize, usize, usize) {
    let python = python();
    let (steps, terminated, truncated) = check_env(&python, env_id, &[0, 1, 42], mujoco_episodes);
    // The sequences must really reach the TimeLimit (and the out-of-box actions must exist).
    assert!(truncated >= 3, "{env_id}: only {truncated} truncated steps compared");
    (steps, terminated, truncated)
}

#[test]
fn inverted_pendulum_matches_gymnasium_bit_for_bit() {
    let (_, terminated, _) = check_mujoco("InvertedPendulum-v5");
    assert!(terminated > 0, "no episode reached termination");
}

#[test]
fn reacher_matches_gymnasium_bit_for_bit() {
    check_mujoco("Reacher-v5");
}

#[test]
fn pusher_matches_gymnasium_bit_for_bit() {
    check_mujoco("Pusher-v5");
}

#[test]
fn swimmer_matches_gymnasium_bit_for_bit() {
    check_mujoco("Swimmer-v5");
}

#[test]
fn half_cheetah_matches_gymnasium_bit_for_bit() {
    check_mujoco("HalfCheetah-v5");
}
