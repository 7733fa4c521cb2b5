//! Request validation: every check names the offending field, so a controller can fix its
//! request from the message alone.

use gpmpc_proto::v1 as pb;
use tonic::Status;

use crate::config::AgentConfig;
use crate::server::Limits;
use crate::session::SessionSpec;
use crate::train::replay::StoredTransition;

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
    let action: Vec<f32> = t
        .action
        .iter()
        .zip(spec.action_low.iter().zip(&spec.action_high))
        .map(|(a, (lo, hi))| 2.0 * (a - lo) / (hi - lo) - 1.0)
        .collect();
    // A finite action far outside the bounds can still overflow once normalised.
    if let Some(i) = action.iter().position(|a| !a.is_finite()) {
        return Err(format!("action[{i}]: {} is too far outside [{}, {}]", t.action[i], spec.action_low[i], spec.action_high[i]));
    }
    Ok(StoredTransition {
        episode: t.episode,
        step: t.step,
        obs: t.observation.clone(),
        action,
        reward: t.reward as f32,
        next_obs: t.next_observation.clone(),
        terminated: t.terminated,
    })
}
