//! What a controller reports and the planner answers in, at the boundary of the learning
//! core: the validated transition the replay and the log store, and the action bounds that
//! map between a session's true action box and the planner's normalised [-1, 1].

/// One validated transition with actions already normalised to [-1, 1].
#[derive(Debug, Clone, PartialEq)]
pub struct StoredTransition {
    pub episode: u64,
    pub step: u64,
    pub obs: Vec<f32>,
    pub action: Vec<f32>,
    pub reward: f32,
    pub next_obs: Vec<f32>,
    pub terminated: bool,
    /// Ended by a time limit; with `terminated`, what closes an episode (the GP's default
    /// refit cadence). Not kept in the buffer: bootstrapping needs only `terminated`.
    pub truncated: bool,
}

/// A session's action box `[low, high]` per dimension (validated: finite, low < high, and a
/// finite range).
#[derive(Debug, Clone, Copy)]
pub struct ActionBounds<'a> {
    pub low: &'a [f32],
    pub high: &'a [f32],
}

impl ActionBounds<'_> {
    /// `a` in [low, high] ↦ 2(a − low)/(high − low) − 1 in [-1, 1] (outside the box, outside
    /// [-1, 1]); the index of the first dimension whose result is not finite, if any.
    pub fn normalize(&self, action: &[f32]) -> Result<Vec<f32>, usize> {
        let out: Vec<f32> = action.iter().zip(self.low.iter().zip(self.high)).map(|(a, (lo, hi))| 2.0 * (a - lo) / (hi - lo) - 1.0).collect();
        match out.iter().position(|a| !a.is_finite()) {
            Some(i) => Err(i),
            None => Ok(out),
        }
    }

    /// The inverse of [`Self::normalize`], clamped into the box if `clip`.
    pub fn denormalize(&self, action: &[f32], clip: bool) -> Vec<f32> {
        let scale = |(a, (lo, hi)): (&f32, (&f32, &f32))| {
            let v = lo + (a + 1.0) * 0.5 * (hi - lo);
            if clip {
                v.clamp(*lo, *hi)
            } else {
                v
            }
        };
        action.iter().zip(self.low.iter().zip(self.high)).map(scale).collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn normalising_round_trips_and_reports_overflow() {
        let (low, high) = ([-2.0f32, 0.0], [2.0f32, 10.0]);
        let b = ActionBounds { low: &low, high: &high };
        assert_eq!(b.normalize(&[-2.0, 10.0]).unwrap(), vec![-1.0, 1.0]);
        assert_eq!(b.normalize(&[0.0, 5.0]).unwrap(), vec![0.0, 0.0]);
        assert_eq!(b.denormalize(&[0.5, -1.0], true), vec![1.0, 0.0]);
        assert_eq!(b.denormalize(&[3.0, -7.0], true), vec![2.0, 0.0], "clamped into the box");
        assert_eq!(b.normalize(&b.denormalize(&[3.0, -7.0], false)).unwrap(), vec![3.0, -7.0], "unclipped, outside it");
        assert_eq!(b.normalize(&[0.0, f32::MAX]), Err(1));
    }
}
