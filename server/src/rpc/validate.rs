//! Request validation: every check names the offending field, so a controller can fix its
//! request from the message alone.

use tonic::Status;

use crate::server::Limits;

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
    Ok(())
}

pub fn observation_dim(value: u32, limits: &Limits) -> Result<usize, Status> {
    dim("observation_dim", value, limits.max_observation_dim)
}

pub fn action_dim(value: u32, limits: &Limits) -> Result<usize, Status> {
    dim("action_dim", value, limits.max_action_dim)
}
