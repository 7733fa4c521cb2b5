//! Request validation: every check names the offending field, so a controller can fix its
//! request from the message alone.

use gpmpc_proto::v1 as pb;
use tonic::Status;

use crate::config::AgentConfig;
use crate::config::Limits;
use crate::session::SessionSpec;
use crate::transition::StoredTransition;

pub fn invalid(field: &str, reason: impl std::fmt::Display) -> Status {
    Status::invalid_argument(format!("{field}: {reason}"))
}

pub fn session_id(id: &str) -> Result<(), Status> {
    if id.is_empty() {
        return Err(invalid("session_id", "must not be empty"));
    }
    if id.len() > 128 {
        return Err(invalid("session_id", "longer than 128 bytes"));
    }
    Ok(())
}

pub fn session_name(name: &str) -> Result<(), Status> {
    if name.is_empty() || name.len() > 128 {
        return Err(invalid("name", "must be 1 to 128 characters"));
    }
    if let Some(c) = name.chars().find(|c| !(c.is_ascii_alphanumeric() || matches!(c, '.' | '_' | '-'))) {
        return Err(invalid("name", format!("character {c:?} not allowed (use A-Z a-z 0-9 . _ -)")));
    }
    Ok(())
}

pub fn dim(field: &str, value: u32, max: usize) -> Result<usize, Status> {
    if value == 0 || value as usize > max {
        return Err(invalid(field, format!("must be in 1..={max}, got {value}")));
    }
    Ok(value as usize)
}

/// A vector of exactly `expected` finite values.
pub fn finite_vector(field: &str, values: &[f32], expected: usize) -> Result<(), Status> {
    if values.len() != expected {
        return Err(invalid(field, format!("expected {expected} values, got {}", values.len())));
    }
    if let Some(i) = values.iter().position(|v| !v.is_finite()) {
        return Err(invalid(&format!("{field}[{i}]"), format!("must be finite, got {}", values[i])));
    }
    Ok(())
}

pub fn bounds(low: &[f32], high: &[f32], act_dim: usize) -> Result<(), Status> {
    finite_vector("action_low", low, act_dim)?;
    finite_vector("action_high", high, act_dim)?;
    if let Some(i) = (0..act_dim).find(|&i| low[i] >= high[i]) {
        return Err(invalid(&format!("action_low[{i}]"), format!("must be below action_high[{i}] ({} >= {})", low[i], high[i])));
    }
    // The planner maps [-1, 1] onto [low, high] through their difference: it must be finite.
    if let Some(i) = (0..act_dim).find(|&i| !(high[i] - low[i]).is_finite()) {
        return Err(invalid(&format!("action_high[{i}]"), format!("the range action_high[{i}] - action_low[{i}] overflows f32 ({} - {})", high[i], low[i])));
    }
    Ok(())
}

pub fn observation_dim(value: u32, limits: &Limits) -> Result<usize, Status> {
    dim("observation_dim", value, limits.max_observation_dim)
}

pub fn action_dim(value: u32, limits: &Limits) -> Result<usize, Status> {
    dim("action_dim", value, limits.max_action_dim)
}

/// Everything `CreateSession` checks, in order; the spec the registry gets.
pub fn create_request(r: pb::CreateSessionRequest, limits: &Limits) -> Result<SessionSpec, Status> {
    session_name(&r.name)?;
    let obs_dim = observation_dim(r.observation_dim, limits)?;
    let act_dim = action_dim(r.action_dim, limits)?;
    bounds(&r.action_low, &r.action_high, act_dim)?;
    let config = AgentConfig::from_proto(r.config.as_ref()).map_err(|e| invalid(&format!("config.{}", e.field), e.reason))?;
    if config.training.replay_capacity as usize > limits.max_replay_capacity {
        return Err(invalid("config.training.replay_capacity", format!("exceeds this server's limit of {}", limits.max_replay_capacity)));
    }
    Ok(SessionSpec { name: r.name, obs_dim, act_dim, action_low: r.action_low, action_high: r.action_high, seed: r.seed, config })
}

/// The spec an imported model file carries, checked as a creation's would be.
pub fn spec_within_limits(spec: &SessionSpec, limits: &Limits) -> Result<(), Status> {
    let in_file = |s: Status| Status::invalid_argument(format!("data: the model file's {}", s.message()));
    observation_dim(spec.obs_dim as u32, limits).map_err(in_file)?;
    action_dim(spec.act_dim as u32, limits).map_err(in_file)?;
    bounds(&spec.action_low, &spec.action_high, spec.act_dim).map_err(in_file)?;
    if spec.config.training.replay_capacity as usize > limits.max_replay_capacity {
        return Err(invalid("data", format!("the model file's config.training.replay_capacity exceeds this server's limit of {}", limits.max_replay_capacity)));
    }
    Ok(())
}

/// A streamed transition checked against its session's spec, in the replay's form (actions
/// normalised to [-1, 1] of the bounds); the error names the field.
pub fn transition(spec: &SessionSpec, t: &pb::Transition) -> Result<StoredTransition, String> {
    let (ds, da) = (spec.obs_dim, spec.act_dim);
    let check = |field: &str, v: &[f32], n: usize| finite_vector(field, v, n).map_err(|s| s.message().to_string());
    check("observation", &t.observation, ds)?;
    check("action", &t.action, da)?;
    check("next_observation", &t.next_observation, ds)?;
    if !t.reward.is_finite() || t.reward.abs() > f32::MAX as f64 {
        return Err(format!("reward: must be a finite f32, got {}", t.reward));
    }
    // A finite action far outside the bounds can still overflow once normalised.
    let action = spec
        .bounds()
        .normalize(&t.action)
        .map_err(|i| format!("action[{i}]: {} is too far outside [{}, {}]", t.action[i], spec.action_low[i], spec.action_high[i]))?;
    Ok(StoredTransition {
        episode: t.episode,
        step: t.step,
        obs: t.observation.clone(),
        action,
        reward: t.reward as f32,
        next_obs: t.next_observation.clone(),
        terminated: t.terminated,
        truncated: t.truncated,
    })
}

/// Property tests of every validation path: arbitrary requests never panic, a refusal is
/// INVALID_ARGUMENT naming a field, and whatever is accepted satisfies what the learning core
/// relies on (so nothing invalid can reach a replay or a session).
#[cfg(test)]
mod props {
    use super::*;
    use proptest::prelude::*;

    /// Floats a careless or hostile client might send: ordinary values, the extremes, NaN,
    /// infinities, subnormals and anything else.
    fn nasty_f32() -> impl Strategy<Value = f32> {
        prop_oneof![
            4 => -10.0f32..10.0,
            1 => Just(f32::NAN),
            1 => Just(f32::INFINITY),
            1 => Just(f32::NEG_INFINITY),
            1 => Just(f32::MAX),
            1 => Just(-f32::MAX),
            1 => Just(f32::MIN_POSITIVE / 4.0),
            2 => any::<f32>(),
        ]
    }

    fn nasty_f64() -> impl Strategy<Value = f64> {
        prop_oneof![
            4 => -1e3f64..1e3,
            1 => Just(f64::NAN),
            1 => Just(f64::INFINITY),
            1 => Just(f64::MAX),
            1 => Just(f32::MAX as f64 * 1.5),
            1 => Just(-(f32::MAX as f64)),
            2 => any::<f64>(),
        ]
    }

    fn nasty_vec(max_len: usize) -> impl Strategy<Value = Vec<f32>> {
        proptest::collection::vec(nasty_f32(), 0..=max_len)
    }

    fn name() -> impl Strategy<Value = String> {
        prop_oneof![
            proptest::collection::vec(proptest::sample::select(b"abcXYZ019._-".to_vec()), 0..140).prop_map(|b| String::from_utf8(b).unwrap()),
            proptest::collection::vec(any::<char>(), 0..20).prop_map(String::from_iter),
        ]
    }

    fn opt_u32() -> impl Strategy<Value = Option<u32>> {
        proptest::option::of(prop_oneof![0u32..20, 0u32..2000, Just(u32::MAX), any::<u32>()])
    }

    fn opt_f32() -> impl Strategy<Value = Option<f32>> {
        proptest::option::of(prop_oneof![0.0f32..1.0, nasty_f32()])
    }

    fn agent_config() -> impl Strategy<Value = Option<pb::AgentConfig>> {
        let planner = (proptest::collection::vec(opt_u32(), 6), proptest::collection::vec(opt_f32(), 7)).prop_map(|(u, f)| pb::PlannerConfig {
            iterations: u[0],
            num_samples: u[1],
            num_policy_trajectories: u[2],
            num_elites: u[3],
            horizon: u[4],
            std_schedule_steps: u[5],
            temperature: f[0],
            momentum: f[1],
            max_std: f[2],
            min_std: f[3],
            std_schedule_start: f[4],
            std_schedule_end: f[5],
            discount: f[6],
            correct_policy_prior: None,
            clip_action: None,
            hold_std_floor: None,
        });
        let training = (proptest::collection::vec(opt_u32(), 4), proptest::collection::vec(opt_f32(), 10)).prop_map(|(u, f)| pb::TrainingConfig {
            batch_size: u[0],
            seed_steps: u[1],
            initial_updates: u[2],
            replay_capacity: u[3],
            learning_rate: f[0],
            grad_clip_norm: f[1],
            tau: f[2],
            rho: f[3],
            reward_coef: f[4],
            value_coef: f[5],
            consistency_coef: f[6],
            per_alpha: f[7],
            per_beta: f[8],
            updates_per_step: f[9],
            update_schedule: None,
            summed_losses: None,
            new_sequence_priority: None,
        });
        let model = opt_u32().prop_map(|hidden_dim| pb::ModelConfig { hidden_dim });
        proptest::option::of(
            (proptest::option::of(planner), proptest::option::of(model), proptest::option::of(training), prop_oneof![0i32..3, any::<i32>()])
                .prop_map(|(planner, model, training, mode)| pb::AgentConfig { planner, model, training, mode, ..Default::default() }),
        )
    }

    fn arb_create_request() -> impl Strategy<Value = pb::CreateSessionRequest> {
        (name(), prop_oneof![0u32..6, any::<u32>()], prop_oneof![0u32..4, any::<u32>()], nasty_vec(4), nasty_vec(4), any::<u64>(), agent_config()).prop_map(
            |(name, observation_dim, action_dim, action_low, action_high, seed, config)| pb::CreateSessionRequest {
                name,
                observation_dim,
                action_dim,
                action_low,
                action_high,
                seed,
                config,
            },
        )
    }

    fn small_limits() -> Limits {
        Limits { max_observation_dim: 5, max_action_dim: 3, max_replay_capacity: 10_000, ..Limits::default() }
    }

    /// A valid spec (what `create_request` accepted) for the transition properties.
    fn spec() -> impl Strategy<Value = SessionSpec> {
        (1usize..5, proptest::collection::vec((-5.0f32..5.0, 0.01f32..5.0), 1..4)).prop_map(|(obs_dim, b)| SessionSpec {
            name: "p".into(),
            obs_dim,
            act_dim: b.len(),
            action_low: b.iter().map(|(lo, _)| *lo).collect(),
            action_high: b.iter().map(|(lo, w)| lo + w).collect(),
            seed: 0,
            config: AgentConfig::default(),
        })
    }

    fn transition_for(spec: SessionSpec) -> impl Strategy<Value = (SessionSpec, pb::Transition)> {
        let (ds, da) = (spec.obs_dim, spec.act_dim);
        // Mostly the right lengths, so the finiteness checks are reached too.
        let sized = move |n: usize| prop_oneof![3 => proptest::collection::vec(nasty_f32(), n), 1 => nasty_vec(n + 2)];
        (sized(ds), sized(da), sized(ds), nasty_f64(), any::<u64>(), any::<u64>(), any::<bool>()).prop_map(move |(o, a, n, r, episode, step, terminated)| {
            let t = pb::Transition {
                session_id: "s".into(),
                episode,
                step,
                observation: o,
                action: a,
                reward: r,
                next_observation: n,
                terminated,
                truncated: false,
            };
            (spec.clone(), t)
        })
    }

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(2000))]

        #[test]
        fn create_requests_are_accepted_only_when_sound(r in arb_create_request()) {
            let limits = small_limits();
            match super::create_request(r.clone(), &limits) {
                Ok(spec) => {
                    prop_assert!(!spec.name.is_empty() && spec.name.len() <= 128);
                    prop_assert!(spec.name.bytes().all(|b| b.is_ascii_alphanumeric() || b"._-".contains(&b)));
                    prop_assert!((1..=limits.max_observation_dim).contains(&spec.obs_dim));
                    prop_assert!((1..=limits.max_action_dim).contains(&spec.act_dim));
                    prop_assert_eq!(spec.action_low.len(), spec.act_dim);
                    prop_assert_eq!(spec.action_high.len(), spec.act_dim);
                    for (lo, hi) in spec.action_low.iter().zip(&spec.action_high) {
                        prop_assert!(lo.is_finite() && hi.is_finite() && lo < hi && (hi - lo).is_finite());
                    }
                    prop_assert!(spec.config.validate().is_ok());
                    prop_assert!(spec.config.training.replay_capacity as usize <= limits.max_replay_capacity);
                    prop_assert!(spec.config.planner.horizon >= 1);
                }
                Err(s) => {
                    prop_assert_eq!(s.code(), tonic::Code::InvalidArgument);
                    let known = ["name:", "observation_dim:", "action_dim:", "action_low", "action_high", "config."];
                    prop_assert!(known.iter().any(|k| s.message().starts_with(k)), "unnamed field: {}", s.message());
                }
            }
        }

        #[test]
        fn transitions_reach_the_replay_only_when_valid((spec, t) in spec().prop_flat_map(transition_for)) {
            let normalised: Vec<f32> = t.action.iter().zip(spec.action_low.iter().zip(&spec.action_high)).map(|(a, (lo, hi))| 2.0 * (a - lo) / (hi - lo) - 1.0).collect();
            let valid = t.observation.len() == spec.obs_dim
                && t.next_observation.len() == spec.obs_dim
                && t.action.len() == spec.act_dim
                && t.observation.iter().chain(&t.next_observation).chain(&t.action).all(|v| v.is_finite())
                && t.reward.is_finite()
                && t.reward.abs() <= f32::MAX as f64
                && normalised.iter().all(|a| a.is_finite());
            let result = transition(&spec, &t);
            prop_assert_eq!(result.is_ok(), valid, "{:?}", result.as_ref().err());
            match result {
                Ok(s) => {
                    prop_assert_eq!(&s.obs, &t.observation);
                    prop_assert_eq!(&s.next_obs, &t.next_observation);
                    prop_assert_eq!(&s.action, &normalised);
                    prop_assert!(s.reward.is_finite());
                    prop_assert_eq!((s.episode, s.step, s.terminated), (t.episode, t.step, t.terminated));
                    // What the replay stores is what the trainer can use.
                    let mut replay = crate::train::replay::ReplayBuffer::new(16, 1, spec.obs_dim, spec.act_dim, 0.6, 0.4, Default::default());
                    replay.push(s);
                    prop_assert_eq!(replay.stored(), 1);
                }
                Err(why) => {
                    let known = ["observation", "action", "next_observation", "reward"];
                    prop_assert!(known.iter().any(|k| why.starts_with(k)), "unnamed field: {}", why);
                }
            }
        }

        #[test]
        fn plan_observations_and_session_ids(v in nasty_vec(6), n in 0usize..6, id in name()) {
            match finite_vector("observation", &v, n) {
                Ok(()) => prop_assert!(v.len() == n && v.iter().all(|x| x.is_finite())),
                Err(s) => {
                    prop_assert_eq!(s.code(), tonic::Code::InvalidArgument);
                    prop_assert!(s.message().starts_with("observation"));
                    if v.len() == n {
                        let i = v.iter().position(|x| !x.is_finite()).unwrap();
                        let want = format!("observation[{i}]:");
                        prop_assert!(s.message().starts_with(&want));
                    }
                }
            }
            match session_id(&id) {
                Ok(()) => prop_assert!(!id.is_empty() && id.len() <= 128),
                Err(s) => prop_assert!(s.message().starts_with("session_id:")),
            }
        }

        #[test]
        fn agent_config_toml_never_panics(text in proptest::collection::vec(any::<char>(), 0..200).prop_map(String::from_iter)) {
            let _ = AgentConfig::from_toml(&text);
        }

        #[test]
        fn server_config_is_accepted_only_when_sound(
            threads in prop_oneof![0i64..4, any::<i64>()],
            queued in prop_oneof![0i64..20, any::<i64>()],
            per_session in prop_oneof![0i64..20, any::<i64>()],
            message in prop_oneof![0i64..5000, any::<i64>()],
            streams in prop_oneof![0i64..3, any::<i64>()],
            wait in prop_oneof![-1.0f64..5.0, Just(f64::NAN), Just(f64::INFINITY), Just(1e300), Just(1e-300)],
            token in proptest::collection::vec(any::<char>(), 0..30).prop_map(String::from_iter),
            junk in proptest::collection::vec(any::<char>(), 0..40).prop_map(String::from_iter),
        ) {
            let text = format!(
                "plan_threads = {threads}\n[limits]\nmax_queued_plans = {queued}\nmax_plans_per_session = {per_session}\nmax_message_bytes = {message}\nmax_concurrent_streams = {streams}\nlockstep_wait_limit = {wait:?}\n[auth]\ntokens = [{token:?}]\n"
            );
            if let Ok(cfg) = crate::config::ServerConfig::from_toml(&text) {
                prop_assert!((1..=256).contains(&cfg.plan_threads));
                prop_assert!(cfg.limits.max_queued_plans >= 1 && cfg.limits.max_plans_per_session >= 1);
                prop_assert!(cfg.limits.max_message_bytes >= 1024 && cfg.limits.max_concurrent_streams >= 1);
                prop_assert!(cfg.limits.lockstep_wait_limit > std::time::Duration::ZERO);
                prop_assert!(cfg.auth.tokens.iter().all(|t| t.0.len() >= 16 && t.0.bytes().all(|b| b.is_ascii_graphic())));
            }
            let _ = crate::config::ServerConfig::from_toml(&junk);
            let _ = crate::config::ServerConfig::from_toml(&format!("{text}{junk}"));
        }
    }
}
