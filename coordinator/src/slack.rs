//! The display window's slack: spare time after a frame's bracket for the
//! cameras' trigger latency. Too little and agents miss windows (every miss
//! is a retake: the projector shows the frame again, one whole window, for
//! that agent alone); too much and every frame pays for it. The coordinator
//! measures each exposure's overrun (how much later than planned it ended)
//! and picks the slack that minimises the expected time a frame costs: the
//! slack itself plus the chance that some agent overruns it times a retake.

use std::collections::VecDeque;

/// Overruns kept (across agents and cameras): about 130 frames of 16 agents.
const SAMPLES: usize = 2048;
/// Reports between two choices of the slack.
const EVERY: u64 = 64;
/// Reports before the first choice (until then, the configured slack).
const FIRST: u64 = 16;
/// The most slack a window gets.
pub const MAX_SLACK_US: u64 = 50_000;

pub struct Slack {
    slack_us: u64,
    min_us: u64,
    overruns_us: VecDeque<u64>,
    since_choice: u64,
    chosen: bool,
}

impl Slack {
    /// Starts at `initial_us` (the rig config's `slack_us`) and never goes
    /// below `min_us`.
    pub fn new(initial_us: u64, min_us: u64) -> Slack {
        Slack {
            slack_us: initial_us.clamp(min_us, MAX_SLACK_US.max(min_us)),
            min_us,
            overruns_us: VecDeque::with_capacity(SAMPLES),
            since_choice: 0,
            chosen: false,
        }
    }

    fn max_us(&self) -> u64 {
        MAX_SLACK_US.max(self.min_us)
    }

    pub fn current_us(&self) -> u64 {
        self.slack_us
    }

    /// One agent's report of a frame: how late its cameras ended against the
    /// bracket's planned end (microseconds, the latest camera), whether it
    /// missed the window, how many agents share each window and how long a
    /// window (a retake) is.
    pub fn report(&mut self, overrun_us: u64, missed: bool, agents: usize, window_us: u64) {
        if self.overruns_us.len() == SAMPLES {
            self.overruns_us.pop_front();
        }
        self.overruns_us.push_back(overrun_us);
        if missed {
            // At once, before the next choice: misses come in bursts (a host
            // that stalls). Only as far as the overrun that missed: widening
            // by a factor per miss ratchets the slack up through a burst, and
            // the next choice weighs the burst against the rest anyway.
            self.slack_us = self
                .slack_us
                .max(overrun_us + overrun_us / 4)
                .clamp(self.min_us, self.max_us());
        }
        self.since_choice += 1;
        let due = if self.chosen { EVERY } else { FIRST };
        if self.since_choice >= due {
            self.chosen = true;
            self.since_choice = 0;
            self.slack_us = self.best(agents, window_us);
        }
    }

    /// The slack `s` that minimises `s + agents * P(overrun > s) * window`,
    /// P from the kept overruns with one unseen overrun beyond every slack
    /// (so the largest one seen is not taken for a sure thing).
    fn best(&self, agents: usize, window_us: u64) -> u64 {
        let mut v: Vec<u64> = self.overruns_us.iter().copied().collect();
        v.sort_unstable();
        let n = v.len() as f64;
        let retake = agents as f64 * window_us as f64;
        let max = self.max_us();
        let mut best = (f64::INFINITY, max);
        // Candidates: the floor and every overrun seen (k of them are no larger).
        let candidates = std::iter::once((self.min_us, v.partition_point(|&o| o <= self.min_us)))
            .chain(v.iter().enumerate().map(|(i, &o)| (o, i + 1)));
        for (s, within) in candidates {
            let s = s.clamp(self.min_us, max);
            let beyond = (v.len() - within) as f64 + 1.0;
            let cost = s as f64 + retake * beyond / (n + 1.0);
            if cost < best.0 {
                best = (cost, s);
            }
        }
        best.1
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn keeps_the_configured_slack_until_it_has_measured_enough() {
        let mut s = Slack::new(2000, 200);
        for _ in 0..FIRST - 1 {
            s.report(10, false, 1, 12_500);
        }
        assert_eq!(s.current_us(), 2000);
        s.report(10, false, 1, 12_500);
        assert_eq!(s.current_us(), 200);
    }

    #[test]
    fn narrows_to_what_the_overruns_need_and_no_lower_than_the_floor() {
        // Every overrun 300 us: a slack of 300 misses nothing; below it every
        // frame would be retaken.
        let mut s = Slack::new(2000, 200);
        for _ in 0..EVERY * 2 {
            s.report(300, false, 4, 12_500);
        }
        assert_eq!(s.current_us(), 300);
        let mut s = Slack::new(2000, 500);
        for _ in 0..EVERY * 2 {
            s.report(300, false, 4, 12_500);
        }
        assert_eq!(s.current_us(), 500);
    }

    #[test]
    fn weighs_a_rare_late_trigger_against_what_covering_it_costs() {
        // 1 in 128 reports overruns by 5 ms, the rest by 100 us. With one
        // agent a retake (12.5 ms, 1/128 of the time: ~0.1 ms a frame) is
        // cheaper than 5 ms of slack on every frame; with 100 agents sharing
        // each window it is not (~9.8 ms a frame).
        let feed = |agents| {
            let mut s = Slack::new(2000, 50);
            for i in 0..SAMPLES as u64 {
                let late = if i % 128 == 127 { 5000 } else { 100 };
                s.report(late, false, agents, 12_500);
            }
            s.current_us()
        };
        assert_eq!(feed(1), 100);
        assert_eq!(feed(100), 5000);
    }

    #[test]
    fn a_miss_widens_the_slack_at_once_and_a_burst_is_then_weighed() {
        let burst = |agents| {
            let mut s = Slack::new(1000, 200);
            s.report(3000, true, agents, 12_500);
            assert_eq!(s.current_us(), 3750, "past the overrun, a quarter to spare");
            s.report(100, true, agents, 12_500);
            assert_eq!(s.current_us(), 3750, "a smaller miss does not widen it");
            s.report(100_000, true, agents, 12_500);
            assert_eq!(s.current_us(), MAX_SLACK_US);
            // The first choice, after 16 reports: 2 of them overran 200 us.
            for _ in 0..FIRST - 3 {
                s.report(100, false, agents, 12_500);
            }
            s.current_us()
        };
        // 2 agents: retaking (2 * 12.5 ms, 3 chances in 17) costs 4.6 ms a
        // frame, covering 3 ms of overrun 5.9 ms. 16 agents: 35.5 ms against
        // 26.5 ms, and 50 ms is never worth it.
        assert_eq!(burst(2), 200);
        assert_eq!(burst(16), 3000);
    }
}
