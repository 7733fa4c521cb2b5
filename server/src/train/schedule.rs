//! What the transition stream owes the trainer: gradient updates (per step, or in blocks
//! between episodes as the reference runs them) and GP refits, counted from the transitions
//! and episode ends stored so far. The same counting runs as transitions arrive and when a
//! restore replays the log, so a restored session owes exactly what it owed before.

use crate::config::{AgentConfig, PlannerConfig, TrainingConfig, UpdateSchedule};

/// The episode ends the stream has brought, as the schedules count them.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct Episodes {
    /// Episodes that ended once seeding was over: per step, those ending with `seed_steps`
    /// stored; between episodes, those that began with `seed_steps` stored (each brought an
    /// update block). The default refit cadence owes one refit per such episode.
    pub ended: u64,
    /// Updates the between-episodes schedule owes for them (0 under the per-step schedule).
    pub block_updates: u64,
    /// Transitions stored when the current episode began.
    pub current_start: u64,
    /// The newest counted episode, as transitions stored before its first and after its last.
    pub last: Option<(u64, u64)>,
}

impl Episodes {
    /// Counts one stored transition; `stored` is the count with it, `ends` whether it closed
    /// its episode.
    pub fn record(&mut self, ends: bool, stored: u64, training: &TrainingConfig) {
        if !ends {
            return;
        }
        let start = std::mem::replace(&mut self.current_start, stored);
        let seed = training.seed_steps as u64;
        let counted = match training.update_schedule {
            UpdateSchedule::PerStep => stored >= seed,
            UpdateSchedule::BetweenEpisodes => start >= seed,
        };
        if !counted {
            return;
        }
        if training.update_schedule == UpdateSchedule::BetweenEpisodes {
            self.block_updates +=
                if self.ended == 0 { training.initial_updates() as u64 } else { ((stored - start) as f64 * training.updates_per_step as f64).floor() as u64 };
        }
        self.ended += 1;
        self.last = Some((start, stored));
    }
}

/// Gradient updates owed once `stored` transitions, with these episode ends, have arrived.
pub fn updates_due(training: &TrainingConfig, stored: u64, episodes: &Episodes) -> u64 {
    match training.update_schedule {
        UpdateSchedule::PerStep => training.updates_due_per_step(stored),
        UpdateSchedule::BetweenEpisodes => episodes.block_updates,
    }
}

/// Where the exploration schedule stands for a plan once `stored` transitions, with these
/// episode ends, have arrived: at `stored`, or with `planner.hold_std_floor` where the newest
/// counted episode began (0 before any). Between episodes that is the reference's: its update
/// block after an episode refreshes the std with the step that episode began at, so the first
/// planned episode explores at the schedule's start and each later one a block behind.
pub fn std_schedule_clock(planner: &PlannerConfig, stored: u64, episodes: &Episodes) -> u64 {
    if planner.hold_std_floor {
        episodes.last.map_or(0, |(start, _)| start)
    } else {
        stored
    }
}

/// GP refits owed: one per counted episode by default, else one per `refit_every` stored
/// transitions after seeding.
pub fn refits_due(cfg: &AgentConfig, stored: u64, episodes: &Episodes) -> u64 {
    cfg.gp.refits_due(stored, episodes.ended, cfg.training.seed_steps as u64)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::AgentConfig;

    /// Runs `episodes` episodes of `len` transitions through the ledger; the updates owed
    /// after each.
    fn blocks(training: &TrainingConfig, episodes: u64, len: u64) -> Vec<u64> {
        let mut e = Episodes::default();
        let mut stored = 0;
        let mut due = Vec::new();
        for _ in 0..episodes {
            for t in 0..len {
                stored += 1;
                e.record(t + 1 == len, stored, training);
                if t + 1 < len {
                    assert_eq!(updates_due(training, stored, &e), *due.last().unwrap_or(&0), "nothing is owed while an episode runs");
                }
            }
            due.push(updates_due(training, stored, &e));
        }
        due
    }

    fn shipped(text: &str) -> TrainingConfig {
        let mut t = toml::from_str::<toml::Table>(text).unwrap()["agent"].clone().try_into::<AgentConfig>().unwrap().training;
        t.update_schedule = UpdateSchedule::BetweenEpisodes;
        t
    }

    /// The reference's blocks (reference-impl.md, "Updates only between episodes"): the first
    /// after the episode that began when seeding ended, max(400, seed_steps) updates; then
    /// max(100, episode_length) after each later episode; totals per run as it lists them.
    #[test]
    fn between_episodes_owes_the_reference_blocks_for_every_shipped_config() {
        let cases = [
            (include_str!("../../../configs/Pendulum-v1.toml"), 16, 200, 4, 800, 200, 3000),
            (include_str!("../../../configs/Reacher-v5.toml"), 21, 50, 2, 400, 100, 2200),
            (include_str!("../../../configs/Pusher-v5.toml"), 31, 100, 8, 800, 100, 3000),
            (include_str!("../../../configs/Swimmer-v5.toml"), 31, 500, 4, 2000, 500, 15000),
            (include_str!("../../../configs/HalfCheetah-v5.toml"), 31, 500, 4, 2000, 500, 15000),
        ];
        for (text, episodes, len, seed_episodes, first, then, total) in cases {
            let t = shipped(text);
            let due = blocks(&t, episodes, len);
            let per_episode: Vec<u64> = due.iter().scan(0, |prev, &d| Some(d - std::mem::replace(prev, d))).collect();
            // Seed episodes, then the first planned (untrained) episode owe nothing until it ends.
            assert!(per_episode[..seed_episodes].iter().all(|&n| n == 0), "{per_episode:?}");
            assert_eq!(per_episode[seed_episodes], first, "{per_episode:?}");
            assert!(per_episode[seed_episodes + 1..].iter().all(|&n| n == then), "{per_episode:?}");
            // Updates before the last episode, as the reference counts them (the last block
            // runs after the last logged episode).
            assert_eq!(due[episodes as usize - 2] + then, total);
            assert_eq!(*due.last().unwrap(), total);
        }
    }

    #[test]
    fn per_step_owes_updates_as_transitions_arrive_and_counts_episodes_from_seeding() {
        let t = TrainingConfig::default();
        let mut e = Episodes::default();
        for stored in 1..=1000 {
            e.record(stored % 200 == 0, stored, &t);
        }
        assert_eq!(updates_due(&t, 1000, &e), 1000);
        assert_eq!(updates_due(&t, 799, &e), 0);
        // Per step, the episode ending at 800 counts; between episodes it is a seed episode.
        assert_eq!((e.ended, e.last), (2, Some((800, 1000))));
        let b = TrainingConfig { update_schedule: UpdateSchedule::BetweenEpisodes, ..t };
        let mut e = Episodes::default();
        for stored in 1..=1000 {
            e.record(stored % 200 == 0, stored, &b);
        }
        assert_eq!((e.ended, e.block_updates, e.last), (1, 800, Some((800, 1000))));
    }

    /// The reference's exploration floor on Reacher (reference-impl.md: std_schedule
    /// linear(0.5, 0.05, 600), seed_steps 100, 50-step episodes; its `self.std` is refreshed
    /// only in `update(buffer, step)`, with `step` the start of the episode just ended): the
    /// first planned episode explores at 0.5, episode k after it at the schedule where episode
    /// k − 1 began, constant through the episode. Unheld, the floor follows every stored step.
    #[test]
    fn a_held_floor_is_the_references_std_through_each_episode() {
        let mut cfg: AgentConfig =
            toml::from_str::<toml::Table>(include_str!("../../../configs/Reacher-v5.toml")).unwrap()["agent"].clone().try_into().unwrap();
        cfg.training.update_schedule = UpdateSchedule::BetweenEpisodes;
        let (len, seed_episodes) = (50u64, 2u64);
        assert_eq!(cfg.training.seed_steps as u64, seed_episodes * len);
        let reference_std = |step: u64| 0.5 + (0.05 - 0.5) * (step as f32 / 600.0).min(1.0);
        let held = PlannerConfig { hold_std_floor: true, ..cfg.planner.clone() };
        let mut e = Episodes::default();
        let mut stored = 0;
        for episode in 0..21 {
            for t in 0..len {
                // A plan comes before its step's transition is stored.
                if episode >= seed_episodes {
                    let expected = if episode == seed_episodes { reference_std(0) } else { reference_std((episode - 1) * len) };
                    let floor = held.std_floor(std_schedule_clock(&held, stored, &e));
                    assert!((floor - expected).abs() < 1e-6, "episode {episode} step {t}: {floor} against {expected}");
                    assert_eq!(cfg.planner.std_floor(std_schedule_clock(&cfg.planner, stored, &e)), cfg.planner.std_floor(stored));
                }
                stored += 1;
                e.record(t + 1 == len, stored, &cfg.training);
            }
        }
        // The first planned episode: 0.5 held, where the unheld floor starts at 0.425.
        assert!((cfg.planner.std_floor(seed_episodes * len) - 0.425).abs() < 1e-6);
    }
}
