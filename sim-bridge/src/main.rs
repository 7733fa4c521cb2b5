//! `sim-bridge`: steps Gymnasium-exact environments and drives a gpmpc server with them,
//! episode after episode — against a server URL, or an embedded server in this process.

mod bench;
mod bench_envs;
mod output;
mod report;
mod results_table;
mod rollout;

use std::io::IsTerminal;
use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{bail, Context};
use clap::{Parser, Subcommand, ValueEnum};
use gpmpc_client::{proto, GpmpcClient, SessionSpec};
use gpmpc_server::config::{AgentConfig, GpConfig, Mode, NewSequencePriority, UpdateSchedule};
use gpmpc_server::server::{self, ServerConfig};
use indicatif::{ProgressBar, ProgressStyle};
use serde::Deserialize;

use output::{errln, outln};
use report::{CsvWriter, EpisodeRow, ErrorFigures, HeldOut};

#[global_allocator]
static GLOBAL: mimalloc::MiMalloc = mimalloc::MiMalloc;

#[derive(Parser)]
#[command(name = "sim-bridge", version, about = "Gymnasium-exact simulators driving a gpmpc server")]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Clone, Copy, ValueEnum, PartialEq, Debug)]
enum ResetProtocol {
    /// Every episode resets with the run's seed: all start from the same state (the reference).
    SameSeed,
    /// The first reset is seeded, later ones continue the stream: a fresh state each episode.
    Fresh,
}

#[derive(Clone, Copy, ValueEnum, PartialEq, Debug)]
enum Protocol {
    /// The env's own action bounds and an update per transition as it arrives.
    Gpmpc,
    /// The GP-TD-MPC report's: actions clamped to [-1, 1] whatever the env's box (the session
    /// is created with those bounds), updates only between episodes in the reference's blocks
    /// (the first planned episode runs untrained), every episode reset with the run's seed;
    /// the exploring action clipped into [-1, 1] (where the reference leaves it unclipped).
    Reference,
    /// The reference's protocol with its exploring action as the reference gives it: the drawn
    /// elite's first action plus noise, unclipped, applied to the env (which clips what it
    /// applies, its control cost on the action as given) and stored so.
    ReferenceUnclipped,
    /// `reference-unclipped` with the reference's exploration floor as well: held through
    /// each episode where the episode before it began (`planner.hold_std_floor`), so the
    /// first planned episode explores at the schedule's start.
    ReferenceFaithful,
}

impl Protocol {
    fn as_str(self) -> &'static str {
        match self {
            Protocol::Gpmpc => "gpmpc",
            Protocol::Reference => "reference",
            Protocol::ReferenceUnclipped => "reference-unclipped",
            Protocol::ReferenceFaithful => "reference-faithful",
        }
    }
}

#[derive(Subcommand)]
enum Command {
    /// Run training episodes through the planning service.
    Run(Box<RunArgs>),
    /// Plot runs (CSV files) against the reference curves of their env.
    Plot {
        #[arg(long)]
        env: String,
        #[arg(long, required = true, num_args = 1..)]
        runs: Vec<PathBuf>,
        #[arg(long)]
        out: PathBuf,
        /// Reference methods to draw (e.g. NA RBF Matern).
        #[arg(long, num_args = 1.., default_values = ["NA"])]
        methods: Vec<String>,
        /// Folder of the reference curves, one subfolder per env (default: reference/curves
        /// in the current directory if there is one, else the repository's it was built from).
        #[arg(long, value_name = "DIR", default_value_os_t = default_reference_dir())]
        reference_dir: PathBuf,
    },
    /// Sets the table of every run under --results (mean ± sd over seeds beside the
    /// reference's cells) into --readme between its markers; prints it without --readme.
    ResultsTable {
        #[arg(long, default_value = "results")]
        results: PathBuf,
        #[arg(long)]
        readme: Option<PathBuf>,
        /// Folder of the reference curves (default: as for `plot`).
        #[arg(long, value_name = "DIR", default_value_os_t = default_reference_dir())]
        reference_dir: PathBuf,
    },
    /// Replay actions in one env without a server: JSON lines in (one action array per line),
    /// JSON lines out (obs, reward, terminated, truncated, and qpos/qvel for MuJoCo envs).
    /// The first reset uses --seed; after a terminated or truncated step the env resets
    /// unseeded (the stream continues, as in Gymnasium) and a reset line is written.
    Rollout {
        #[arg(long)]
        env: String,
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// Actions, one JSON array of numbers per line ("-" for stdin).
        #[arg(long)]
        actions: PathBuf,
        /// Output JSON lines ("-" for stdout).
        #[arg(long, default_value = "-")]
        out: PathBuf,
    },
    /// Env steps per second in the sim-bridge beside Gymnasium's own, per env.
    BenchEnvs {
        /// Steps timed per env and side.
        #[arg(long, default_value_t = 10_000)]
        steps: usize,
        /// Envs to time (default: all).
        #[arg(long, num_args = 1..)]
        envs: Vec<String>,
        /// Also print the figures as JSON to this file.
        #[arg(long)]
        json: Option<PathBuf>,
    },
    /// Time one gradient update and one Plan (in-process and over loopback gRPC), the GP
    /// correction's plans and refits, each beside its bare matrix products.
    Bench {
        /// Plans timed per configuration.
        #[arg(long, default_value_t = 200)]
        iters: usize,
        /// Also print the figures as JSON to this file.
        #[arg(long)]
        json: Option<PathBuf>,
        /// Only one part: the updates, the plans (with PlanBatch and best effort), or the GP
        /// correction (corrected plans and refits).
        #[arg(long, value_enum)]
        only: Option<bench::Part>,
        /// The Python reference's figures from the same sitting (`ref_bench.py --json`): print
        /// and record the gpmpc/reference ratio of every figure both have.
        #[arg(long)]
        reference: Option<PathBuf>,
    },
}

#[derive(clap::Args)]
struct RunArgs {
    #[arg(long, default_value = "Pendulum-v1")]
    env: String,
    /// Episodes to run (default: the env config's).
    #[arg(long)]
    episodes: Option<u64>,
    /// The env's seed (every reset under the reference protocols) and, unless --agent-seed
    /// is given, the session's.
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// The session's seed (its planner, replay and initial networks) apart from the env's:
    /// several draws of the learner from the same initial states.
    #[arg(long)]
    agent_seed: Option<u64>,
    /// Server URL; without it an embedded server is started in this process.
    #[arg(long)]
    server: Option<String>,
    /// Bearer token for a secured server.
    #[arg(long, env = "GPMPC_TOKEN", hide_env_values = true, value_name = "TOKEN")]
    token: Option<String>,
    /// PEM file of the CA that signed the server's certificate (with an https:// URL).
    #[arg(long, env = "GPMPC_CA_CERT", value_name = "PATH")]
    ca_cert: Option<PathBuf>,
    /// Env/agent configuration (default: configs/<ENV>.toml, built in).
    #[arg(long)]
    config: Option<PathBuf>,
    /// Override the config's mode.
    #[arg(long, value_parser = ["lockstep", "realtime"])]
    mode: Option<String>,
    /// Override the config's GP kernel: none (TD-MPC), rbf, matern12, matern32, matern52, sm.
    #[arg(long)]
    kernel: Option<String>,
    /// Deep kernel learning with this many features per output (the reference's DKL: 3); the
    /// GPs then take their slice of the shared extractor's features, each with inducing points
    /// of its own. 0 (the configs'): the raw state-action row.
    #[arg(long, value_name = "L")]
    dkl_latent: Option<u32>,
    /// Roll the planner's policy-prior trajectories through the GP-corrected model (the
    /// reference rolls them through the MLPs alone).
    #[arg(long)]
    correct_policy_prior: bool,
    /// Start each input's ARD lengthscale at its spread in the first MLL subsample (the
    /// reference starts every input at 0.693).
    #[arg(long)]
    lengthscales_from_data: bool,
    /// Step the GP hyperparameters in GPyTorch's raw softplus coordinates, as the reference
    /// does (default: their logs).
    #[arg(long)]
    softplus_hyperparameters: bool,
    #[arg(long, value_enum, default_value_t = Protocol::Gpmpc)]
    protocol: Protocol,
    #[arg(long, value_enum, default_value_t = ResetProtocol::SameSeed)]
    reset: ResetProtocol,
    /// CSV with the reference's columns (default: results/<env>/run_seed<S>.csv).
    #[arg(long)]
    csv: Option<PathBuf>,
    /// PNG of episode reward against steps beside the reference curves.
    #[arg(long)]
    plot: Option<PathBuf>,
    /// Folder of the reference curves, one subfolder per env (default: reference/curves in
    /// the current directory if there is one, else the repository's it was built from).
    #[arg(long, value_name = "DIR", default_value_os_t = default_reference_dir())]
    reference_dir: PathBuf,
    /// Write the trained model to this file at the end of the run (a model file for
    /// `gpmpc import` / ImportModel).
    #[arg(long, value_name = "FILE")]
    export: Option<PathBuf>,
    /// Session name (default: <env>-seed<S>-<reset>, or <env>-seed<S>-reference).
    #[arg(long)]
    name: Option<String>,
    /// No progress bar (one line per episode instead, as whenever stderr is not a terminal).
    #[arg(long)]
    quiet: bool,
    /// Pace the simulator at the env's control rate (dt x action_repeat of wall time per
    /// decision): a plan that has not arrived by the next tick is a missed deadline, and the
    /// previous action is held. Implies realtime training unless --mode says lockstep, which is
    /// refused (a lockstep plan waits for training by design).
    #[arg(long)]
    realtime: bool,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct RunFile {
    run: RunSettings,
    #[serde(default)]
    agent: AgentConfig,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct RunSettings {
    episodes: u64,
    #[serde(default = "one")]
    action_repeat: u32,
}

fn one() -> u32 {
    1
}

fn builtin_config(env: &str) -> Option<&'static str> {
    match env {
        "Pendulum-v1" => Some(include_str!("../../configs/Pendulum-v1.toml")),
        "InvertedPendulum-v5" => Some(include_str!("../../configs/InvertedPendulum-v5.toml")),
        "Reacher-v5" => Some(include_str!("../../configs/Reacher-v5.toml")),
        "Pusher-v5" => Some(include_str!("../../configs/Pusher-v5.toml")),
        "Swimmer-v5" => Some(include_str!("../../configs/Swimmer-v5.toml")),
        "HalfCheetah-v5" => Some(include_str!("../../configs/HalfCheetah-v5.toml")),
        _ => None,
    }
}

/// The reference curves shipped in the repository: `reference/curves` under the current
/// directory (a checkout's root), else under the checkout this binary was built from.
fn default_reference_dir() -> PathBuf {
    let here = PathBuf::from("reference/curves");
    if here.is_dir() {
        return here;
    }
    Path::new(env!("CARGO_MANIFEST_DIR")).parent().unwrap_or(Path::new("..")).join("reference/curves")
}

fn load_run_file(args: &RunArgs) -> anyhow::Result<RunFile> {
    let (text, origin) = match &args.config {
        Some(p) => (std::fs::read_to_string(p).with_context(|| format!("reading {}", p.display()))?, p.display().to_string()),
        None => (
            builtin_config(&args.env).with_context(|| format!("no built-in config for {}; pass --config", args.env))?.to_string(),
            format!("configs/{}.toml", args.env),
        ),
    };
    let file: RunFile = toml::from_str(&text).with_context(|| format!("parsing {origin}"))?;
    file.agent.validate().with_context(|| format!("in {origin}"))?;
    if !(1..=1000).contains(&file.run.action_repeat) {
        bail!("{origin}: run.action_repeat must be in 1..=1000, got {}", file.run.action_repeat);
    }
    Ok(file)
}

fn main() -> anyhow::Result<()> {
    tracing_subscriber::fmt()
        .with_env_filter(tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| "warn".into()))
        .with_writer(std::io::stderr)
        .init();
    let cli = Cli::parse();
    let runtime = tokio::runtime::Builder::new_multi_thread().worker_threads(2).enable_all().build()?;
    match cli.command {
        Command::Run(args) => runtime.block_on(run(*args)),
        Command::Plot { env, runs, out, methods, reference_dir } => plot_runs(&env, &runs, &out, &methods, &reference_dir),
        Command::ResultsTable { results, readme, reference_dir } => {
            let table = results_table::table(&results, &reference_dir)?;
            match readme {
                Some(path) => results_table::write_into(&path, &table),
                None => {
                    outln!("{table}");
                    Ok(())
                }
            }
        }
        Command::Bench { iters, json, only, reference } => runtime.block_on(bench::run(iters, json, only, reference)),
        Command::Rollout { env, seed, actions, out } => rollout::run(&env, seed, &actions, &out),
        Command::BenchEnvs { steps, envs, json } => bench_envs::run(steps, &envs, json.as_deref()),
    }
}

async fn run(args: RunArgs) -> anyhow::Result<()> {
    let mut env = gpmpc_envs::make(&args.env).map_err(anyhow::Error::msg)?;
    let mut file = load_run_file(&args)?;
    if let Some(k) = &args.kernel {
        file.agent.gp.kernel = k.clone();
        file.agent.validate().map_err(|e| anyhow::anyhow!("--kernel: {e}"))?;
    }
    if let Some(l) = args.dkl_latent {
        file.agent.gp.dkl_latent_dim = l;
        file.agent.gp.per_output_inducing |= l > 0;
        file.agent.validate().map_err(|e| anyhow::anyhow!("--dkl-latent: {e}"))?;
    }
    file.agent.planner.correct_policy_prior |= args.correct_policy_prior;
    file.agent.gp.lengthscales_from_data |= args.lengthscales_from_data;
    file.agent.gp.softplus_hyperparameters |= args.softplus_hyperparameters;
    if let Some(m) = &args.mode {
        file.agent.mode = if m == "lockstep" { Mode::Lockstep } else { Mode::Realtime };
    } else if args.realtime {
        file.agent.mode = Mode::Realtime;
    }
    if args.realtime && file.agent.mode == Mode::Lockstep {
        bail!("--realtime paces the simulator, but a lockstep plan waits for training: use --mode realtime");
    }
    if args.protocol != Protocol::Gpmpc {
        file.agent.planner.clip_action &= args.protocol == Protocol::Reference;
        file.agent.planner.hold_std_floor |= args.protocol == Protocol::ReferenceFaithful;
        if args.reset != ResetProtocol::SameSeed {
            bail!("--protocol {} resets every episode with the run's seed; it cannot be combined with --reset fresh", args.protocol.as_str());
        }
        file.agent.training.update_schedule = UpdateSchedule::BetweenEpisodes;
    }
    let episodes = args.episodes.unwrap_or(file.run.episodes);
    let repeat = file.run.action_repeat as u64;
    // The run stores at most one transition per decision, so a larger replay holds nothing
    // more; the server admits a session by the memory its capacity may take (a refit with
    // per-output inducing sets scales with it), so capping it lets Pusher's deep-kernel runs
    // in, with the same draws: the PER tree's extra levels only add zeros.
    let decisions = episodes * (env.max_episode_steps() as u64).div_ceil(repeat);
    file.agent.training.replay_capacity = file.agent.training.replay_capacity.min(decisions.max(file.agent.planner.horizon as u64 + 1) as u32);
    // Wall time per decision under --realtime: the env's control period.
    let period = std::time::Duration::from_secs_f64(env.dt() * repeat as f64);

    let embedded = match &args.server {
        Some(_) => None,
        // The embedded server is private to this process: no tokens, whatever the environment says.
        None => {
            let mut config = ServerConfig { listen: ([127, 0, 0, 1], 0).into(), ..Default::default() };
            config.auth.tokens_env = "GPMPC_SIM_BRIDGE_EMBEDDED_NO_TOKENS".into();
            // This process is the only client and waits for training on purpose: the initial
            // update block (2,000 updates for Swimmer/HalfCheetah) can outlast the server's
            // default 600 s lockstep wait on a busy machine; its transition stream stays open
            // and silent for as long.
            config.limits.lockstep_wait_limit = std::time::Duration::from_secs(7 * 24 * 3600);
            config.limits.stream_idle_timeout = config.limits.lockstep_wait_limit;
            Some(server::start(config).await?)
        }
    };
    let url = match (&args.server, &embedded) {
        (Some(u), _) => u.clone(),
        (None, Some(s)) => format!("http://{}", s.addr),
        _ => unreachable!(),
    };
    let options = gpmpc_client::ConnectOptions {
        token: args.token.clone(),
        ca_cert_pem: args.ca_cert.as_ref().map(gpmpc_client::read_ca).transpose()?,
        ..Default::default()
    };
    let mut client = GpmpcClient::connect_with(url.clone(), options).await.with_context(|| format!("connecting to {url}"))?;
    let reset = match args.reset {
        ResetProtocol::SameSeed => "same-seed",
        ResetProtocol::Fresh => "fresh",
    };
    let protocol = args.protocol.as_str();
    let label = if args.protocol == Protocol::Gpmpc { reset } else { protocol };
    let name = args.name.clone().unwrap_or_else(|| format!("{}-seed{}-{label}", args.env, args.seed));
    let (action_low, action_high) = match args.protocol {
        Protocol::Gpmpc => (env.action_low(), env.action_high()),
        Protocol::Reference | Protocol::ReferenceUnclipped | Protocol::ReferenceFaithful => (vec![-1.0; env.action_dim()], vec![1.0; env.action_dim()]),
    };
    errln!(
        "{} seed {}{}: protocol {protocol} (action bounds low {:?} high {:?}, updates {}, {reset} resets), kernel {}{}{}{}{}{}{}{}{}",
        args.env,
        args.seed,
        args.agent_seed.map(|s| format!(" (agent seed {s})")).unwrap_or_default(),
        action_low,
        action_high,
        file.agent.training.update_schedule.as_str(),
        file.agent.gp.kernel,
        match file.agent.gp.dkl_latent_dim {
            0 => String::new(),
            l => format!(" on {l} deep-kernel features per output"),
        },
        if file.agent.planner.correct_policy_prior { ", policy prior rolled through the corrected model" } else { "" },
        if file.agent.gp.lengthscales_from_data { ", lengthscales from the data" } else { "" },
        if file.agent.gp.softplus_hyperparameters { ", hyperparameters stepped in softplus coordinates" } else { "" },
        if file.agent.planner.clip_action { "" } else { ", exploring actions unclipped" },
        if file.agent.planner.hold_std_floor { ", exploration floor held per episode" } else { "" },
        if file.agent.training.summed_losses { ", the reference's summed losses" } else { "" },
        if file.agent.training.new_sequence_priority == NewSequencePriority::MaxHeld { ", new sequences at the largest priority held" } else { "" }
    );
    if embedded.is_some() {
        // The wall times of this run's CSV are this machine's: results-table compares a run's
        // wall only with TD-MPC runs of the same machine.
        errln!("{}{}", results_table::MACHINE_PREFIX, results_table::this_machine());
    }
    let created = client
        .create_session(SessionSpec {
            name,
            observation_dim: env.observation_dim() as u32,
            action_dim: env.action_dim() as u32,
            action_low,
            action_high,
            seed: args.agent_seed.unwrap_or(args.seed),
            config: Some(file.agent.to_proto()),
        })
        .await
        .context("creating the session")?;
    let session = created.session_id.clone();

    let csv_path = args.csv.clone().unwrap_or_else(|| PathBuf::from(format!("results/{}/run_seed{}.csv", args.env, args.seed)));
    if let Some(dir) = csv_path.parent() {
        std::fs::create_dir_all(dir)?;
    }
    let mut csv = CsvWriter::create(&csv_path)?;
    // Decisions per episode: the TimeLimit counts env steps, each decision takes `repeat`.
    let max_steps = (env.max_episode_steps() as u64).div_ceil(repeat);
    // A bar on a terminal; elsewhere (a log file, a pipe, CI) and with --quiet, one line per episode.
    let lines = args.quiet || !std::io::stderr().is_terminal();
    let bar = if lines { ProgressBar::hidden() } else { ProgressBar::new(episodes * max_steps) };
    bar.set_style(ProgressStyle::with_template("{elapsed_precise} [{bar:30}] {pos}/{len} steps  {msg}")?.progress_chars("=> "));

    let started = Instant::now();
    let mut sent: u64 = 0;
    let mut env_steps: u64 = 0;
    let mut missed_deadlines: u64 = 0;
    let mut held_action = vec![0.0f32; env.action_dim()];
    let mut rows = Vec::new();
    let mut best = f64::NEG_INFINITY;
    let mut counted = 0u64;
    for episode in 0..episodes {
        let seed = match (args.reset, episode) {
            (ResetProtocol::SameSeed, _) | (ResetProtocol::Fresh, 0) => Some(args.seed),
            (ResetProtocol::Fresh, _) => None,
        };
        let mut obs = env.reset(seed);
        let steps_before = sent;
        let env_steps_before = env_steps;
        let mut next_tick = tokio::time::Instant::now() + period;
        let stream = client.open_transition_stream();
        let mut episode_reward = 0.0;
        for t in 0..max_steps {
            let obs_f32: Vec<f32> = obs.iter().map(|v| *v as f32).collect();
            let req = proto::PlanRequest {
                session_id: session.clone(),
                observation: obs_f32.clone(),
                episode_start: t == 0,
                explore: true,
                wait_for_transitions: (file.agent.mode == Mode::Lockstep).then_some(sent),
                ..Default::default()
            };
            let action = if args.realtime {
                // The tick comes whether or not the plan has: hold the last action then.
                match tokio::time::timeout_at(next_tick, client.plan_with(req, None)).await {
                    Ok(plan) => plan.with_context(|| format!("Plan at episode {episode}, step {t}"))?.action,
                    Err(_) => {
                        missed_deadlines += 1;
                        held_action.clone()
                    }
                }
            } else {
                client.plan_with(req, None).await.with_context(|| format!("Plan at episode {episode}, step {t}"))?.action
            };
            if args.realtime {
                tokio::time::sleep_until(next_tick).await;
                next_tick += period;
            }
            // Action repeat as the reference does it: rewards summed, stop at termination (or
            // at the TimeLimit); the transition spans the whole repeat.
            let mut reward = 0.0;
            let mut step = env.step(&action);
            env_steps += 1;
            reward += step.reward;
            for _ in 1..repeat {
                if step.terminated || step.truncated {
                    break;
                }
                step = env.step(&action);
                env_steps += 1;
                reward += step.reward;
            }
            step.reward = reward;
            held_action.clone_from(&action);
            episode_reward += step.reward;
            stream
                .send(proto::Transition {
                    session_id: session.clone(),
                    episode,
                    step: t,
                    observation: obs_f32,
                    action,
                    reward: step.reward,
                    next_observation: step.observation.iter().map(|v| *v as f32).collect(),
                    terminated: step.terminated,
                    truncated: step.truncated,
                })
                .await?;
            sent += 1;
            bar.inc(1);
            obs = step.observation;
            if step.terminated || step.truncated {
                break;
            }
        }
        let ack = stream.finish().await.context("finishing the transition stream")?;
        if ack.rejected > 0 {
            bail!("the server rejected {} transitions: {}", ack.rejected, ack.first_rejection);
        }
        // Counted as the server's schedule counts it: what the episode's refit and held-out
        // error are numbered by.
        let seed_steps = file.agent.training.seed_steps as u64;
        counted += u64::from(match file.agent.training.update_schedule {
            UpdateSchedule::PerStep => sent >= seed_steps,
            UpdateSchedule::BetweenEpisodes => steps_before >= seed_steps,
        });
        let (num_inducing_points, held_out) = after_episode(&mut client, &session, &file.agent, sent, counted).await?;
        best = best.max(episode_reward);
        let row = EpisodeRow {
            episode: episode + 1,
            // `step` counts decisions, as the reference's CSVs (and the plots' x axis) do;
            // `env_step` counts simulator steps (the reference writes decisions there too).
            step: steps_before,
            env_step: env_steps_before,
            total_time: started.elapsed().as_secs_f64(),
            episode_reward,
            num_inducing_points,
            protocol: Some(protocol.to_string()),
            held_out,
        };
        csv.write_row(&row)?;
        rows.push(row);
        let msg = format!("episode {} reward {:.1} (best {:.1})", episode + 1, episode_reward, best);
        if lines {
            errln!("{msg}; {sent} steps, {:.1} s", started.elapsed().as_secs_f64());
        } else {
            bar.set_message(msg);
        }
    }
    bar.finish();
    // In lockstep the last transition's updates are still running; report the model they make.
    let mut status = client.status(&session).await?;
    let settle = Instant::now();
    while file.agent.mode == Mode::Lockstep && status.updates_done < status.updates_due && settle.elapsed().as_secs() < 60 {
        tokio::time::sleep(std::time::Duration::from_millis(20)).await;
        status = client.status(&session).await?;
    }
    let wall = started.elapsed();
    outln!(
        "{} seed {}: {} episodes, {} steps in {:.1} s; last reward {:.1}, best-so-far {:.1}; model v{} after {} updates; plan p50 {} us, p99 {} us",
        args.env,
        args.seed,
        episodes,
        sent,
        wall.as_secs_f64(),
        rows.last().map(|r| r.episode_reward).unwrap_or(f64::NAN),
        best,
        status.model_version,
        status.updates_done,
        status.plan_latency_p50_us,
        status.plan_latency_p99_us
    );
    if let Some(gp) = status.gp.as_ref().filter(|g| !g.noise.is_empty()) {
        outln!("{}", gp_hyperparameters_line(gp));
    }
    if args.realtime {
        outln!("realtime pacing: {:.1} ms per decision, {missed_deadlines} of {sent} deadlines missed (previous action held)", period.as_secs_f64() * 1e3);
    }
    outln!("CSV: {}", csv_path.display());
    if let Some(path) = &args.export {
        let bytes = client.export_model(&session).await.context("exporting the model")?;
        std::fs::write(path, &bytes).with_context(|| format!("writing {}", path.display()))?;
        outln!("model: {} ({} bytes, model v{})", path.display(), bytes.len(), status.model_version);
    }
    if let Some(plot_path) = &args.plot {
        let label = format!("gpmpc seed {}", args.seed);
        draw(&args.env, &[(label, rows)], plot_path, &[reference_method(&file.agent.gp)], &args.reference_dir)?;
        outln!("plot: {}", plot_path.display());
    }
    if let Some(s) = embedded {
        s.shutdown().await?;
    }
    Ok(())
}

/// The reference's name for a GP setting (`--kernel` of its train.py, `dkl_` before it with
/// deep kernel learning: the CSVs' file names).
fn reference_method(gp: &GpConfig) -> String {
    let kernel = match gp.kernel.to_ascii_lowercase().as_str() {
        "rbf" => "RBF",
        "matern" | "matern32" => "Matern",
        "sm" => "SM",
        _ => return "NA".into(),
    };
    if gp.dkl_latent_dim > 0 {
        format!("dkl_{kernel}")
    } else {
        kernel.into()
    }
}

/// What the session says about the episode that just brought it to `sent` transitions (the
/// `counted`-th after seeding, as the schedule counts): the largest per-output inducing-point
/// count of the refit that follows it (the one the next episode plans with; 0 if it failed,
/// while seeding, or without a GP) and the held-out error of the model that planned it. In
/// lockstep it first waits, as the next plan would, for the episode's updates, refit and
/// measurement, so the row's time includes them (as the reference's `total_time` does).
async fn after_episode(client: &mut GpmpcClient, session: &str, agent: &AgentConfig, sent: u64, counted: u64) -> anyhow::Result<(u64, Option<HeldOut>)> {
    let lockstep = agent.mode == Mode::Lockstep;
    let waited = Instant::now();
    let status = loop {
        let st = client.status(session).await?;
        let refit_done = st.gp.as_ref().is_none_or(|gp| agent.gp.refit_every != 0 || gp.refits_done >= counted);
        let measured = st.held_out.as_ref().map_or(0, |h| h.episodes) >= counted;
        if !lockstep || (st.updates_done >= st.updates_due && refit_done && measured) {
            break st;
        }
        // As long as a lockstep plan would wait for it: an hour covers the largest config on a
        // loaded machine; longer means the trainer is stuck.
        if waited.elapsed().as_secs() > 3600 {
            bail!("the training after {sent} transitions did not finish within an hour");
        }
        tokio::time::sleep(std::time::Duration::from_millis(5)).await;
    };
    let inducing = status.gp.as_ref().map_or(0, |gp| {
        let largest = gp.num_inducing_points.iter().copied().max().unwrap_or(0) as u64;
        let fitted_to_this_episode = !lockstep || agent.gp.refit_every != 0 || gp.refit_transitions >= sent;
        if fitted_to_this_episode {
            largest
        } else {
            0
        }
    });
    let figures =
        |e: &proto::PredictionError| ErrorFigures { state_1: e.state_mse_1, reward_1: e.reward_mse_1, state_h: e.state_mse_h, reward_h: e.reward_mse_h };
    let held_out = status
        .held_out
        .filter(|h| counted > 0 && h.episodes == counted)
        .and_then(|h| Some(HeldOut { mlp: figures(h.mlp.as_ref()?), corrected: h.corrected.as_ref().map(figures) }));
    Ok((inducing, held_out))
}

fn draw(env: &str, ours: &[(String, Vec<EpisodeRow>)], out: &Path, methods: &[String], reference_dir: &Path) -> anyhow::Result<()> {
    let dir = reference_dir.join(env);
    let mut reference = Vec::new();
    if dir.is_dir() {
        for m in methods {
            let curves = report::load_reference_curves(&dir, m)?;
            if !curves.is_empty() {
                reference.push((format!("reference {m}"), curves));
            }
        }
    } else {
        errln!("warning: no reference curves at {}; plotting our runs alone", dir.display());
    }
    if let Some(d) = out.parent() {
        std::fs::create_dir_all(d)?;
    }
    report::plot(out, &format!("{env}: episode reward"), ours, &reference)
}

/// Episodes at the end of a run whose mean reward the summary prints: the best-so-far alone
/// rewards luck in single episodes, this says where the learning settled.
const LAST_EPISODES: usize = 10;

/// Per run and as a mean over runs: the best-so-far reward at the last episode, the mean
/// reward of the last [`LAST_EPISODES`] episodes, and the wall time.
fn summarize(label: &str, runs: &[&[EpisodeRow]]) {
    let finals: Vec<(f64, f64, f64)> = runs
        .iter()
        .filter_map(|rows| {
            let tail = &rows[rows.len().saturating_sub(LAST_EPISODES)..];
            let tail_mean = tail.iter().map(|r| r.episode_reward).sum::<f64>() / tail.len() as f64;
            Some((*report::best_so_far(rows).last()?, tail_mean, rows.last()?.total_time))
        })
        .collect();
    if finals.is_empty() {
        return;
    }
    let n = finals.len() as f64;
    let list = |f: fn(&(f64, f64, f64)) -> f64, digits: usize| finals.iter().map(|x| format!("{:.*}", digits, f(x))).collect::<Vec<_>>().join(", ");
    let mean = |f: fn(&(f64, f64, f64)) -> f64| finals.iter().map(f).sum::<f64>() / n;
    outln!(
        "{label}: best-so-far at the last episode {} (mean {:.1}); mean of the last {LAST_EPISODES} episodes {} (mean {:.1}); wall time {} s (mean {:.0} s); {} runs",
        list(|x| x.0, 1),
        mean(|x| x.0),
        list(|x| x.1, 1),
        mean(|x| x.1),
        list(|x| x.2, 0),
        mean(|x| x.2),
        finals.len()
    );
}

/// The last refit's hyperparameters, one figure per output (next-state dimensions, then the
/// reward): what the held-out error alone cannot say about why a correction helps or not.
fn gp_hyperparameters_line(gp: &proto::GpStatus) -> String {
    let list = |v: &[f64]| v.iter().map(|x| format!("{x:.2e}")).collect::<Vec<_>>().join(" ");
    let mut line =
        format!("GP hyperparameters at the last refit, per output (next state, then reward): noise {}; outputscale {}", list(&gp.noise), list(&gp.outputscale));
    let k = gp.lengthscale_inputs as usize;
    if k > 0 {
        let (min, max): (Vec<f64>, Vec<f64>) =
            gp.lengthscales.chunks(k).map(|l| l.iter().fold((f64::INFINITY, 0.0f64), |(lo, hi), &x| (lo.min(x), hi.max(x)))).unzip();
        line += &format!("; lengthscales over the {k} inputs, smallest {}; largest {}", list(&min), list(&max));
    }
    line
}

fn plot_runs(env: &str, runs: &[PathBuf], out: &Path, methods: &[String], reference_dir: &Path) -> anyhow::Result<()> {
    let mut ours = Vec::new();
    for p in runs {
        let rows = report::read_metrics_csv(p)?;
        ours.push((p.file_stem().map(|s| s.to_string_lossy().to_string()).unwrap_or_default(), rows));
    }
    summarize("gpmpc", &ours.iter().map(|(_, r)| r.as_slice()).collect::<Vec<_>>());
    let dir = reference_dir.join(env);
    if dir.is_dir() {
        for m in methods {
            let curves = report::load_reference_curves(&dir, m)?;
            summarize(&format!("reference {m}"), &curves.iter().map(|c| c.as_slice()).collect::<Vec<_>>());
        }
    }
    draw(env, &ours, out, methods, reference_dir)?;
    outln!("plot: {}", out.display());
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The built-in configs are compiled into the binary, so a typo in one would only show when
    /// someone runs that env; every one must parse, validate, and accept a GP kernel.
    #[test]
    fn every_env_has_a_builtin_config_that_validates_with_and_without_a_gp() {
        for &env in gpmpc_envs::KNOWN_IDS {
            let text = builtin_config(env).unwrap_or_else(|| panic!("{env}: no built-in config"));
            let mut file: RunFile = toml::from_str(text).unwrap_or_else(|e| panic!("{env}: {e}"));
            file.agent.validate().unwrap_or_else(|e| panic!("{env}: {e}"));
            assert_eq!(file.agent.gp.kernel, "none", "{env}: the shipped configs run the TD-MPC baseline");
            file.agent.gp.kernel = "rbf".into();
            file.agent.validate().unwrap_or_else(|e| panic!("{env} with rbf: {e}"));
        }
    }
}
