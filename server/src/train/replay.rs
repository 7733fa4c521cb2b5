//! The session's replay: a ring of transitions with prioritized sampling of whole
//! `horizon`-step sequences (TD-MPC's PER: α = 0.6, β = 0.4, new sequences at the largest
//! priority seen, or held now as the reference's).
//!
//! A slot can start a sequence only once the `horizon` transitions after it have arrived and
//! continue the same episode; until then its priority is zero, which is how the reference
//! keeps sequences from crossing episode ends.

use faer::Mat;
use rand::Rng;

use crate::config::NewSequencePriority;
use crate::transition::StoredTransition;
use crate::world::Batch;

/// Binary sum tree over slot priorities (already raised to α), with each subtree's largest
/// leaf beside its sum where `with_max` asks for it.
struct SumTree {
    leaves: usize,
    nodes: Vec<f64>,
    /// Empty without `with_max`.
    maxes: Vec<f64>,
}

impl SumTree {
    fn new(capacity: usize, with_max: bool) -> Self {
        let leaves = capacity.next_power_of_two();
        Self { leaves, nodes: vec![0.0; 2 * leaves], maxes: if with_max { vec![0.0; 2 * leaves] } else { Vec::new() } }
    }

    fn set(&mut self, slot: usize, value: f64) {
        let with_max = !self.maxes.is_empty();
        let mut i = slot + self.leaves;
        self.nodes[i] = value;
        if with_max {
            self.maxes[i] = value;
        }
        while i > 1 {
            i /= 2;
            self.nodes[i] = self.nodes[2 * i] + self.nodes[2 * i + 1];
            if with_max {
                self.maxes[i] = self.maxes[2 * i].max(self.maxes[2 * i + 1]);
            }
        }
    }

    /// The largest leaf (0 without `with_max`).
    fn max(&self) -> f64 {
        self.maxes.get(1).copied().unwrap_or(0.0)
    }

    fn get(&self, slot: usize) -> f64 {
        self.nodes[slot + self.leaves]
    }

    fn total(&self) -> f64 {
        self.nodes[1]
    }

    /// The slot whose cumulative-priority interval contains `mass` (0 ≤ mass < total).
    fn find(&self, mut mass: f64) -> usize {
        let mut i = 1;
        while i < self.leaves {
            let left = self.nodes[2 * i];
            if mass < left || self.nodes[2 * i + 1] <= 0.0 {
                i *= 2;
            } else {
                mass -= left;
                i = 2 * i + 1;
            }
        }
        i - self.leaves
    }
}

pub struct ReplayBuffer {
    capacity: usize,
    horizon: usize,
    obs_dim: usize,
    act_dim: usize,
    alpha: f64,
    beta: f64,
    /// Transitions ever stored; slot of transition `g` is `g % capacity`.
    stored: u64,
    episode: Vec<u64>,
    step: Vec<u64>,
    obs: Vec<f32>,
    action: Vec<f32>,
    reward: Vec<f32>,
    next_obs: Vec<f32>,
    terminated: Vec<bool>,
    tree: SumTree,
    max_priority: f64,
    new_priority: NewSequencePriority,
}

impl ReplayBuffer {
    pub fn new(capacity: usize, horizon: usize, obs_dim: usize, act_dim: usize, alpha: f32, beta: f32, new_priority: NewSequencePriority) -> Self {
        Self {
            capacity,
            horizon,
            obs_dim,
            act_dim,
            alpha: alpha as f64,
            beta: beta as f64,
            stored: 0,
            episode: Vec::new(),
            step: Vec::new(),
            obs: Vec::new(),
            action: Vec::new(),
            reward: Vec::new(),
            next_obs: Vec::new(),
            terminated: Vec::new(),
            tree: SumTree::new(capacity, new_priority == NewSequencePriority::MaxHeld),
            max_priority: 1.0,
            new_priority,
        }
    }

    /// Transitions ever stored (not capped by the capacity).
    pub fn stored(&self) -> u64 {
        self.stored
    }

    /// Transitions currently held.
    pub fn len(&self) -> usize {
        (self.stored as usize).min(self.capacity)
    }

    pub fn is_empty(&self) -> bool {
        self.stored == 0
    }

    /// The slots, in ascending order as a refit reads them, of the rows this buffer held when
    /// it had stored `stored_then` transitions; `None` if some of them have been overwritten.
    pub fn slots_as_of(&self, stored_then: u64) -> Option<Vec<usize>> {
        if stored_then > self.stored {
            return None;
        }
        if self.stored <= self.capacity as u64 {
            return Some((0..stored_then as usize).collect());
        }
        (stored_then == self.stored).then(|| (0..self.capacity).collect())
    }

    /// The slots of transitions `first..end` (counted in storing order), if all are still held.
    pub fn slots_of(&self, first: u64, end: u64) -> Option<Vec<usize>> {
        let held_from = self.stored.saturating_sub(self.capacity as u64);
        (first >= held_from && first <= end && end <= self.stored).then(|| (first..end).map(|g| (g % self.capacity as u64) as usize).collect())
    }

    /// Whether some sequence can be sampled.
    pub fn can_sample(&self) -> bool {
        self.tree.total() > 0.0
    }

    pub fn push(&mut self, t: StoredTransition) {
        debug_assert_eq!(t.obs.len(), self.obs_dim);
        debug_assert_eq!(t.action.len(), self.act_dim);
        let slot = (self.stored % self.capacity as u64) as usize;
        if self.episode.len() < self.capacity {
            self.episode.push(t.episode);
            self.step.push(t.step);
            self.obs.extend_from_slice(&t.obs);
            self.action.extend_from_slice(&t.action);
            self.reward.push(t.reward);
            self.next_obs.extend_from_slice(&t.next_obs);
            self.terminated.push(t.terminated);
        } else {
            self.episode[slot] = t.episode;
            self.step[slot] = t.step;
            self.obs[slot * self.obs_dim..(slot + 1) * self.obs_dim].copy_from_slice(&t.obs);
            self.action[slot * self.act_dim..(slot + 1) * self.act_dim].copy_from_slice(&t.action);
            self.reward[slot] = t.reward;
            self.next_obs[slot * self.obs_dim..(slot + 1) * self.obs_dim].copy_from_slice(&t.next_obs);
            self.terminated[slot] = t.terminated;
        }
        self.tree.set(slot, 0.0);
        self.stored += 1;
        // The transition that completes a horizon-long chain makes its first slot samplable.
        let h = self.horizon as u64;
        if self.stored > h && self.len() > self.horizon {
            let start = self.stored - 1 - h;
            if self.chain_is_contiguous(start) {
                let value = match self.new_priority {
                    NewSequencePriority::MaxHeld if self.tree.max() > 0.0 => self.tree.max(),
                    NewSequencePriority::MaxHeld => 1.0,
                    NewSequencePriority::MaxSeen => self.max_priority.powf(self.alpha),
                };
                self.tree.set(self.slot(start), value);
            }
        }
    }

    fn slot(&self, global: u64) -> usize {
        (global % self.capacity as u64) as usize
    }

    /// Transitions `start..=start+horizon` belong to one episode in order, and none but the
    /// last terminated it.
    fn chain_is_contiguous(&self, start: u64) -> bool {
        let first = self.slot(start);
        (1..=self.horizon as u64).all(|k| {
            let (prev, cur) = (self.slot(start + k - 1), self.slot(start + k));
            self.episode[cur] == self.episode[first] && self.step[cur] == self.step[prev] + 1 && !self.terminated[prev]
        })
    }

    /// Samples `batch` sequence starts by priority, with replacement, and gathers them.
    /// Returns the batch and the sampled slots (for [`Self::update_priorities`]).
    pub fn sample(&self, batch: usize, rng: &mut impl Rng) -> Option<(Batch, Vec<usize>)> {
        if !self.can_sample() {
            return None;
        }
        let (h, ds, da) = (self.horizon, self.obs_dim, self.act_dim);
        let total = self.tree.total();
        let slots: Vec<usize> = (0..batch)
            .map(|_| {
                let mut slot = self.tree.find(rng.random::<f64>() * total);
                // Rounding at the top of the range can land on a zero leaf; walk back to a live one.
                while self.tree.get(slot) <= 0.0 {
                    slot = if slot == 0 { self.len() - 1 } else { slot - 1 };
                }
                slot
            })
            .collect();
        let n_held = self.len() as f64;
        let mut weights: Vec<f64> = slots.iter().map(|&s| (n_held * self.tree.get(s) / total).powf(-self.beta)).collect();
        let max_w = weights.iter().cloned().fold(f64::MIN, f64::max);
        weights.iter_mut().for_each(|w| *w /= max_w);

        let mut out = Batch {
            horizon: h,
            batch,
            obs: vec![0.0; (h + 1) * batch * ds],
            actions: vec![0.0; h * batch * da],
            rewards: vec![0.0; h * batch],
            continues: vec![1.0; h * batch],
            weights: weights.iter().map(|&w| w as f32).collect(),
        };
        for (b, &start) in slots.iter().enumerate() {
            for t in 0..=h {
                let s = (start + t.min(h - 1)) % self.capacity;
                let src = if t < h { &self.obs[s * ds..(s + 1) * ds] } else { &self.next_obs[s * ds..(s + 1) * ds] };
                out.obs[(t * batch + b) * ds..(t * batch + b + 1) * ds].copy_from_slice(src);
                if t < h {
                    out.actions[(t * batch + b) * da..(t * batch + b + 1) * da].copy_from_slice(&self.action[s * da..(s + 1) * da]);
                    out.rewards[t * batch + b] = self.reward[s];
                    out.continues[t * batch + b] = if self.terminated[s] { 0.0 } else { 1.0 };
                }
            }
        }
        Some((out, slots))
    }

    /// The GP's view of held slots: inputs `[s, a]` (`slots × (obs + act)`) and targets
    /// `[s', r]` (`slots × (obs + 1)`).
    pub fn gp_rows(&self, slots: &[usize]) -> (Mat<f32>, Mat<f32>) {
        let (ds, da) = (self.obs_dim, self.act_dim);
        let x = Mat::from_fn(slots.len(), ds + da, |i, k| if k < ds { self.obs[slots[i] * ds + k] } else { self.action[slots[i] * da + k - ds] });
        let y = Mat::from_fn(slots.len(), ds + 1, |i, k| if k < ds { self.next_obs[slots[i] * ds + k] } else { self.reward[slots[i]] });
        (x, y)
    }

    pub fn update_priorities(&mut self, slots: &[usize], priorities: &[f32]) {
        for (&slot, &p) in slots.iter().zip(priorities) {
            // A slot overwritten since it was sampled (priority reset to 0) stays unsamplable.
            if self.tree.get(slot) <= 0.0 {
                continue;
            }
            let p = (p as f64).clamp(0.0, 1e4) + 1e-6;
            self.max_priority = self.max_priority.max(p);
            self.tree.set(slot, p.powf(self.alpha));
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;

    fn t(episode: u64, step: u64, v: f32) -> StoredTransition {
        StoredTransition { episode, step, obs: vec![v], action: vec![0.0], reward: v, next_obs: vec![v + 1.0], terminated: false, truncated: false }
    }

    #[test]
    fn sequences_never_cross_episodes_and_follow_in_order() {
        let mut r = ReplayBuffer::new(100, 3, 1, 1, 0.6, 0.4, NewSequencePriority::MaxSeen);
        for s in 0..5 {
            r.push(t(0, s, s as f32));
        }
        for s in 0..2 {
            r.push(t(1, s, 100.0 + s as f32));
        }
        let mut rng = rand_pcg::Pcg64::seed_from_u64(3);
        let (b, slots) = r.sample(200, &mut rng).unwrap();
        // Episode 0 has 5 steps: valid starts 0 and 1; episode 1 (2 steps) has none yet.
        assert!(slots.iter().all(|&s| s <= 1), "{slots:?}");
        for i in 0..200 {
            let first = b.obs[i];
            for k in 0..=3 {
                assert_eq!(b.obs[k * 200 + i], first + k as f32);
            }
        }
    }

    #[test]
    fn ring_overwrites_reset_priorities_and_priorities_steer_sampling() {
        let mut r = ReplayBuffer::new(8, 1, 1, 1, 1.0, 0.4, NewSequencePriority::MaxSeen);
        for s in 0..12 {
            r.push(t(0, s, s as f32));
        }
        assert_eq!((r.stored(), r.len()), (12, 8));
        let mut rng = rand_pcg::Pcg64::seed_from_u64(5);
        let (_, slots) = r.sample(50, &mut rng).unwrap();
        // The newest transition (global 11, slot 3) cannot start a sequence yet.
        assert!(!slots.contains(&3));
        let starts: Vec<usize> = (0..8).filter(|&s| s != 3).collect();
        let mut pr = vec![1e-3f32; starts.len()];
        pr[0] = 1000.0;
        r.update_priorities(&starts, &pr);
        let (b, slots) = r.sample(400, &mut rng).unwrap();
        let hits = slots.iter().filter(|&&s| s == starts[0]).count();
        assert!(hits > 390, "{hits}");
        assert!(b.weights.iter().all(|w| *w > 0.0 && *w <= 1.0));
    }

    #[test]
    fn a_new_sequence_enters_at_the_largest_priority_seen_or_held() {
        // α = 1, so a leaf is the priority itself. Sequences 0..4 of episode 0 are samplable;
        // one is raised to 50 and then lowered to 2, the others set to 0.5 and 2: the largest
        // seen is 50 (+1e-6), the largest held 2 (+1e-6). The next transition makes slot 4 a start.
        for (rule, want) in [(NewSequencePriority::MaxSeen, 50.0 + 1e-6), (NewSequencePriority::MaxHeld, 2.0 + 1e-6)] {
            let mut r = ReplayBuffer::new(16, 1, 1, 1, 1.0, 0.4, rule);
            for s in 0..5 {
                r.push(t(0, s, s as f32));
            }
            assert_eq!(r.tree.get(0), 1.0, "the first sequence enters at 1 under either rule");
            r.update_priorities(&[0], &[50.0]);
            r.update_priorities(&[0, 1, 2, 3], &[2.0, 0.5, 0.5, 0.5]);
            r.push(t(0, 5, 5.0));
            assert!((r.tree.get(4) - want).abs() < 1e-9, "{rule:?}: {}", r.tree.get(4));
        }
    }

    #[test]
    fn spare_capacity_leaves_the_draws_unchanged() {
        // sim-bridge caps a run's replay at the transitions it will store; that must not
        // change which sequences a seed draws.
        let (mut small, mut large) = (
            ReplayBuffer::new(40, 3, 1, 1, 0.6, 0.4, NewSequencePriority::MaxSeen),
            ReplayBuffer::new(100_000, 3, 1, 1, 0.6, 0.4, NewSequencePriority::MaxSeen),
        );
        for s in 0..40 {
            small.push(t(s / 10, s % 10, s as f32));
            large.push(t(s / 10, s % 10, s as f32));
        }
        let (mut rng_small, mut rng_large) = (rand_pcg::Pcg64::seed_from_u64(9), rand_pcg::Pcg64::seed_from_u64(9));
        for round in 0..5 {
            let (bs, ss) = small.sample(64, &mut rng_small).unwrap();
            let (bl, sl) = large.sample(64, &mut rng_large).unwrap();
            assert_eq!(ss, sl, "round {round}");
            assert_eq!((bs.obs, bs.weights), (bl.obs, bl.weights), "round {round}");
            let priorities: Vec<f32> = ss.iter().map(|&s| 0.1 + s as f32).collect();
            small.update_priorities(&ss, &priorities);
            large.update_priorities(&sl, &priorities);
        }
    }

    #[test]
    fn slots_as_of_give_the_rows_held_then_until_they_are_overwritten() {
        let mut r = ReplayBuffer::new(8, 1, 1, 1, 1.0, 0.4, NewSequencePriority::MaxSeen);
        for s in 0..6 {
            r.push(t(0, s, s as f32));
        }
        assert_eq!(r.slots_as_of(4), Some(vec![0, 1, 2, 3]));
        assert_eq!(r.slots_as_of(6), Some((0..6).collect()));
        assert_eq!(r.slots_as_of(7), None, "not stored yet");
        for s in 6..10 {
            r.push(t(0, s, s as f32));
        }
        assert_eq!(r.slots_as_of(10), Some((0..8).collect()), "a full ring: every slot, as a refit reads them");
        assert_eq!(r.slots_as_of(6), None, "slots 0 and 1 now hold transitions 8 and 9");
    }
}
