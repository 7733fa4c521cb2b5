//! `sim-bridge rollout`: replays an action file through one env, no server, and writes what
//! the env returns as JSON lines, for checking the envs against Gymnasium (or anything else).

use std::io::{BufRead, BufWriter, Write};
use std::path::Path;

use anyhow::{bail, Context};
use serde_json::json;

/// One action line: a JSON array of numbers. Parsed by hand with Rust's correctly rounded
/// `f32::from_str` because serde_json's default float parsing is not correctly rounded, and an
/// action must reach the env exactly as written.
fn parse_action(line: &str, lineno: usize, dim: usize) -> anyhow::Result<Vec<f32>> {
    let body =
        line.trim().strip_prefix('[').and_then(|l| l.strip_suffix(']')).with_context(|| format!("actions line {lineno}: expected a JSON array of numbers"))?;
    let action: Vec<f32> = if body.trim().is_empty() {
        Vec::new()
    } else {
        body.split(',')
            .map(str::trim)
            .map(|x| x.parse::<f32>().with_context(|| format!("actions line {lineno}: {x:?} is not a number")))
            .collect::<anyhow::Result<_>>()?
    };
    if action.len() != dim {
        bail!("actions line {lineno}: {} values, the env takes {dim}", action.len());
    }
    Ok(action)
}

/// Replays `actions` into `out`. Writing to stdout (`--out -`), a reader that goes away
/// (`| head`) ends the replay there, with success: it has read all it wanted.
pub fn run(env_id: &str, seed: u64, actions: &Path, out: &Path) -> anyhow::Result<()> {
    match replay(env_id, seed, actions, out) {
        Err(e) if out.as_os_str() == "-" && crate::output::is_broken_pipe(&e) => Ok(()),
        result => result,
    }
}

fn replay(env_id: &str, seed: u64, actions: &Path, out: &Path) -> anyhow::Result<()> {
    let mut env = gpmpc_envs::make(env_id).map_err(anyhow::Error::msg)?;
    let input: Box<dyn BufRead> = if actions.as_os_str() == "-" {
        Box::new(std::io::stdin().lock())
    } else {
        Box::new(std::io::BufReader::new(std::fs::File::open(actions).with_context(|| format!("opening {}", actions.display()))?))
    };
    let mut output: Box<dyn Write> = if out.as_os_str() == "-" {
        Box::new(BufWriter::new(std::io::stdout().lock()))
    } else {
        Box::new(BufWriter::new(std::fs::File::create(out).with_context(|| format!("creating {}", out.display()))?))
    };
    // serde_json prints f64 as the shortest decimal that parses back to the same bits.
    let with_state = |mut line: serde_json::Value, env: &dyn gpmpc_envs::Env| {
        if let Some((qpos, qvel)) = env.mujoco_state() {
            line["qpos"] = json!(qpos);
            line["qvel"] = json!(qvel);
        }
        line
    };
    let mut episode = 0u64;
    let mut t = 0u64;
    let obs = env.reset(Some(seed));
    writeln!(output, "{}", with_state(json!({"episode": 0, "reset": obs}), env.as_ref()))?;
    let mut need_reset = false;
    for (i, line) in input.lines().enumerate() {
        let line = line?;
        if line.trim().is_empty() {
            continue;
        }
        let action = parse_action(&line, i + 1, env.action_dim())?;
        if need_reset {
            episode += 1;
            t = 0;
            let obs = env.reset(None);
            writeln!(output, "{}", with_state(json!({"episode": episode, "reset": obs}), env.as_ref()))?;
        }
        let r = env.step(&action);
        let line = json!({
            "episode": episode,
            "t": t,
            "obs": r.observation,
            "reward": r.reward,
            "terminated": r.terminated,
            "truncated": r.truncated,
        });
        writeln!(output, "{}", with_state(line, env.as_ref()))?;
        t += 1;
        need_reset = r.terminated || r.truncated;
    }
    output.flush()?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn action_lines_parse_exactly_and_name_the_line() {
        assert_eq!(parse_action("[0.1, -3, 2e-1]", 1, 3).unwrap(), vec![0.1f32, -3.0, 0.2]);
        let e = parse_action("[0.1]", 7, 2).unwrap_err().to_string();
        assert!(e.contains("line 7") && e.contains("takes 2"), "{e}");
        let e = parse_action("0.1, 0.2", 3, 2).unwrap_err().to_string();
        assert!(e.contains("line 3"), "{e}");
        let e = parse_action("[0.1, x]", 4, 2).unwrap_err().to_string();
        assert!(e.contains("line 4") && e.contains("\"x\""), "{e}");
    }
}
