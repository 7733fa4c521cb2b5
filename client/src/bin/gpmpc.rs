//! `gpmpc`: command-line client of the gpmpc planning service.

use std::process::ExitCode;
use std::time::Duration;

use clap::{Parser, Subcommand};
use gpmpc_client::load::{self, LoadConfig, LoadReport};
use gpmpc_client::proto::{AgentConfig, GpConfig, Mode, OnDeadline, PlanRequest, PlanResponse, PlannerConfig, SessionStatus, SessionSummary};
use gpmpc_client::{code_name, read_ca, ClientError, ConnectOptions, GpmpcClient, SessionSpec};

#[derive(Debug, Parser)]
#[command(name = "gpmpc", version, about = "Client of the gpmpc GP-TD-MPC planning service")]
struct Cli {
    /// Server URL.
    #[arg(long, global = true, env = "GPMPC_SERVER", default_value = "http://127.0.0.1:50051", value_name = "URL")]
    server: String,

    /// Bearer token sent with every call (prefer the environment variable: a flag shows in
    /// the process list).
    #[arg(long, global = true, env = "GPMPC_TOKEN", hide_env_values = true, value_name = "TOKEN")]
    token: Option<String>,

    /// PEM file of the CA that signed the server's TLS certificate (with an https:// URL).
    #[arg(long, global = true, env = "GPMPC_CA_CERT", value_name = "PATH")]
    ca_cert: Option<std::path::PathBuf>,

    /// Name the server's certificate carries, when it is not the URL's host.
    #[arg(long, global = true, value_name = "NAME")]
    tls_domain: Option<String>,

    #[command(subcommand)]
    command: Command,
}

#[derive(Debug, Subcommand)]
enum Command {
    /// Create a session (or, same name and spec, find the existing one) and print its id.
    Create {
        /// 1-128 characters of [A-Za-z0-9._-]; sessions are idempotent by name.
        #[arg(long)]
        name: String,
        #[arg(long, value_name = "N")]
        obs_dim: u32,
        /// Lower action bounds, comma-separated (one per action dimension).
        #[arg(long, value_name = "X,Y,...", allow_hyphen_values = true, value_parser = parse_observation)]
        low: Observation,
        /// Upper action bounds, comma-separated.
        #[arg(long, value_name = "X,Y,...", allow_hyphen_values = true, value_parser = parse_observation)]
        high: Observation,
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// realtime (training runs freely), lockstep (plans wait for the trainer) or frozen
        /// (no training).
        #[arg(long, default_value = "realtime", value_parser = ["realtime", "lockstep", "frozen"])]
        mode: String,
        /// GP correction: none (TD-MPC), rbf, matern12, matern32, matern52, sm, smQ.
        #[arg(long, default_value = "none")]
        kernel: String,
    },
    /// Change what may change while a session serves: its mode and planner settings.
    Update {
        #[arg(long, value_name = "ID")]
        session: String,
        #[arg(long, value_parser = ["realtime", "lockstep", "frozen"])]
        mode: Option<String>,
        #[arg(long, value_name = "N")]
        iterations: Option<u32>,
        #[arg(long, value_name = "N")]
        num_samples: Option<u32>,
        #[arg(long, value_name = "N")]
        num_elites: Option<u32>,
        #[arg(long, value_name = "X")]
        temperature: Option<f32>,
    },
    /// Write the model a session serves to a file (safetensors), for `gpmpc import`.
    Export {
        #[arg(long, value_name = "ID")]
        session: String,
        #[arg(long, value_name = "FILE")]
        out: std::path::PathBuf,
    },
    /// Create a session serving a model file written by `gpmpc export` (frozen) and print
    /// its id.
    Import {
        #[arg(long = "in", value_name = "FILE")]
        input: std::path::PathBuf,
        #[arg(long)]
        name: String,
    },
    /// Delete a session (its trainer stops; with a data directory its files are removed).
    Delete {
        #[arg(long, value_name = "ID")]
        session: String,
    },
    /// List the server's sessions.
    Sessions,
    /// Show the status of one session.
    Status {
        /// Session id.
        #[arg(long, value_name = "ID")]
        session: String,
        /// Print the status as JSON.
        #[arg(long)]
        json: bool,
    },
    /// Plan one action.
    Plan {
        /// Session id.
        #[arg(long, value_name = "ID")]
        session: String,
        /// Comma-separated observation, e.g. `0.1,-0.2,0.3`.
        #[arg(long, value_name = "X,Y,...", allow_hyphen_values = true, value_parser = parse_observation)]
        obs: Observation,
        /// Training behaviour: seed actions, then MPPI with exploration noise.
        #[arg(long)]
        explore: bool,
        /// First step of an episode: drop the warm start.
        #[arg(long)]
        episode_start: bool,
        /// gRPC deadline of the call, in milliseconds.
        #[arg(long, value_name = "N")]
        timeout_ms: Option<u64>,
        /// At the deadline, answer with the best of what MPPI finished instead of
        /// DEADLINE_EXCEEDED (needs --timeout-ms).
        #[arg(long, requires = "timeout_ms")]
        best_effort: bool,
        /// Print the response as JSON.
        #[arg(long)]
        json: bool,
    },
    /// Send Plan requests with random observations from concurrent callers and report
    /// latency and throughput.
    Load {
        /// Session id; repeat it to drive several sessions at once (callers round-robin).
        #[arg(long = "session", value_name = "ID", required = true)]
        sessions: Vec<String>,
        /// Concurrent callers.
        #[arg(long, default_value_t = 1, value_name = "C")]
        concurrency: usize,
        /// Length of the run, e.g. `10s`, `500ms`, `2m`, `1m30s`.
        #[arg(long, default_value = "10s", value_parser = parse_duration)]
        duration: Duration,
        /// gRPC deadline of every call, in milliseconds.
        #[arg(long, value_name = "N")]
        timeout_ms: Option<u64>,
        /// Seed of the random observations.
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// Pause of a caller after a RESOURCE_EXHAUSTED (overload) answer, in milliseconds.
        #[arg(long, default_value_t = 5, value_name = "N")]
        backoff_ms: u64,
        /// Print the report as JSON on stdout.
        #[arg(long)]
        json: bool,
    },
}

/// A parsed `--obs` (a newtype so that clap does not treat it as a repeated argument).
#[derive(Debug, Clone, PartialEq)]
struct Observation(Vec<f32>);

#[tokio::main]
async fn main() -> ExitCode {
    let cli = Cli::parse();
    match run(cli).await {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {}", describe(&e));
            ExitCode::FAILURE
        }
    }
}

async fn run(cli: Cli) -> Result<(), ClientError> {
    let options = ConnectOptions {
        token: cli.token.clone(),
        ca_cert_pem: cli.ca_cert.as_ref().map(read_ca).transpose()?,
        tls_domain: cli.tls_domain.clone(),
        connect_timeout: None,
    };
    let mut client = match GpmpcClient::connect_with(cli.server.clone(), options).await {
        Ok(c) => c,
        Err(ClientError::Transport(e)) => return Err(ClientError::InvalidArgument(format!("cannot connect to {}: {}", cli.server, error_chain(&e)))),
        Err(e) => return Err(e),
    };
    match cli.command {
        Command::Create { name, obs_dim, low, high, seed, mode, kernel } => {
            let mode = mode_named(&mode);
            let config = AgentConfig { mode: mode as i32, gp: Some(GpConfig { kernel: Some(kernel), ..Default::default() }), ..Default::default() };
            let action_dim = low.0.len() as u32;
            let spec = SessionSpec { name, observation_dim: obs_dim, action_dim, action_low: low.0, action_high: high.0, seed, config: Some(config) };
            let created = client.create_session(spec).await?;
            println!("session {} {}", created.session_id, if created.created { "created" } else { "exists" });
        }
        Command::Update { session, mode, iterations, num_samples, num_elites, temperature } => {
            let changes = AgentConfig {
                mode: mode.as_deref().map_or(Mode::Unspecified, mode_named) as i32,
                planner: Some(PlannerConfig { iterations, num_samples, num_elites, temperature, ..Default::default() }),
                ..Default::default()
            };
            let eff = client.update_session(&session, changes).await?;
            println!(
                "session {session}: mode {}, iterations {}, num_samples {}, num_elites {}, temperature {}",
                mode_name(eff.mode),
                eff.iterations,
                eff.num_samples,
                eff.num_elites,
                eff.temperature
            );
        }
        Command::Export { session, out } => {
            let bytes = client.export_model(&session).await?;
            std::fs::write(&out, &bytes).map_err(|e| ClientError::InvalidArgument(format!("writing {}: {e}", out.display())))?;
            println!("session {session}: {} bytes written to {}", bytes.len(), out.display());
        }
        Command::Import { input, name } => {
            let bytes = std::fs::read(&input).map_err(|e| ClientError::InvalidArgument(format!("reading {}: {e}", input.display())))?;
            let created = client.import_model(&name, &bytes).await?;
            println!("{}", created.session_id);
        }
        Command::Delete { session } => {
            client.delete_session(&session).await?;
            println!("session {session} deleted");
        }
        Command::Sessions => {
            let sessions = client.list_sessions().await?;
            print!("{}", sessions_table(&sessions));
        }
        Command::Status { session, json } => {
            let status = client.status(&session).await?;
            if json {
                println!("{}", to_json(&status_json(&status)));
            } else {
                print!("{}", status_text(&status));
            }
        }
        Command::Plan { session, obs, explore, episode_start, timeout_ms, best_effort, json } => {
            let on_deadline = if best_effort { OnDeadline::BestEffort } else { OnDeadline::Error } as i32;
            let req = PlanRequest { session_id: session, observation: obs.0, episode_start, explore, on_deadline, ..Default::default() };
            let resp = client.plan_with(req, timeout_ms.map(Duration::from_millis)).await?;
            if json {
                println!("{}", to_json(&plan_json(&resp)));
            } else {
                print!("{}", plan_text(&resp));
            }
        }
        Command::Load { sessions, concurrency, duration, timeout_ms, seed, backoff_ms, json } => {
            let config = LoadConfig {
                session_ids: sessions,
                concurrency,
                duration,
                timeout: timeout_ms.map(Duration::from_millis),
                seed,
                backoff: Duration::from_millis(backoff_ms),
            };
            if !json {
                eprintln!("running {} caller(s) for {:.1} s against {} ...", concurrency, duration.as_secs_f64(), cli.server);
            }
            let report = load::run(&client, &config).await?;
            if json {
                let text = serde_json::to_string_pretty(&report).map_err(|e| ClientError::InvalidArgument(format!("cannot encode report: {e}")))?;
                println!("{text}");
            } else {
                print!("{}", load_text(&report));
            }
        }
    }
    Ok(())
}

fn describe(e: &ClientError) -> String {
    match e {
        ClientError::Rpc(s) => format!("{}: {}", code_name(s.code()), s.message()),
        ClientError::InvalidArgument(m) => m.clone(),
        ClientError::Transport(t) => error_chain(t),
        other => other.to_string(),
    }
}

fn error_chain(e: &dyn std::error::Error) -> String {
    let mut s = e.to_string();
    let mut src = e.source();
    while let Some(inner) = src {
        let text = inner.to_string();
        if !s.ends_with(&text) {
            s.push_str(": ");
            s.push_str(&text);
        }
        src = inner.source();
    }
    s
}

fn to_json(v: &serde_json::Value) -> String {
    serde_json::to_string_pretty(v).unwrap_or_else(|_| v.to_string())
}

// ---------------------------------------------------------------------------------------
// Parsing

/// Parses a comma-separated list of finite numbers (optionally in `[...]`).
fn parse_observation(s: &str) -> Result<Observation, String> {
    let body = s.trim();
    let body = body.strip_prefix('[').and_then(|b| b.strip_suffix(']')).unwrap_or(body).trim();
    if body.is_empty() {
        return Err("the observation is empty; give comma-separated numbers, e.g. 0.1,0.2,0.3".into());
    }
    body.split(',')
        .enumerate()
        .map(|(i, part)| {
            let part = part.trim();
            if part.is_empty() {
                return Err(format!("element {} is empty (stray comma?)", i + 1));
            }
            match part.parse::<f32>() {
                Ok(x) if x.is_finite() => Ok(x),
                Ok(_) => Err(format!("element {} ({part:?}) is not a finite number", i + 1)),
                Err(_) => Err(format!("element {} ({part:?}) is not a number", i + 1)),
            }
        })
        .collect::<Result<Vec<f32>, String>>()
        .map(Observation)
}

/// Parses a duration such as `10s`, `500ms`, `2m`, `1.5s`, `1m30s`, `250us`, `1h`.
fn parse_duration(s: &str) -> Result<Duration, String> {
    let text = s.trim();
    if text.is_empty() {
        return Err("empty duration; e.g. 10s, 500ms, 2m".into());
    }
    let mut total_ns = 0.0_f64;
    let mut rest = text;
    while !rest.is_empty() {
        let num_len = rest.find(|c: char| !(c.is_ascii_digit() || c == '.')).unwrap_or(rest.len());
        let (num, after) = rest.split_at(num_len);
        if num.is_empty() {
            return Err(format!("invalid duration {text:?}: expected a number at {rest:?}"));
        }
        let value: f64 = num.parse().map_err(|_| format!("invalid duration {text:?}: {num:?} is not a number"))?;
        let unit_len = after.find(|c: char| c.is_ascii_digit() || c == '.').unwrap_or(after.len());
        let (unit, next) = after.split_at(unit_len);
        let scale = match unit.trim() {
            "ns" => 1.0,
            "us" | "µs" => 1e3,
            "ms" => 1e6,
            "s" | "sec" | "secs" => 1e9,
            "m" | "min" | "mins" => 60e9,
            "h" | "hr" | "hrs" => 3600e9,
            "" => return Err(format!("invalid duration {text:?}: missing unit after {num} (ns, us, ms, s, m, h)")),
            other => return Err(format!("invalid duration {text:?}: unknown unit {other:?} (ns, us, ms, s, m, h)")),
        };
        total_ns += value * scale;
        rest = next;
    }
    if !total_ns.is_finite() || total_ns >= u64::MAX as f64 {
        return Err(format!("invalid duration {text:?}: too long"));
    }
    Ok(Duration::from_nanos(total_ns.round() as u64))
}

// ---------------------------------------------------------------------------------------
// Output

fn fmt_us(us: u64) -> String {
    if us < 1_000 {
        format!("{us} us")
    } else if us < 1_000_000 {
        format!("{:.2} ms", us as f64 / 1e3)
    } else {
        format!("{:.3} s", us as f64 / 1e6)
    }
}

fn mode_name(mode: i32) -> &'static str {
    Mode::try_from(mode).map(|m| m.as_str_name()).unwrap_or("MODE_UNKNOWN")
}

fn sessions_table(sessions: &[SessionSummary]) -> String {
    if sessions.is_empty() {
        return "no sessions\n".into();
    }
    let header = ["ID", "NAME", "DIMS (OBS x ACT)", "MODEL VERSION", "TRANSITIONS"];
    let rows: Vec<[String; 5]> = sessions
        .iter()
        .map(|s| {
            [
                s.session_id.clone(),
                s.name.clone(),
                format!("{} x {}", s.observation_dim, s.action_dim),
                s.model_version.to_string(),
                s.transitions_stored.to_string(),
            ]
        })
        .collect();
    let mut widths = header.map(str::len);
    for row in &rows {
        for (w, cell) in widths.iter_mut().zip(row) {
            *w = (*w).max(cell.chars().count());
        }
    }
    let mut out = String::new();
    let mut line = |cells: [&str; 5]| {
        let mut l = String::new();
        for (i, (cell, w)) in cells.iter().zip(widths).enumerate() {
            if i > 0 {
                l.push_str("  ");
            }
            // Numbers right-aligned, text left-aligned.
            if i >= 3 {
                l.push_str(&format!("{cell:>w$}"));
            } else {
                l.push_str(&format!("{cell:<w$}"));
            }
        }
        out.push_str(l.trim_end());
        out.push('\n');
    };
    line(header);
    for row in &rows {
        line([&row[0], &row[1], &row[2], &row[3], &row[4]]);
    }
    out
}

fn status_text(s: &SessionStatus) -> String {
    let losses = match &s.latest_losses {
        Some(l) => format!("reward {:.4}  value {:.4}  dynamics {:.4}  policy {:.4}", l.reward, l.value, l.dynamics, l.policy),
        None => "-".into(),
    };
    let mut rows = vec![
        ("session id", s.session_id.clone()),
        ("name", s.name.clone()),
        ("mode", mode_name(s.mode).to_owned()),
        ("observation dim", s.observation_dim.to_string()),
        ("action dim", s.action_dim.to_string()),
        ("trainer state", s.trainer_state.clone()),
        ("model version", s.model_version.to_string()),
        ("transitions stored", s.transitions_stored.to_string()),
        ("updates done", s.updates_done.to_string()),
        ("updates due", s.updates_due.to_string()),
        ("latest losses", losses),
        ("plans served", s.plans_served.to_string()),
        ("plan latency p50", fmt_us(s.plan_latency_p50_us)),
        ("plan latency p99", fmt_us(s.plan_latency_p99_us)),
        ("plans cut short", s.plans_cut_short.to_string()),
    ];
    if let Some(h) = &s.held_out {
        let e = |p: &Option<gpmpc_client::proto::PredictionError>| match p {
            Some(p) => format!("state {:.3e} / {:.3e}, reward {:.3e} / {:.3e}", p.state_mse_1, p.state_mse_h, p.reward_mse_1, p.reward_mse_h),
            None => "-".into(),
        };
        rows.push((
            "held-out episode",
            format!("{} ({} transitions, model version {}; MSE 1-step / {}-step)", h.episodes, h.transitions, h.model_version, h.horizon),
        ));
        rows.push(("  MLP", e(&h.mlp)));
        rows.push(("  MLP + GP", e(&h.corrected)));
    }
    // Only a server with a data directory keeps sessions on disk.
    if !s.durability.is_empty() {
        rows.push(("latest checkpoint", format!("model version {}, {} updates", s.checkpoint_model_version, s.checkpoint_updates)));
        rows.push(("durability", s.durability.clone()));
    }
    let w = rows.iter().map(|(k, _)| k.len()).max().unwrap_or(0) + 1;
    rows.iter().map(|(k, v)| format!("{:<w$} {v}\n", format!("{k}:"), w = w)).collect()
}

fn status_json(s: &SessionStatus) -> serde_json::Value {
    serde_json::json!({
        "session_id": s.session_id,
        "name": s.name,
        "model_version": s.model_version,
        "transitions_stored": s.transitions_stored,
        "updates_done": s.updates_done,
        "updates_due": s.updates_due,
        "latest_losses": s.latest_losses.as_ref().map(|l| serde_json::json!({
            "reward": l.reward,
            "value": l.value,
            "dynamics": l.dynamics,
            "policy": l.policy,
        })),
        "plan_latency_p50_us": s.plan_latency_p50_us,
        "plan_latency_p99_us": s.plan_latency_p99_us,
        "plans_served": s.plans_served,
        "plans_cut_short": s.plans_cut_short,
        "held_out": s.held_out.as_ref().map(|h| {
            let e = |p: &Option<gpmpc_client::proto::PredictionError>| p.as_ref().map(|p| serde_json::json!({
                "state_mse_1": p.state_mse_1, "reward_mse_1": p.reward_mse_1, "state_mse_h": p.state_mse_h, "reward_mse_h": p.reward_mse_h,
            }));
            serde_json::json!({"episodes": h.episodes, "transitions": h.transitions, "horizon": h.horizon, "model_version": h.model_version, "mlp": e(&h.mlp), "corrected": e(&h.corrected)})
        }),
        "mode": mode_name(s.mode),
        "observation_dim": s.observation_dim,
        "action_dim": s.action_dim,
        "trainer_state": s.trainer_state,
        "checkpoint_model_version": s.checkpoint_model_version,
        "checkpoint_updates": s.checkpoint_updates,
        "durability": s.durability,
    })
}

fn plan_text(r: &PlanResponse) -> String {
    let action: Vec<String> = r.action.iter().map(|a| format!("{a:.6}")).collect();
    format!(
        "action:         [{}]{}\nmodel version:  {}\nplanning time:  {}{}\nvalue estimate: {}\nsequence:       {} steps\n",
        action.join(", "),
        if r.random { "  (random: seeding)" } else { "" },
        r.model_version,
        fmt_us(r.planning_time_us),
        if r.cut_short { format!("  (best effort: {} MPPI iterations finished)", r.iterations) } else { String::new() },
        r.value_estimate,
        if r.action.is_empty() { 0 } else { r.action_sequence.len() / r.action.len() },
    )
}

fn plan_json(r: &PlanResponse) -> serde_json::Value {
    serde_json::json!({
        "action": r.action,
        "model_version": r.model_version,
        "planning_time_us": r.planning_time_us,
        "value_estimate": r.value_estimate,
        "random": r.random,
        "action_sequence": r.action_sequence,
        "predicted_states": r.predicted_states,
        "predicted_rewards": r.predicted_rewards,
        "iterations": r.iterations,
        "cut_short": r.cut_short,
    })
}

fn load_text(r: &LoadReport) -> String {
    let mut out = format!(
        "calls:      {} ({} ok, {} failed) in {:.2} s\n\
         throughput: {:.1} plans/s\n\
         latency:    p50 {}  p90 {}  p99 {}  max {}  mean {}\n",
        r.calls,
        r.ok,
        r.calls - r.ok,
        r.duration_s,
        r.throughput_per_s,
        fmt_us(r.p50_us),
        fmt_us(r.p90_us),
        fmt_us(r.p99_us),
        fmt_us(r.max_us),
        fmt_us(r.mean_us.round() as u64),
    );
    if r.errors_by_code.is_empty() {
        out.push_str("errors:     none\n");
    } else {
        out.push_str("errors:\n");
        for (code, n) in &r.errors_by_code {
            out.push_str(&format!("  {code}: {n}\n"));
        }
    }
    if r.errors_by_code.contains_key("RESOURCE_EXHAUSTED") {
        out.push_str(&format!(
            "overload:   refused in p50 {}  p99 {}  max {}\n",
            fmt_us(r.overload_p50_us),
            fmt_us(r.overload_p99_us),
            fmt_us(r.overload_max_us)
        ));
    }
    for (id, s) in &r.per_session {
        let errors: Vec<String> = s.errors_by_code.iter().map(|(c, n)| format!("{c} {n}")).collect();
        out.push_str(&format!(
            "session {id}: {} ok, p50 {}  p99 {}, errors: {}\n",
            s.ok,
            fmt_us(s.p50_us),
            fmt_us(s.p99_us),
            if errors.is_empty() { "none".into() } else { errors.join(", ") }
        ));
    }
    out
}

fn mode_named(name: &str) -> Mode {
    match name {
        "lockstep" => Mode::Lockstep,
        "frozen" => Mode::Frozen,
        _ => Mode::Realtime,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn durations() {
        assert_eq!(parse_duration("10s"), Ok(Duration::from_secs(10)));
        assert_eq!(parse_duration("500ms"), Ok(Duration::from_millis(500)));
        assert_eq!(parse_duration("2m"), Ok(Duration::from_secs(120)));
        assert_eq!(parse_duration("1m30s"), Ok(Duration::from_secs(90)));
        assert_eq!(parse_duration("1.5s"), Ok(Duration::from_millis(1500)));
        assert_eq!(parse_duration(" 250us "), Ok(Duration::from_micros(250)));
        assert_eq!(parse_duration("1h"), Ok(Duration::from_secs(3600)));
        assert_eq!(parse_duration("0s"), Ok(Duration::ZERO));
    }

    #[test]
    fn bad_durations() {
        for bad in ["", "10", "s", "10x", "ten s", "1..5s", "-1s", "5 m s"] {
            assert!(parse_duration(bad).is_err(), "{bad:?} should fail");
        }
        assert!(parse_duration("10").unwrap_err().contains("missing unit"));
        assert!(parse_duration("10x").unwrap_err().contains("unknown unit"));
    }

    #[test]
    fn observations() {
        assert_eq!(parse_observation("0.1,0.2,0.3"), Ok(Observation(vec![0.1, 0.2, 0.3])));
        assert_eq!(parse_observation(" -1, 2e-1 ,3"), Ok(Observation(vec![-1.0, 0.2, 3.0])));
        assert_eq!(parse_observation("[1,2]"), Ok(Observation(vec![1.0, 2.0])));
        assert_eq!(parse_observation("7"), Ok(Observation(vec![7.0])));
    }

    #[test]
    fn bad_observations() {
        let e = parse_observation("0.1,abc,0.3").unwrap_err();
        assert!(e.contains("element 2") && e.contains("\"abc\"") && e.contains("not a number"), "{e}");
        assert!(parse_observation("0.1,,0.3").unwrap_err().contains("empty"));
        assert!(parse_observation("").unwrap_err().contains("empty"));
        assert!(parse_observation("1,nan").unwrap_err().contains("finite"));
        assert!(parse_observation("inf").unwrap_err().contains("finite"));
    }

    #[test]
    fn cli_parses() {
        let cli =
            Cli::try_parse_from(["gpmpc", "--server", "http://h:1", "plan", "--session", "s", "--obs", "-0.5,1", "--explore", "--timeout-ms", "20"]).unwrap();
        assert_eq!(cli.server, "http://h:1");
        match cli.command {
            Command::Plan { obs, explore, episode_start, timeout_ms, .. } => {
                assert_eq!(obs, Observation(vec![-0.5, 1.0]));
                assert!(explore && !episode_start);
                assert_eq!(timeout_ms, Some(20));
            }
            other => panic!("{other:?}"),
        }
        let cli = Cli::try_parse_from(["gpmpc", "load", "--session", "s", "--session", "t", "--concurrency", "8", "--duration", "500ms", "--json"]).unwrap();
        match cli.command {
            Command::Load { sessions, concurrency, duration, json, backoff_ms, .. } => {
                assert_eq!((concurrency, duration, json), (8, Duration::from_millis(500), true));
                assert_eq!((sessions, backoff_ms), (vec!["s".to_string(), "t".to_string()], 5));
            }
            other => panic!("{other:?}"),
        }
        assert!(Cli::try_parse_from(["gpmpc", "plan", "--session", "s", "--obs", "x"]).is_err());
        assert!(Cli::try_parse_from(["gpmpc", "load", "--session", "s", "--duration", "10"]).is_err());
        // The global flag also works after the subcommand.
        let cli = Cli::try_parse_from(["gpmpc", "sessions", "--server", "http://x:2"]).unwrap();
        assert_eq!(cli.server, "http://x:2");
    }

    #[test]
    fn table_aligns() {
        let t = sessions_table(&[SessionSummary {
            session_id: "abc".into(),
            name: "pendulum".into(),
            observation_dim: 3,
            action_dim: 1,
            model_version: 12,
            transitions_stored: 3456,
        }]);
        let lines: Vec<&str> = t.lines().collect();
        assert_eq!(lines.len(), 2);
        assert!(lines[0].starts_with("ID   NAME"));
        assert!(lines[1].contains("3 x 1") && lines[1].ends_with("3456"));
        assert_eq!(sessions_table(&[]), "no sessions\n");
    }

    #[test]
    fn formats() {
        assert_eq!(fmt_us(999), "999 us");
        assert_eq!(fmt_us(1500), "1.50 ms");
        assert_eq!(fmt_us(2_500_000), "2.500 s");
        assert_eq!(mode_name(2), "MODE_LOCKSTEP");
        assert_eq!(mode_name(99), "MODE_UNKNOWN");
    }
}
